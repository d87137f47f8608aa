"""Field photos through the real service: bark enrolled square-on, queried as people take photos.

    .venv/bin/python benchmarks/field_photos.py run [--work DIR] [--enrolled 16] [--novel 6]
                     [--descriptors auto,sift] [--query-enrolled N] [--query-novel N] [--k 256] [--seed 31] [--conditions yaw,pitch,...]
                     [--enroll-views] [--similarity-tolerance T|off] [--check-model M] [--tag NAME]
                     [--px-scale 1,3.2] [--levers served,rescale-both,enrol-scales,...]
    .venv/bin/python benchmarks/field_photos.py sweep [--work DIR] [--query-enrolled 8] [--query-novel 2]
    .venv/bin/python benchmarks/field_photos.py report RESULT.json [RESULT.json ...] --out docs/eval
    .venv/bin/python benchmarks/field_photos.py levers RESULT.json [RESULT.json ...] --out FILE.png

One run:

1. renders (`indexer.synth.field.render_field_surface`) `--enrolled` surfaces and `--novel`
   never-enrolled ones of every bark family: per surface two square-on front-lit photos to
   enroll (with `--enroll-views` also front-lit views turned 35° either way and from 2× away),
   and one side-lit query (standard light, left or right lamp, another hand-held pose) under
   each condition alone — yaw and pitch 20/35/50°, distance 0.5/0.7/1.5/2×, roll 90/180°,
   defocus (a disk of radius 1.5/3/5 px), motion blur (5/10/20 px), low light (2/4/6 stops
   under, brightened again by the phone's gain), JPEG quality 50, 25/50 % of the photo occluded
   or out of frame — on 758 × 225 px photos (the window at 15 px/cm); for the hardest
   conditions also a second photo (the other lamp, another pose) under the same condition;
2. per descriptor of `--descriptors`: an empty data dir with a vocabulary (`--k` words) of six
   other surfaces, a real `barkid serve` on 127.0.0.1 with the photo checks off (every photo is
   searched and measured), the enrolled surfaces enrolled over HTTP, then `POST /v1/identify`
   with each query alone and with each pair of hardest-condition photos, timed on the client
   (`--query-enrolled` / `--query-novel`: the queries of the first N surfaces only); writes
   WORK/result-<descriptor>[-tag].json.
   The threshold is the default (no calibration), as a new deployment serves.
   `--px-scale` renders every photo with that many times the pixels on each side (3.2: a
   phone's pixel count, which the service's working size brings down as it does a 12 MP
   photo); several scales and several `--levers` (LEVERS: the service's environment, or extra
   enrolled rows at other scales) run in one run, one service each, on the same photos, each
   writing WORK/result-<descriptor>-<tag>.json.

`sweep` degrades each surface's as-rendered query beyond what a phone produces (defocus 8/12/16
px, motion 30/45 px, exposure 1/8–1/32 without the gain and 2–4× with clipping, 70/85 %
occluded) and identifies those through one service, to find where each photo check's measure
stops identifying (docs/decisions/photo-checks.md).

Counting as `benchmarks/service_accuracy.py` (`outcome_of`): right (not novel, not ambiguous,
its tree first), wrong, novel, ambiguous; never-enrolled queries novel (what they should be),
named or ambiguous. `report` writes the table (docs/eval/field_photos.md's figures), one
picture per condition (the query at its middle strength beside its best match) and the photo
checks' evidence: each measure of the photos identified and of those missed, and the share each
candidate limit would refuse. Prints one line per descriptor `field_photos descriptor=D ...`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.service_accuracy import barkid, machine, outcome_of, percentiles_ms  # noqa: E402
from tests.support.server import Server  # noqa: E402

# condition -> (FieldShot field, strengths); "as rendered" is the side-lit query with nothing done.
CONDITIONS: dict[str, tuple[str, tuple]] = {
    "as rendered": ("yaw_deg", (0.0,)),
    "yaw": ("yaw_deg", (20.0, 35.0, 50.0)),
    "pitch": ("pitch_deg", (20.0, 35.0, 50.0)),
    "distance": ("distance", (0.5, 0.7, 1.5, 2.0)),
    "roll": ("roll_deg", (90, 180)),
    "defocus": ("defocus_px", (1.5, 3.0, 5.0)),
    "motion": ("motion_px", (5.0, 10.0, 20.0)),
    "low light": ("light", (1 / 4, 1 / 16, 1 / 64)),
    "jpeg": ("jpeg_quality", (50,)),
    "occluded": ("occluded", (0.25, 0.5)),
    "out of frame": ("out_of_frame", (0.25, 0.5)),
}
# The hardest strengths, queried again with a second photo of the same condition.
HARDEST = (("yaw", 50.0), ("pitch", 50.0), ("distance", 2.0), ("occluded", 0.5), ("defocus", 5.0),
           ("motion", 20.0), ("low light", 1 / 64))
UNITS = {"yaw": "°", "pitch": "°", "distance": "×", "roll": "°", "defocus": " px", "motion": " px",
         "low light": " stops", "jpeg": "", "occluded": " %", "out of frame": " %", "as rendered": ""}
VOCABULARY_SURFACES = 6
# Beyond what a phone produces, to find where each photo check's measure stops identifying:
# the as-rendered query of each surface degraded further (`sweep`).
SWEEP: dict[str, tuple] = {
    "sweep defocus": (8.0, 12.0, 16.0),
    "sweep motion": (30.0, 45.0),
    "sweep under-exposed": (1 / 8, 1 / 16, 1 / 32),
    "sweep over-exposed": (2.0, 3.0, 4.0),
    "sweep occluded": (0.7, 0.85),
}
FAMILIES_ALL = ("elm", "redpine", "lenticel", "birch", "blocky")
# What a lever changes in one run (`--levers`): the service's environment, or extra enrolled rows
# (each enrolled photo also sent resized so that the service detects it at these multiples of
# its own detection scale).
LEVERS: dict[str, dict] = {
    "served": {},
    "rescale-2": {"env": {"BARKID_QUERY_RESCALE": "2"}},
    "rescale-0.5": {"env": {"BARKID_QUERY_RESCALE": "0.5"}},
    "rescale-both": {"env": {"BARKID_QUERY_RESCALE": "0.5,2"}},
    "enrol-scales": {"enrol_scales": (0.5, 2.0)},
    "affine": {"env": {"BARKID_CHECK_MODEL": "affine"}},
    "homography": {"env": {"BARKID_CHECK_MODEL": "homography"}},
    "tilts": {"env": {"BARKID_QUERY_TILTS": "1.22,1.56"}},
    "tilts-affine": {"env": {"BARKID_QUERY_TILTS": "1.22,1.56", "BARKID_CHECK_MODEL": "affine"}},
    "tilts-homography": {"env": {"BARKID_QUERY_TILTS": "1.22,1.56", "BARKID_CHECK_MODEL": "homography"}},
    "tilts3-affine": {"env": {"BARKID_QUERY_TILTS": "1.22,1.56,2", "BARKID_CHECK_MODEL": "affine"}},
    "tilt1.4-affine": {"env": {"BARKID_QUERY_TILTS": "1.4", "BARKID_CHECK_MODEL": "affine"}},
    "tilt1.56-affine": {"env": {"BARKID_QUERY_TILTS": "1.56", "BARKID_CHECK_MODEL": "affine"}},
    # The threshold and tree margin fitted to the gallery's own impostors after enrollment (served
    # as fitted: `replace`), instead of the defaults a deployment serves before any calibration.
    "gallery-threshold": {"env": {"BARKID_RECALIBRATION": "replace"}, "recalibrate": True},
    "gallery-threshold-tilts": {"env": {"BARKID_RECALIBRATION": "replace", "BARKID_QUERY_TILTS": "1.22,1.56",
                                        "BARKID_CHECK_MODEL": "affine"}, "recalibrate": True},
}


@dataclass(frozen=True)
class Query:
    """One query: its photo files (1 or 2), its surface's tree (None: never enrolled), the condition."""

    files: tuple[str, ...]
    tree: str | None
    condition: str
    strength: float


def strength_label(condition: str, strength: float) -> str:
    if condition == "low light":
        return f"{round(-math.log2(strength))} stops"
    if condition in ("occluded", "out of frame"):
        return f"{strength * 100:.0f} %"
    return f"{strength:g}{UNITS.get(condition, '')}"


def render(work: Path, args: argparse.Namespace) -> dict:
    """Render every photo of the run under WORK/photos (once per seed and size); the manifest."""
    from indexer.synth.cropped import Shot, render_cropped_surface
    from indexer.synth.field import FieldShot, render_field_surface

    folder = photos_dir(work, args.px_scale)
    manifest_path = folder / "manifest.json"
    conditions = selected_conditions(args)
    key = {"seed": args.seed, "enrolled": args.enrolled, "novel": args.novel, "px_scale": args.px_scale,
           "conditions": conditions}
    if manifest_path.exists() and json.loads(manifest_path.read_text())["key"] == key:
        return json.loads(manifest_path.read_text())
    shutil.rmtree(folder, ignore_errors=True)
    surfaces = []
    for index in tqdm(range(args.enrolled + args.novel), desc="render", unit="surface"):
        enrolled = index < args.enrolled
        side = "left" if index % 2 == 0 else "right"
        other = "right" if side == "left" else "left"
        shots, names = [], []
        px = {"px_scale": args.px_scale}
        if enrolled:
            front = [FieldShot(Shot("standard", "front", pose), **px) for pose in (0, 1)]
            views = [FieldShot(Shot("standard", "front", 4), yaw_deg=35.0, **px),
                     FieldShot(Shot("standard", "front", 5), yaw_deg=-35.0, **px),
                     FieldShot(Shot("standard", "front", 6), distance=2.0, **px)]
            shots += front + views
            names += ["enrol_0", "enrol_1", "view_yaw35", "view_yaw-35", "view_far"]
        for condition in conditions:
            field, strengths = CONDITIONS[condition]
            for strength in strengths:
                shots.append(FieldShot(Shot("standard", side, 2), **{field: strength}, **px))
                names.append(f"{condition.replace(' ', '-')}_{strength:g}")
                if (condition, strength) in HARDEST:
                    shots.append(FieldShot(Shot("standard", other, 3), **{field: strength}, **px))
                    names.append(f"{condition.replace(' ', '-')}_{strength:g}_second")
        entry, photos = render_field_surface(args.seed, index, shots, families=FAMILIES_ALL)
        label = f"S{index:03d}"
        (folder / label).mkdir(parents=True)
        for name, data in zip(names, photos):
            (folder / label / f"{label}_{name}.jpg").write_bytes(data)
        surfaces.append({"label": label, "tree": f"T{index:03d}", "enrolled": enrolled, "family": entry["family"],
                         "photos": names, "shots": entry["photos"]})
    train = folder / "vocabulary"
    for index in range(VOCABULARY_SURFACES):
        number = 10_000 + index
        _, photos = render_cropped_surface(args.seed, number, [Shot("standard", light, pose)
                                                               for light in ("front", "left") for pose in (0, 1)],
                                           families=FAMILIES_ALL)
        (train / f"V{index}").mkdir(parents=True)
        for i, data in enumerate(photos):
            (train / f"V{index}" / f"V{index}_{i}.jpg").write_bytes(data)
    manifest = {"key": key, "surfaces": surfaces, "vocabulary": str(train.relative_to(work))}
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return manifest


def photos_dir(work: Path, px_scale: float) -> Path:
    """WORK/photos for the 15 px/cm photos, WORK/photos-px<scale> for `--px-scale`'s."""
    return work / ("photos" if px_scale == 1 else f"photos-px{px_scale:g}")


def selected_conditions(args: argparse.Namespace) -> list[str]:
    """`--conditions` (always with "as rendered"), else every condition."""
    if not args.conditions:
        return list(CONDITIONS)
    return ["as rendered"] + [c for c in args.conditions.split(",") if c != "as rendered"]


def queries_of(manifest: dict, conditions: list[str], known: int | None = None,
               never: int | None = None) -> list[Query]:
    """The queries of the first `known` enrolled and `never` never-enrolled surfaces (None: all)."""
    out = []
    enrolled = [s for s in manifest["surfaces"] if s["enrolled"]][:known]
    novel = [s for s in manifest["surfaces"] if not s["enrolled"]][:never]
    for surface in enrolled + novel:
        tree = surface["tree"] if surface["enrolled"] else None
        for condition in conditions:
            for strength in CONDITIONS[condition][1]:
                stem = f"{surface['label']}/{surface['label']}_{condition.replace(' ', '-')}_{strength:g}"
                out.append(Query((stem + ".jpg",), tree, condition, strength))
                if (condition, strength) in HARDEST:
                    out.append(Query((stem + ".jpg", stem + "_second.jpg"), tree, condition, strength))
    return out


def sweep_photos(work: Path, manifest: dict, known: int, never: int) -> list[Query]:
    """Write the SWEEP degradations of each surface's as-rendered query (the first `known`
    enrolled and `never` never-enrolled surfaces) beside it; their queries."""
    import cv2
    import numpy as np

    from indexer.core.imageio import decode_image, encode_jpeg
    from indexer.synth.field import blur_photo, hide_bark

    enrolled = [s for s in manifest["surfaces"] if s["enrolled"]][:known]
    novel = [s for s in manifest["surfaces"] if not s["enrolled"]][:never]
    queries = []
    for number, surface in enumerate(enrolled + novel):
        label = surface["label"]
        base = decode_image((photos_dir(work, 1) / label / f"{label}_as-rendered_0.jpg").read_bytes())
        rng = np.random.default_rng(number)
        for condition, strengths in SWEEP.items():
            for strength in strengths:
                kind = condition.split(" ", 1)[1]
                if kind in ("defocus", "motion"):
                    blurred = blur_photo(base.astype(np.float32), strength if kind == "defocus" else 0.0,
                                         strength if kind == "motion" else 0.0, rng)
                    pixels = np.clip(blurred, 0, 255).astype(np.uint8)
                elif kind == "occluded":
                    pixels = hide_bark(base, strength, 0.0, rng)
                else:
                    pixels = cv2.convertScaleAbs(base, alpha=strength)
                name = f"{label}/{label}_{condition.replace(' ', '-')}_{strength:g}.jpg"
                (photos_dir(work, 1) / name).write_bytes(encode_jpeg(pixels, 92))
                queries.append(Query((name,), surface["tree"] if surface["enrolled"] else None, condition, strength))
    return queries


def sweep(args: argparse.Namespace) -> Path:
    """The SWEEP queries through one service (`--descriptors`' first), the photo checks off."""
    work = args.work
    manifest = json.loads((photos_dir(work, 1) / "manifest.json").read_text())
    queries = sweep_photos(work, manifest, args.query_enrolled, args.query_novel)
    descriptor = args.descriptors.split(",")[0]
    one = run_descriptor(work, manifest, descriptor, queries, args)
    path = work / f"result-{descriptor}-sweep.json"
    path.write_text(json.dumps({"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                                             if k != "func"}, "machine_after": machine(), "runs": [one]}))
    return path


def scaled_copy(data: bytes, factor: float) -> bytes | None:
    """The photo resized so that the service's enrolment (SIFT's φ and working size) detects it at
    `factor` × the scale it detects the photo itself at; None where the working size forbids it."""
    import cv2

    from indexer.core.imageio import decode_image, encode_jpeg
    from indexer.core.keypoints import working_factor
    from indexer.core.signatures import SIGNATURE_PRESETS

    conf = SIGNATURE_PRESETS["sift"]
    image = decode_image(data)
    h, w = image.shape[:2]
    resize = conf.phi * factor / working_factor(w, h, conf.phi, conf.max_side)
    if working_factor(int(round(w * resize)), int(round(h * resize)), conf.phi, conf.max_side) > conf.phi + 1e-6:
        return None
    size = (int(round(w * resize)), int(round(h * resize)))
    return encode_jpeg(cv2.resize(image, size, interpolation=cv2.INTER_AREA if resize < 1 else cv2.INTER_LINEAR), 95)


def recalibrate(api: httpx.Client, timeout_s: float = 1800.0) -> dict:
    """Recalibrate the threshold from the gallery (`POST /v1/admin/recalibrate`) and wait for it."""
    started = api.post("/v1/admin/recalibrate")
    started.raise_for_status()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = api.get("/v1/admin/recalibrate").json()
        if state["status"] in ("done", "failed"):
            if state["status"] == "failed":
                raise RuntimeError(f"recalibration failed: {state}")
            return state
        time.sleep(1.0)
    raise TimeoutError("recalibration did not finish")


def enroll(api: httpx.Client, photos: Path, manifest: dict, views: bool, scales: tuple = ()) -> dict:
    """One tree and one surface per enrolled surface (with `scales`: each photo also as its
    `scaled_copy` at each factor); image id -> photo file."""
    images = {}
    for surface in tqdm([s for s in manifest["surfaces"] if s["enrolled"]], desc="enroll", unit="surface"):
        tree = api.post("/v1/trees", json={"external_ref": surface["tree"]})
        tree.raise_for_status()
        names = [n for n in surface["photos"] if n.startswith("enrol") or (views and n.startswith("view"))]
        files = [("photos", (f"{surface['label']}_{n}.jpg",
                             (photos / surface["label"] / f"{surface['label']}_{n}.jpg").read_bytes(), "image/jpeg"))
                 for n in names]
        for factor in scales:
            copies = [(f"{name[:-4]}_x{factor:g}.jpg", scaled_copy(data, factor)) for _, (name, data, _) in files
                      if "_x" not in name]
            files += [("photos", (name, data, "image/jpeg")) for name, data in copies if data is not None]
        answer = api.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": surface["label"]})
        if answer.status_code != 201:
            raise RuntimeError(f"enrolling {surface['label']}: {answer.status_code} {answer.text}")
        for image in answer.json()["images"]:
            images[image["id"]] = f"{surface['label']}/{image['file_name'].split('_x')[0].removesuffix('.jpg')}.jpg"
    return images


def identify_all(api: httpx.Client, photos: Path, queries: list[Query], desc: str) -> list[dict]:
    rows = []
    for query in tqdm(queries, desc=desc, unit="query"):
        files = [("photo", (Path(f).name, (photos / f).read_bytes(), "image/jpeg")) for f in query.files]
        start = time.perf_counter()
        answer = api.post("/v1/identify", files=files)
        wall = time.perf_counter() - start
        if answer.status_code != 200:
            raise RuntimeError(f"identify {query.files}: {answer.status_code} {answer.text}")
        body = answer.json()
        best = body["candidates"][0] if body["candidates"] else None
        rows.append({**asdict(query), "outcome": outcome_of(body, query.tree), "wall_s": wall,
                     "best_tree": best["external_ref"] if best else None, "best_score": best["score"] if best else 0,
                     "best_image": best["image_id"] if best else None,
                     "matches": [m["query"] + m["image"] for m in best["matches"]] if best else [],
                     "query_photo": best["query_photo"] if best else 0, "photos": body["photos"],
                     "threshold": body["threshold"], "descriptor_model": body["descriptor_model"],
                     "rescaled": "rescale" in body.get("stages_ms", {})})
    return rows


def run_descriptor(work: Path, manifest: dict, descriptor: str, queries: list[Query], args: argparse.Namespace,
                   lever: str = "") -> dict:
    """One service (`descriptor`, `lever` of LEVERS) in an empty data dir: enroll, identify."""
    tag = "-".join(part for part in (args.tag, lever) if part)
    out = work / (descriptor + (f"-{tag}" if tag else ""))
    shutil.rmtree(out, ignore_errors=True)
    data_dir = out / "data"
    data_dir.mkdir(parents=True)
    barkid("index", "vocab", str(work / manifest["vocabulary"]), "--k", str(args.k), "--descriptor", descriptor,
           "--data-dir", str(data_dir))
    key = barkid("keys", "create", "--role", "admin", "--label", "field photos", "--data-dir", str(data_dir)).strip()
    env = {"BARKID_PHOTO_CHECKS": "false"}
    if args.similarity_tolerance:
        env["BARKID_SIMILARITY_TOLERANCE"] = args.similarity_tolerance
    if args.check_model:
        env["BARKID_CHECK_MODEL"] = args.check_model
    env.update(LEVERS.get(lever, {}).get("env", {}))
    server = Server(data_dir, extra_env=env, extra_args=("--descriptor", descriptor))
    server.start(timeout=300)
    photos = photos_dir(work, getattr(args, "px_scale", 1.0))
    try:
        with server.client(key, timeout=300) as api:
            images = enroll(api, photos, manifest, args.enroll_views, LEVERS.get(lever, {}).get("enrol_scales", ()))
            if LEVERS.get(lever, {}).get("recalibrate"):
                recalibrate(api)
            index = api.get("/readyz").json()
            rows = identify_all(api, photos, queries, f"identify {descriptor} {tag}")
    finally:
        server.stop()
    return {"descriptor": descriptor, "tag": tag, "images": images, "rows": rows, "lever": lever,
            "px_scale": getattr(args, "px_scale", 1.0), "enrolled_rows": len(images), "readyz": index,
            "index_bytes": sum(f.stat().st_size for f in data_dir.glob("*.faiss*")),
            "database_bytes": (data_dir / "barkid.sqlite").stat().st_size}


def run(args: argparse.Namespace) -> Path:
    """Every (px scale, lever, descriptor) of the arguments in one run, the same photos for each."""
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    before = machine()
    levers = args.levers.split(",") if args.levers else [""]
    unknown = [lever for lever in levers if lever and lever not in LEVERS]
    if unknown:
        raise SystemExit(f"unknown levers {unknown}; known: {', '.join(LEVERS)}")
    scales = [float(v) for v in str(args.px_scale).split(",")]
    for px_scale in scales:
        one_scale = argparse.Namespace(**{**vars(args), "px_scale": px_scale})
        if len(scales) > 1 or px_scale != 1:
            one_scale.tag = "-".join(part for part in (args.tag, f"px{px_scale:g}") if part)
        manifest = render(work, one_scale)
        queries = queries_of(manifest, selected_conditions(args), args.query_enrolled, args.query_novel)
        for lever in levers:
            for descriptor in args.descriptors.split(","):
                one = run_descriptor(work, manifest, descriptor, queries, one_scale, lever)
                result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(one_scale).items()
                                       if k != "func"},
                          "photo_size": manifest["surfaces"][0]["shots"][0]["size"], "machine_before": before,
                          "machine_after": machine(), "manifest": manifest, "runs": [one]}
                path = work / f"result-{descriptor}{'-' + one['tag'] if one['tag'] else ''}.json"
                path.write_text(json.dumps(result))
                print(summary_line(one), flush=True)
    return work


def rates(rows: list[dict]) -> dict:
    known = [r for r in rows if r["tree"] is not None]
    novel = [r for r in rows if r["tree"] is None]
    ms = percentiles_ms([r["wall_s"] for r in rows])
    return {"right": sum(r["outcome"] == "right" for r in known) / max(len(known), 1),
            "ambiguous": sum(r["outcome"] == "ambiguous" for r in known) / max(len(known), 1),
            "novel_ok": sum(r["outcome"] == "novel" for r in novel) / max(len(novel), 1),
            "known": len(known), "never": len(novel), "p50_ms": ms["p50"]}


def summary_line(run: dict) -> str:
    single = [r for r in run["rows"] if len(r["files"]) == 1]
    worst = min((rates([r for r in single if (r["condition"], r["strength"]) == key])["right"], key)
                for key in {(r["condition"], r["strength"]) for r in single})
    all_rates = rates(single)
    return (f"field_photos descriptor={run['descriptor']} right={all_rates['right']:.3f} "
            f"novel_ok={all_rates['novel_ok']:.3f} worst={worst[1][0]}:{worst[1][1]:g}={worst[0]:.3f} "
            f"queries={len(run['rows'])} p50_ms={all_rates['p50_ms']:.0f} tag={run['tag']} "
            f"rescaled={sum(r.get('rescaled', False) for r in run['rows'])} rows={run.get('enrolled_rows')}")


def write_report(args: argparse.Namespace) -> None:
    from benchmarks.field_photos_report import write  # matplotlib only for the report

    write(args.results, args.out)


def write_levers(args: argparse.Namespace) -> None:
    from benchmarks.field_photos_levers import write  # matplotlib only for the chart

    write(args.results, args.out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    go = commands.add_parser("run")
    go.add_argument("--work", type=Path, default=Path(os.environ.get("BARKID_DATA_ROOT", "data")) / "field_photos")
    go.add_argument("--enrolled", type=int, default=16)
    go.add_argument("--novel", type=int, default=6)
    go.add_argument("--descriptors", default="auto,sift")
    go.add_argument("--query-enrolled", type=int, default=None, help="query only the first N enrolled surfaces")
    go.add_argument("--query-novel", type=int, default=None, help="query only the first N never-enrolled ones")
    go.add_argument("--k", type=int, default=256)
    go.add_argument("--seed", type=int, default=31)
    go.add_argument("--conditions", default="", help="comma-separated; default: every condition")
    go.add_argument("--enroll-views", action="store_true", help="enroll the turned and far views too")
    go.add_argument("--similarity-tolerance", default="")
    go.add_argument("--check-model", default="", help="similarity | affine | homography (BARKID_CHECK_MODEL)")
    go.add_argument("--tag", default="")
    go.add_argument("--px-scale", default="1", help="pixels per side over the 15 px/cm photo, e.g. 1,3.2: "
                    "3.2 = a phone's pixel count, brought down by the service's working size")
    go.add_argument("--levers", default="", help=f"comma-separated, each its own service: {', '.join(LEVERS)}")
    go.set_defaults(func=run)
    more = commands.add_parser("sweep", parents=[], help="degradations beyond a phone's, for the photo checks")
    more.add_argument("--work", type=Path, default=Path(os.environ.get("BARKID_DATA_ROOT", "data")) / "field_photos")
    more.add_argument("--query-enrolled", type=int, default=8)
    more.add_argument("--query-novel", type=int, default=2)
    more.add_argument("--descriptors", default="sift")
    more.add_argument("--k", type=int, default=256)
    more.add_argument("--enroll-views", action="store_true")
    more.add_argument("--similarity-tolerance", default="")
    more.add_argument("--check-model", default="")
    more.add_argument("--tag", default="sweep")
    more.set_defaults(func=sweep)
    report = commands.add_parser("report")
    report.add_argument("results", type=Path, nargs="+")
    report.add_argument("--out", type=Path, default=Path("docs/eval"))
    report.set_defaults(func=write_report)
    side = commands.add_parser("levers", help="the levers of one run side by side: a table and a bar chart")
    side.add_argument("results", type=Path, nargs="+")
    side.add_argument("--out", type=Path, default=Path("docs/eval/field_photos_levers.png"))
    side.set_defaults(func=write_levers)
    args = parser.parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
