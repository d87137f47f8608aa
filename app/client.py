"""`barkid client identify|enroll|jobs|job`: a command-line client of a barkid service (httpx).

For a field technician or a script on another machine: it needs only httpx and tqdm, never the
models, FAISS or the database (importing it loads no server code beyond `indexer.core.naming`,
which says what a photo file is). The service is `--url` (default `BARKID_URL`, else
http://127.0.0.1:8000), the key `BARKID_API_KEY` (kept out of the process list).

Errors are printed from the service's problem document (`title: detail`). Calls are retried on a
lost connection and on 429 / 502 / 503 / 504 (after `Retry-After`); each logical write carries
one `Idempotency-Key`, the same on every retry, so that a retried write is applied once.

Exit codes: 0 done; 1 the service answered an error; 2 a usage error (bad flag, no key, no
photos, more than 5 photos to identify); 3 the service could not be reached; 4 answered but not a
success (identify: novel or ambiguous; enroll/job --wait: the job failed, was cancelled or has
failed photos); 130 interrupted (Ctrl-C; a queued job goes on in the service).
"""

from __future__ import annotations

import argparse
import json
import mimetypes
import os
import sys
import tempfile
import time
import uuid
import zipfile
from contextlib import ExitStack
from pathlib import Path
from typing import Any, Callable, Sequence

import httpx
from tqdm import tqdm

from indexer.core.naming import is_photo, surface_name

DEFAULT_URL = "http://127.0.0.1:8000"
EXIT_OK, EXIT_ANSWERED_ERROR, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_NOT_SUCCESS = 0, 1, 2, 3, 4
EXIT_INTERRUPTED = 130  # Ctrl-C, as shells report SIGINT
RETRY_STATUSES = {429, 502, 503, 504}
IN_FLIGHT = "idempotency-key-in-flight"  # 409: the same write is still being carried out
RUNNING_JOB = {"queued", "running"}
MAX_BACKOFF_S = 30.0
# Photos of one surface in one identification: the endpoint's limit
# (`indexer.serving.query_photos.MAX_QUERY_PHOTOS`, not imported: it would load numpy).
MAX_PHOTOS = 5


class ApiError(Exception):
    """An error answer of the service: its status and problem document (`title`, `detail`)."""

    def __init__(self, response: httpx.Response) -> None:
        self.status = response.status_code
        try:
            body = response.json()
        except ValueError:
            body = {}
        self.problem: dict[str, Any] = body if isinstance(body, dict) else {}
        self.title = self.problem.get("title") or response.reason_phrase
        self.detail = self.problem.get("detail") or response.text[:200]
        self.type = str(self.problem.get("type", "")).rsplit("/", 1)[-1]
        super().__init__(f"{self.status} {self.title}: {self.detail}")


class Unreachable(Exception):
    """No answer from the service after every retry."""


class Client:
    """The service's routes as methods; `http` may be given (tests hook its requests)."""

    def __init__(self, url: str, key: str, retries: int = 4, timeout: float = 120.0,
                 http: httpx.Client | None = None) -> None:
        self.retries = retries
        self.http = http or httpx.Client(base_url=url, timeout=httpx.Timeout(timeout, connect=10.0))
        self.http.headers["X-API-Key"] = key

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.http.close()

    def request(self, method: str, path: str, *, write: bool = False,
                files: Callable[[ExitStack], Any] | None = None, **kwargs: Any) -> Any:
        """The JSON body of a 2xx answer. `write` adds one Idempotency-Key for every attempt;
        `files(stack)` opens the upload anew for each attempt (a retry re-sends it from the start),
        with one multipart boundary for all of them: the service tells a retry by its key and body."""
        headers = {"Idempotency-Key": str(uuid.uuid4())} if write else {}
        if files is not None:
            headers["Content-Type"] = f"multipart/form-data; boundary={uuid.uuid4().hex}"
        attempt = 0
        while True:
            last = attempt >= self.retries
            try:
                with ExitStack() as stack:
                    upload = {"files": files(stack)} if files else {}
                    response = self.http.request(method, path, headers=headers, **upload, **kwargs)
            except httpx.TransportError as exc:
                if last:
                    raise Unreachable(f"{self.http.base_url}: {type(exc).__name__}: {exc}") from None
                time.sleep(_backoff(attempt))
                attempt += 1
                continue
            if response.is_success:
                return response.json()
            error = ApiError(response)
            if last or not (response.status_code in RETRY_STATUSES or error.type == IN_FLIGHT):
                raise error
            time.sleep(_retry_after(response, attempt))
            attempt += 1

    def identify(self, photos: Sequence[Path], lat: float | None, lon: float | None, top_k: int | None) -> dict:
        """One answer for 1–`MAX_PHOTOS` photos of one surface (one `photo` field each)."""
        form = {name: str(value) for name, value in (("lat", lat), ("lon", lon), ("top_k", top_k))
                if value is not None}
        return self.request("POST", "/v1/identify", data=form,
                            files=lambda stack: [("photo", _upload(stack, photo)) for photo in photos])

    def find_or_create_tree(self, external_ref: str, **fields: Any) -> tuple[dict, bool]:
        """(tree, created): the tree with this external ref, created with `fields` when new."""
        found = self.request("GET", "/v1/trees", params={"external_ref": external_ref})["trees"]
        if found:
            return found[0], False
        body = {"external_ref": external_ref, **{k: v for k, v in fields.items() if v is not None}}
        try:
            return self.request("POST", "/v1/trees", write=True, json=body), True
        except ApiError as exc:  # created meanwhile by someone else
            if exc.status != 409:
                raise
            return self.request("GET", "/v1/trees", params={"external_ref": external_ref})["trees"][0], False

    def next_surface_label(self, tree: dict) -> str:
        """The next free Bark-Id frame name of the tree (what the service names a new surface)."""
        taken = {s["label"] for s in self.request("GET", f"/v1/trees/{tree['id']}")["surfaces"]}
        number = len(taken) + 1
        while surface_name(tree["external_ref"], number) in taken:
            number += 1
        return surface_name(tree["external_ref"], number)

    def enroll(self, tree_ref: str, label: str, photos: list[Path]) -> dict:
        """One bulk job enrolling `photos` on surface `label` of tree `tree_ref` (202: the job).

        The photos travel as one zip in the Bark-Id layout `<label>/<photo>` (stored, not
        compressed: photos are compressed already), written once so that every attempt sends the
        same bytes through one open file, however many photos the folder holds."""
        with tempfile.TemporaryDirectory(prefix="barkid-client-") as folder:
            archive = Path(folder) / "photos.zip"
            with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as zipped:
                for photo in photos:
                    zipped.write(photo, f"{label}/{photo.name}")
            return self.request("POST", "/v1/enrollments", write=True, data={"tree": tree_ref},
                                files=lambda stack: {"archive": _upload(stack, archive)})

    def job(self, job_id: int, items: bool = False) -> dict:
        return self.request("GET", f"/v1/enrollments/{job_id}", params={"items": str(items).lower()})

    def jobs(self, status: str | None, limit: int, every_page: bool) -> list[dict]:
        """Jobs, newest first (`GET /v1/enrollments`); every page with `every_page` (`next_cursor`)."""
        params: dict[str, Any] = {"limit": limit, **({"status": status} if status else {})}
        listed: list[dict] = []
        while True:
            page = self.request("GET", "/v1/enrollments", params=params)
            listed += page["jobs"]
            cursor = page["next_cursor"]
            if not every_page or not cursor:
                return listed
            params["cursor"] = cursor

    def wait(self, job: dict, poll_s: float, progress: bool = True) -> dict:
        """Poll the job until it ends, with a progress bar (stderr); the final job with its items."""
        with tqdm(total=job["total"], unit="photo", desc=f"job {job['id']}", disable=not progress,
                  file=sys.stderr) as bar:
            while job["status"] in RUNNING_JOB:
                time.sleep(poll_s)
                job = self.job(job["id"])
                bar.total = job["total"]
                bar.update(job["done"] + job["failed"] - bar.n)
                bar.set_postfix(failed=job["failed"], refresh=False)
        return self.job(job["id"], items=True)


def _upload(stack: ExitStack, path: Path) -> tuple[str, Any, str]:
    kind = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
    return path.name, stack.enter_context(path.open("rb")), kind


def _backoff(attempt: int) -> float:
    return min(0.5 * 2 ** attempt, MAX_BACKOFF_S)


def _retry_after(response: httpx.Response, attempt: int) -> float:
    try:
        return min(max(float(response.headers["Retry-After"]), 0.0), MAX_BACKOFF_S)
    except (KeyError, ValueError):
        return _backoff(attempt)


# ------------------------------------------------------------------------------------- commands


def _identify(client: Client, args: argparse.Namespace) -> int:
    if (args.lat is None) != (args.lon is None):
        return _usage("give both --lat and --lon, or neither")
    if not 1 <= len(args.photo) <= MAX_PHOTOS:
        return _usage(f"1 to {MAX_PHOTOS} photos of one surface, got {len(args.photo)}")
    missing = [str(p) for p in args.photo if not p.is_file()]
    if missing:
        return _usage(f"{', '.join(missing)}: no such file")
    answer = client.identify(args.photo, args.lat, args.lon, args.top_k)
    if args.json:
        print(json.dumps(answer, indent=2))
    else:
        print(_identify_text(answer))
    return EXIT_NOT_SUCCESS if answer["novel"] or answer.get("ambiguous") else EXIT_OK


def _identify_text(answer: dict) -> str:
    candidates = answer["candidates"]
    threshold = f"threshold {answer['threshold']:g} ({answer['threshold_source']})"
    if answer["novel"]:
        best = f"; best {candidates[0]['external_ref']} scored {candidates[0]['score']}" if candidates else ""
        lines = [f"novel surface: no tree reaches the {threshold}{best}"]
    elif answer.get("ambiguous"):
        lines = [f"ambiguous: the best trees are {answer['margin']:g} verified matches apart, "
                 f"under the {answer['min_margin']:g} that name one tree ({threshold})"]
    else:
        top = candidates[0]
        lines = [f"{top['external_ref']} (tree {top['tree_id']}, surface {top['surface_label']}): "
                 f"score {top['score']}, {threshold}"]
    lines += [f"  {c['rank']}. {c['external_ref']:<24} score {c['score']:>5}  surface {c['surface_label']}"
              for c in candidates]
    return "\n".join(lines)


def _enroll(client: Client, args: argparse.Namespace) -> int:
    if (args.lat is None) != (args.lon is None):
        return _usage("give both --lat and --lon, or neither")
    if not args.folder.is_dir():
        return _usage(f"{args.folder}: not a folder")
    photos = sorted(p for p in args.folder.iterdir() if p.is_file() and is_photo(p))
    if not photos:
        return _usage(f"{args.folder}: no photos (JPEG, PNG, WebP, HEIC) in it")
    tree, created = client.find_or_create_tree(args.tree, species=args.species, latitude=args.lat,
                                               longitude=args.lon)
    label = args.surface or (args.folder.name if args.folder.name.startswith(args.tree + "_")
                             else client.next_surface_label(tree))
    job = client.enroll(tree["external_ref"], label, photos)
    print(f"tree {tree['external_ref']} (id {tree['id']}, {'created' if created else 'existing'}), "
          f"surface {label}: job {job['id']} queued with {job['total']} photos")
    if not args.wait:
        print(f"follow it with: barkid client job {job['id']} --wait")
        return EXIT_OK
    return _report(client.wait(job, args.poll, progress=not args.quiet))


def _job(client: Client, args: argparse.Namespace) -> int:
    job = client.job(args.job_id, items=True)
    if args.wait and job["status"] in RUNNING_JOB:
        job = client.wait(job, args.poll, progress=not args.quiet)
    return _report(job)


def _report(job: dict) -> int:
    """Print a job's outcome and its failed photos with their reasons; its exit code."""
    cancelled = f", {job['cancelled']} cancelled" if job.get("cancelled") else ""
    print(f"job {job['id']} {job['status']}: {job['done']} enrolled, {job['failed']} failed{cancelled}, "
          f"{job['pending']} pending of {job['total']}" + (f" ({job['error']})" if job.get("error") else ""))
    for item in job.get("items") or []:
        if item["status"] == "failed":
            print(f"  failed {item['file_name']}: {item['error']}")
    if job["status"] in RUNNING_JOB:
        return EXIT_OK
    return EXIT_OK if job["status"] == "done" and job["failed"] == 0 else EXIT_NOT_SUCCESS


def _jobs(client: Client, args: argparse.Namespace) -> int:
    try:
        jobs = client.jobs(args.status, args.limit, args.all)
    except ApiError as exc:
        if exc.status in {404, 405}:  # a service from before job listing
            print(f"barkid client: this service does not list jobs (GET /v1/enrollments answered {exc.status} "
                  f"{exc.title}); show one job with `barkid client job ID`", file=sys.stderr)
            return EXIT_ANSWERED_ERROR
        raise
    print(f"{'id':>6}  {'status':<10} {'done':>6} {'failed':>6} {'total':>6}  created")
    for job in jobs:
        print(f"{job['id']:>6}  {job['status']:<10} {job['done']:>6} {job['failed']:>6} {job['total']:>6}  "
              f"{job['created']}")
    return EXIT_OK


def _usage(message: str) -> int:
    print(f"barkid client: {message}", file=sys.stderr)
    return EXIT_USAGE


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--url", default=os.environ.get("BARKID_URL", DEFAULT_URL),
                        help=f"the service (default: BARKID_URL, else {DEFAULT_URL})")
    common.add_argument("--retries", type=int, default=4, help="retries of a call on a lost connection or a 503 (default 4)")
    common.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for an answer (default 120)")
    parser = argparse.ArgumentParser(prog="barkid client", description="Talk to a barkid service; the API key is "
                                     "read from BARKID_API_KEY. Exit codes: 0 done, 1 error answer, 2 usage, "
                                     "3 unreachable, 4 novel / ambiguous / failed photos.")
    commands = parser.add_subparsers(dest="command", required=True)
    identify = commands.add_parser("identify", parents=[common],
                                   help=f"identify the tree of a bark photo (or up to {MAX_PHOTOS} of one surface)")
    identify.add_argument("photo", type=Path, nargs="+", help="photos of one surface, answered as one")
    identify.add_argument("--lat", type=float, help="where the photo was taken (WGS84, with --lon)")
    identify.add_argument("--lon", type=float)
    identify.add_argument("--top-k", type=int, help="trees to list (default: the service's)")
    identify.add_argument("--json", action="store_true", help="print the service's answer as JSON")
    waiting = argparse.ArgumentParser(add_help=False)
    waiting.add_argument("--wait", action="store_true", help="follow the job with a progress bar until it ends")
    waiting.add_argument("--poll", type=float, default=1.0, help="seconds between polls (default 1)")
    waiting.add_argument("--quiet", action="store_true", help="no progress bar")
    enroll = commands.add_parser("enroll", parents=[common, waiting],
                                 help="enroll a folder of photos of one surface as a bulk job")
    enroll.add_argument("tree", help="the tree's external ref (created when new)")
    enroll.add_argument("folder", type=Path, help="a folder of photos of one bark surface")
    enroll.add_argument("--surface", help="surface label (default: the folder's name when it is <tree>_..., "
                        "else the tree's next frame); an existing label adds the photos to that surface")
    enroll.add_argument("--species", help="species of a new tree")
    enroll.add_argument("--lat", type=float, help="location of a new tree (WGS84, with --lon)")
    enroll.add_argument("--lon", type=float)
    job = commands.add_parser("job", parents=[common, waiting], help="show one bulk job and its failed photos")
    job.add_argument("job_id", type=int)
    jobs = commands.add_parser("jobs", parents=[common], help="list bulk jobs")
    jobs.add_argument("--status", help="only jobs in this state")
    jobs.add_argument("--limit", type=int, default=50, help="jobs per page (default 50)")
    jobs.add_argument("--all", action="store_true", help="every page, not only the first")
    return parser


COMMANDS = {"identify": _identify, "enroll": _enroll, "job": _job, "jobs": _jobs}


def cli(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    key = os.environ.get("BARKID_API_KEY", "")
    if not key:
        return _usage("set BARKID_API_KEY to an API key (barkid keys create --role identify|enroll)")
    if args.retries < 0 or args.timeout <= 0:
        return _usage("--retries must be ≥ 0 and --timeout > 0")
    try:
        url = httpx.URL(args.url)
    except httpx.InvalidURL as exc:
        return _usage(f"--url {args.url!r}: {exc}")
    if url.scheme not in {"http", "https"} or not url.host:
        return _usage(f"--url {args.url!r}: not an http:// or https:// URL")
    client = Client(args.url, key, retries=args.retries, timeout=args.timeout)
    try:
        return COMMANDS[args.command](client, args)
    except ApiError as exc:
        print(f"barkid client: {exc}", file=sys.stderr)
        return EXIT_ANSWERED_ERROR
    except Unreachable as exc:
        print(f"barkid client: the service does not answer: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    except KeyboardInterrupt:
        print("\nbarkid client: interrupted (a queued job goes on: `barkid client job ID --wait`)", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        client.http.close()


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
