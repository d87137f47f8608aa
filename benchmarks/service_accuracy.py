"""The service's accuracy as a user meets it: enroll each surface from its front-lit photos,
calibrate, identify its side-lit photos and photos of never-enrolled trees over HTTP.

    .venv/bin/python benchmarks/service_accuracy.py run --forest harsh --descriptor sift
                     [--bars $BARKID_DATA_ROOT/bars] [--work $BARKID_DATA_ROOT/servicebars]
                     [--weights-dir DIR] [--normalise clahe:2:8] [--tag NAME]
                     [--limit-surfaces N] [--limit-novel-surfaces N] [--k 1000]
                     [--tilt DEG] [--similarity-tolerance T|off]
    .venv/bin/python benchmarks/service_accuracy.py table RESULT.json [RESULT.json ...]
    .venv/bin/python benchmarks/service_accuracy.py plot RESULT.json [RESULT.json ...] --out scores.png

One run, for a forest (`standard` or `harsh`: BARS/<forest>-forest, the split of
BARS/<forest>-crops/splits.json, the never-enrolled trees of BARS/novel-<forest>-forest) and a
descriptor (`--descriptor` of `barkid serve`):

1. every photo is cropped to its bark window with the manifest (`crop_synth_dataset`, what
   `barkid index enroll` does with a synth folder), once per forest, under WORK/crops/;
2. an empty data dir WORK/<forest>-<descriptor>/data gets a vocabulary trained on the
   train-split surfaces (`barkid index vocab`) and an admin key (`barkid keys create`);
3. a real `barkid serve --descriptor D` on 127.0.0.1 (`tests/support/server.py`); over HTTP,
   one tree per tree id (`POST /v1/trees`) and, for every validation and test surface, one
   surface labelled with its surface id from its 4 front-lit photos
   (`POST /v1/trees/{id}/surfaces`);
4. the service stopped, `barkid calibrate` on its database (positives: the validation
   surfaces' side-lit photos; negatives: every photo of the train-split surfaces, never
   enrolled), the service started again (it reads the threshold on every query; the restart
   keeps one writer on the index file while calibrate opens it);
5. `POST /v1/identify` for every side-lit photo of the test surfaces (8 per surface) and every
   photo of the never-enrolled forest, one at a time, timed on the client. With `--tilt DEG`
   each of those queries is first seen obliquely: the crop as a camera turned DEG about the
   bark's vertical axis takes it (`tilt_homography`), as a field photo is taken, while the
   enrolled photos stay square on.

`--similarity-tolerance` sets BARKID_SIMILARITY_TOLERANCE for the service and `barkid calibrate`
(`off`: GV's count alone).

Counting (`outcome_of`): a test query is `right` when the answer is not novel, not ambiguous and
names its tree first; `ambiguous` answers are never right (no single tree is named; how many had
the right tree first is counted apart); `wrong` names another tree; `novel` is novel. A
never-enrolled query is `novel` (what it should be), `named` or `ambiguous`. Writes
WORK/<forest>-<descriptor>[-limN]/result.json and prints one line
`service_accuracy forest=F descriptor=D right=R novel_ok=N p50_ms=P ...`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from models.paths import data_root  # noqa: E402
from tests.support.server import REPO, Server  # noqa: E402

FRONT = "front"
SIDE = ("left", "right")
TEST_OUTCOMES = ("right", "wrong", "novel", "ambiguous")
NOVEL_OUTCOMES = ("novel", "named", "ambiguous")
BARKID = [sys.executable, "-m", "app.cli"]


# ------------------------------------------------------------------------- what a manifest holds


@dataclass(frozen=True)
class SurfacePhotos:
    """One surface of a synth manifest: its tree and its photos' file names (relative to the
    surface's crop folder) by placement of the tripod lamp."""

    surface_id: str
    tree_id: str
    front: tuple[str, ...]
    side: tuple[str, ...]


def placement(entry: dict) -> str:
    """The tripod placement that lit one manifest photo: "front" (azimuth ≈ 0°), "left" or
    "right" (`indexer.synth.lights.LIGHTS`; under standard and harsh light each surface has the
    three, 4 camera poses each). The photo's `light` field, else its one tripod lamp's name."""
    if "light" in entry:
        return str(entry["light"])
    tripods = [lamp["name"] for lamp in entry.get("lamps", []) if lamp.get("kind") == "tripod"]
    if len(tripods) != 1:
        raise ValueError(f"{entry.get('file')}: not lit by one tripod placement: {entry.get('lamps')}")
    return tripods[0]


def surfaces_of(manifest: dict) -> dict[str, SurfacePhotos]:
    """surface id -> its tree and front-lit / side-lit photo names, for a standard- or
    harsh-light manifest. Raises ValueError on a photo lit otherwise (random or mixed light)."""
    out = {}
    for surface in manifest["surfaces"]:
        front, side = [], []
        for entry in surface["images"]:
            where = placement(entry)
            name = Path(entry["file"]).name
            if where == FRONT:
                front.append(name)
            elif where in SIDE:
                side.append(name)
            else:
                raise ValueError(f"{entry['file']}: light {where!r} is neither front nor side")
        out[surface["surface_id"]] = SurfacePhotos(surface["surface_id"], surface["tree_id"],
                                                   tuple(sorted(front)), tuple(sorted(side)))
    return out


def spread(items: list[str], limit: int | None) -> list[str]:
    """`limit` of the sorted `items`, evenly spread over them (so both families stay in), or all."""
    items = sorted(items)
    if limit is None or limit >= len(items):
        return items
    picks = np.unique(np.linspace(0, len(items) - 1, max(limit, 1)).round().astype(int))
    return [items[i] for i in picks]


# ------------------------------------------------------------------------------------ counting


def outcome_of(answer: dict, tree: str | None) -> str:
    """What one identify answer counts as. tree: the query's true tree (external ref), None for
    a photo of a never-enrolled tree. Test queries: right | wrong | novel | ambiguous;
    never-enrolled: novel | named | ambiguous."""
    if answer["novel"]:
        return "novel"
    if answer["ambiguous"]:
        return "ambiguous"
    if tree is None:
        return "named"
    first = answer["candidates"][0]["external_ref"] if answer["candidates"] else None
    return "right" if first == tree else "wrong"


def right_first(answer: dict, tree: str) -> bool:
    """Whether the answer's first candidate is `tree` (whatever the decision)."""
    return bool(answer["candidates"]) and answer["candidates"][0]["external_ref"] == tree


def tally(outcomes: list[str], names: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """{"count": {name: n}, "rate": {name: n / total}} over `names` (each outcome must be one)."""
    counts = Counter(outcomes)
    unknown = set(counts) - set(names)
    if unknown:
        raise ValueError(f"outcomes {sorted(unknown)} are not among {names}")
    total = len(outcomes)
    return {"count": {n: counts[n] for n in names},
            "rate": {n: (counts[n] / total if total else math.nan) for n in names}}


def percentiles_ms(seconds: list[float]) -> dict[str, float]:
    """p50 / p95 / max of wall times given in seconds, in milliseconds."""
    ms = np.asarray(seconds, np.float64) * 1e3
    if not len(ms):
        return {"p50": math.nan, "p95": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


# ------------------------------------------------------------------------------------ the run


def barkid(*args: str, env: dict[str, str] | None = None) -> str:
    """Run one `barkid` command from the repository (with `env` added to the environment); its
    stdout (stderr passes through)."""
    done = subprocess.run([*BARKID, *args], cwd=REPO, stdout=subprocess.PIPE, text=True,
                          env={**os.environ, **(env or {})})
    if done.returncode != 0:
        raise RuntimeError(f"barkid {' '.join(args[:2])} exited with {done.returncode}")
    return done.stdout


def cropped(forest: Path, work: Path) -> Path:
    """The bark-window crops of a synth forest, made once: WORK/crops/<forest name>/<surface>/."""
    from indexer.pipeline.photos import crop_synth_dataset  # cv2: only when a run needs it

    out = work / "crops" / forest.name
    done = out / ".complete"
    if not done.exists():
        crop_synth_dataset(forest, out)
        done.touch()
    return out


def tilt_homography(width: int, height: int, degrees: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The view of a `width` × `height` photo from a camera turned `degrees` about the vertical
    axis through its centre (focal length = the width, ≈ 53° field of view): H = K·R·K⁻¹, moved
    so that the largest upright rectangle inside the warped photo starts at (0, 0), and scaled
    down where that rectangle is longer than the photo (a turned camera magnifies one side). Vertical lines
    stay vertical under this turn; the rectangle spans the inner vertical edges and the lower of
    the top corners to the higher of the bottom ones. Returns (H (3, 3) float64, that rectangle's
    (width, height))."""
    f, cx, cy = float(width), (width - 1) / 2.0, (height - 1) / 2.0
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    t = math.radians(degrees)
    r = np.array([[math.cos(t), 0, math.sin(t)], [0, 1.0, 0], [-math.sin(t), 0, math.cos(t)]])
    h = k @ r @ np.linalg.inv(k)
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [width - 1, height - 1, 1], [0, height - 1, 1]], float)
    warped = corners @ h.T
    warped = warped[:, :2] / warped[:, 2:]
    (tl, tr, br, bl) = warped
    x0, x1 = max(tl[0], bl[0]), min(tr[0], br[0])
    y0, y1 = max(tl[1], tr[1]), min(bl[1], br[1])
    if not (x1 - x0 >= 64 and y1 - y0 >= 64):
        raise ValueError(f"a turn of {degrees}° leaves no usable view of a {width}×{height} photo")
    zoom = min(1.0, max(width, height) / max(x1 - x0 + 1, y1 - y0 + 1))  # no larger than the photo
    shift = np.array([[zoom, 0, -x0 * zoom], [0, zoom, -y0 * zoom], [0, 0, 1.0]])
    return shift @ h, (int(math.floor((x1 - x0) * zoom)) + 1, int(math.floor((y1 - y0) * zoom)) + 1)


def tilted(photo: Path, degrees: float, folder: Path) -> Path:
    """`photo` seen turned `degrees` (`tilt_homography`), written once as folder/<surface>/<name>."""
    import cv2  # only when a run tilts

    out = folder / photo.parent.name / photo.name
    if not out.exists():
        image = cv2.imread(str(photo), cv2.IMREAD_COLOR)
        h, size = tilt_homography(image.shape[1], image.shape[0], degrees)
        out.parent.mkdir(parents=True, exist_ok=True)
        view = cv2.warpPerspective(image, h, size, flags=cv2.INTER_AREA)
        cv2.imwrite(str(out), view, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return out


def link_surfaces(crops: Path, surfaces: list[str], folder: Path) -> Path:
    """A Bark-Id layout folder of symlinks to the crop folders of `surfaces` (what `barkid index
    vocab` trains on)."""
    folder.mkdir(parents=True, exist_ok=True)
    for surface in surfaces:
        link = folder / surface
        if not link.exists():
            link.symlink_to(crops / surface, target_is_directory=True)
    return folder


def enroll(api: httpx.Client, crops: Path, surfaces: dict[str, SurfacePhotos], enrolled: list[str]) -> dict:
    """One tree per tree id, one surface per surface id from its front-lit photos. Returns
    {"trees": n, "surfaces": n, "photos": n, "seconds": s}."""
    start = time.perf_counter()
    tree_ids: dict[str, int] = {}
    photos = 0
    for surface_id in tqdm(enrolled, desc="enroll", unit="surface"):
        surface = surfaces[surface_id]
        if surface.tree_id not in tree_ids:
            answer = api.post("/v1/trees", json={"external_ref": surface.tree_id})
            answer.raise_for_status()
            tree_ids[surface.tree_id] = answer.json()["id"]
        files = [("photos", (name, (crops / surface_id / name).read_bytes(), "image/jpeg")) for name in surface.front]
        answer = api.post(f"/v1/trees/{tree_ids[surface.tree_id]}/surfaces", files=files,
                          data={"label": surface_id})
        if answer.status_code != 201:
            raise RuntimeError(f"enrolling {surface_id}: {answer.status_code} {answer.text}")
        photos += len(files)
    return {"trees": len(tree_ids), "surfaces": len(enrolled), "photos": photos,
            "seconds": time.perf_counter() - start}


def identify_all(api: httpx.Client, queries: list[tuple[Path, str | None]], desc: str) -> list[dict]:
    """POST each query photo to /v1/identify, one at a time; per query its outcome, the two best
    trees and scores, the decision's threshold and margin, and the client's wall time."""
    rows = []
    for photo, tree in tqdm(queries, desc=desc, unit="photo"):
        data = photo.read_bytes()
        start = time.perf_counter()
        answer = api.post("/v1/identify", files={"photo": (photo.name, data, "image/jpeg")})
        wall = time.perf_counter() - start
        if answer.status_code != 200:
            raise RuntimeError(f"identify {photo}: {answer.status_code} {answer.text}")
        body = answer.json()
        candidates = body["candidates"]
        rows.append({"photo": photo.name, "tree": tree, "outcome": outcome_of(body, tree),
                     "right_first": right_first(body, tree) if tree else None,
                     "best_tree": candidates[0]["external_ref"] if candidates else None,
                     "best_score": candidates[0]["score"] if candidates else 0,
                     "second_score": candidates[1]["score"] if len(candidates) > 1 else 0,
                     "threshold": body["threshold"], "threshold_source": body["threshold_source"],
                     "min_margin": body["min_margin"], "descriptor_model": body["descriptor_model"],
                     "server_ms": body["timings_ms"]["total"], "wall_s": wall})
    return rows


def machine() -> dict:
    """CPU model, cores and load average (the figures' machine)."""
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return {"cpu": model, "cores": os.cpu_count(), "loadavg": list(os.getloadavg())}


def run(args: argparse.Namespace) -> dict:
    bars, work = args.bars, args.work
    forest, novel_forest = bars / f"{args.forest}-forest", bars / f"novel-{args.forest}-forest"
    split = json.loads((bars / f"{args.forest}-crops" / "splits.json").read_text())
    manifest = json.loads((forest / "manifest.json").read_text())
    novel_manifest = json.loads((novel_forest / "manifest.json").read_text())
    surfaces, novel_surfaces = surfaces_of(manifest), surfaces_of(novel_manifest)
    name = (f"{args.forest}-{args.descriptor}" + (f"-{args.tag}" if args.tag else "")
            + (f"-lim{args.limit_surfaces}" if args.limit_surfaces else "")
            + (f"-tilt{args.tilt:g}" if args.tilt else ""))
    env = {"BARKID_SIMILARITY_TOLERANCE": args.similarity_tolerance} if args.similarity_tolerance else {}
    weights = ("--weights-dir", str(args.weights_dir)) if args.weights_dir else ()
    out = work / name
    if out.exists():
        shutil.rmtree(out)  # a run starts from an empty data dir
    data_dir = out / "data"
    data_dir.mkdir(parents=True)
    before = machine()
    print(f"[{time.strftime('%H:%M:%S')}] cropping {forest.name}, {novel_forest.name}", flush=True)
    crops, novel_crops = cropped(forest, work), cropped(novel_forest, work)

    train = sorted(split["train"])
    enrolled = sorted(split["validation"]) + sorted(split["test"])
    queried = spread(split["test"], args.limit_surfaces)
    novel_queried = spread(list(novel_surfaces), args.limit_novel_surfaces)

    print(f"[{time.strftime('%H:%M:%S')}] vocabulary (k={args.k}) from {len(train)} train surfaces", flush=True)
    normalise = ("--normalise", args.normalise) if args.normalise else ()
    barkid("index", "vocab", str(link_surfaces(crops, train, out / "train")), "--k", str(args.k),
           "--descriptor", args.descriptor, *weights, *normalise, "--data-dir", str(data_dir))
    key = barkid("keys", "create", "--role", "admin", "--label", "service accuracy",
                 "--data-dir", str(data_dir)).strip()
    server = Server(data_dir, extra_env=env, extra_args=("--descriptor", args.descriptor, *weights))
    server.start(timeout=180)
    try:
        with server.client(key, timeout=300) as api:
            enrollment = enroll(api, crops, surfaces, enrolled)
        server.stop()
        positives = [crops / s / n for s in sorted(split["validation"]) for n in surfaces[s].side]
        negatives = [crops / s / n for s in train for n in surfaces[s].front + surfaces[s].side]
        print(f"[{time.strftime('%H:%M:%S')}] calibrate: {len(positives)} positives, {len(negatives)} negatives",
              flush=True)
        calibration = json.loads(barkid("calibrate", "--positives", *map(str, positives),
                                        "--negatives", *map(str, negatives), "--descriptor", args.descriptor, *weights,
                                        "--data-dir", str(data_dir), "--json", env=env))
        server.start(timeout=180)
        tests = [(crops / s / n, surfaces[s].tree_id) for s in queried for n in surfaces[s].side]
        novels = [(novel_crops / s / n, None) for s in novel_queried
                  for n in novel_surfaces[s].front + novel_surfaces[s].side]
        if args.tilt:
            print(f"[{time.strftime('%H:%M:%S')}] turning {len(tests) + len(novels)} queries by {args.tilt:g}°",
                  flush=True)
            tests = [(tilted(p, args.tilt, out / "tilted"), t) for p, t in tests]
            novels = [(tilted(p, args.tilt, out / "tilted-novel"), t) for p, t in novels]
        with server.client(key, timeout=300) as api:
            test_rows = identify_all(api, tests, "identify side-lit")
            novel_rows = identify_all(api, novels, "identify never-enrolled")
    finally:
        server.stop()
    test_tally = tally([r["outcome"] for r in test_rows], TEST_OUTCOMES)
    novel_tally = tally([r["outcome"] for r in novel_rows], NOVEL_OUTCOMES)
    result = {
        "forest": args.forest, "descriptor": args.descriptor, "limit_surfaces": args.limit_surfaces,
        "weights_dir": str(args.weights_dir) if args.weights_dir else None, "normalise": args.normalise,
        "limit_novel_surfaces": args.limit_novel_surfaces, "vocabulary_k": args.k,
        "tilt_deg": args.tilt, "similarity_tolerance": args.similarity_tolerance or "default",
        "data": {"forest": str(forest), "novel_forest": str(novel_forest), "train": len(train),
                 "enrolled_surfaces": len(enrolled), "queried_surfaces": len(queried),
                 "novel_surfaces": len(novel_queried)},
        "enrollment": enrollment, "calibration": calibration,
        "served": {"descriptor_model": test_rows[0]["descriptor_model"] if test_rows else None,
                   "threshold": sorted({r["threshold"] for r in test_rows + novel_rows}),
                   "threshold_source": sorted({r["threshold_source"] for r in test_rows + novel_rows}),
                   "min_margin": sorted({r["min_margin"] for r in test_rows + novel_rows})},
        "test": test_tally | {"queries": len(test_rows),
                              "ambiguous_right_first": sum(r["outcome"] == "ambiguous" and r["right_first"]
                                                           for r in test_rows)},
        "never_enrolled": novel_tally | {"queries": len(novel_rows)},
        "wall_ms": percentiles_ms([r["wall_s"] for r in test_rows + novel_rows]),
        "server_ms_p50": float(np.median([r["server_ms"] for r in test_rows + novel_rows])),
        "machine_before": before, "machine_after": machine(),
        "queries": {"test": test_rows, "never_enrolled": novel_rows},
    }
    (out / "result.json").write_text(json.dumps(result, indent=1))
    return result


def summary_line(result: dict) -> str:
    """The run's one machine-readable line."""
    t, n, ms = result["test"]["rate"], result["never_enrolled"]["rate"], result["wall_ms"]
    return (f"service_accuracy forest={result['forest']} descriptor={result['descriptor']} "
            f"right={t['right']:.3f} wrong={t['wrong']:.3f} novel={t['novel']:.3f} ambiguous={t['ambiguous']:.3f} "
            f"novel_ok={n['novel']:.3f} queries={result['test']['queries']}+{result['never_enrolled']['queries']} "
            f"threshold={result['calibration']['threshold']:g} margin={result['calibration']['min_margin']:g} "
            f"p50_ms={ms['p50']:.0f} p95_ms={ms['p95']:.0f}")


# ------------------------------------------------------------------------------------ the table


def family_of(photo: str) -> str:
    """The bark family prefix of a Bark-Id photo name (EL, RP, ...)."""
    return photo.split("-", 1)[0]


def table_rows(results: list[Path]) -> list[str]:
    """Markdown rows, one per result file: rates of the four test outcomes, never-enrolled answered
    novel, right per family, the right tree first whatever the decision, wall ms and the
    calibration."""
    rows = []
    for path in results:
        r = json.loads(Path(path).read_text())
        t, n, ms, c = r["test"], r["never_enrolled"], r["wall_ms"], r["calibration"]
        tests = r["queries"]["test"]
        families = sorted({family_of(q["photo"]) for q in tests})
        per_family = ", ".join(f"{f} {np.mean([q['outcome'] == 'right' for q in tests if family_of(q['photo']) == f]):.3f}"
                               for f in families)
        first = np.mean([bool(q["right_first"]) for q in tests]) if tests else math.nan
        rows.append(f"| {r['forest']} | {r['descriptor']} | **{t['rate']['right']:.3f}** ({t['count']['right']}/{t['queries']}) "
                    f"| **{n['rate']['novel']:.3f}** ({n['count']['novel']}/{n['queries']}) "
                    f"| {t['rate']['wrong']:.3f} | {t['rate']['novel']:.3f} "
                    f"| {t['rate']['ambiguous']:.3f} ({t['ambiguous_right_first']} right first) "
                    f"| {per_family} | {first:.3f} | {c['threshold']:g} / {c['min_margin']:g} "
                    f"| {ms['p50']:.0f} / {ms['p95']:.0f} |")
    return rows


# ------------------------------------------------------------------------------------ the plot


def plot(results: list[Path], out: Path) -> Path:
    """Histograms of the best tree's GV score: side-lit photos of enrolled surfaces against photos
    of never-enrolled trees, one panel per run, the calibrated threshold drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loaded = [json.loads(Path(p).read_text()) for p in results]
    fig, axes = plt.subplots(1, len(loaded), figsize=(5.5 * len(loaded), 3.8), squeeze=False)
    for ax, path, result in zip(axes[0], results, loaded):
        genuine = [r["best_score"] for r in result["queries"]["test"]]
        novel = [r["best_score"] for r in result["queries"]["never_enrolled"]]
        top = max(genuine + novel + [1])
        bins = np.arange(0, top + 2 * max(1, top // 60) + 1, max(1, top // 60)) - 0.5
        ax.hist(novel, bins=bins, alpha=0.6, label=f"never enrolled ({len(novel)})", color="tab:red")
        ax.hist(genuine, bins=bins, alpha=0.6, label=f"side-lit, enrolled front-lit ({len(genuine)})",
                color="tab:blue")
        ax.axvline(result["calibration"]["threshold"], color="k", ls="--",
                   label=f"threshold {result['calibration']['threshold']:.1f}")
        ax.set_xlabel("best tree's score (verified matches)")
        ax.set_ylabel("photos")
        ax.set_title(f"{result['forest']} light, {Path(path).parent.name}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    one = commands.add_parser("run", help="one forest × descriptor through a real service")
    one.add_argument("--forest", required=True, choices=["standard", "harsh"])
    one.add_argument("--descriptor", required=True, help="barkid serve --descriptor (sift, deepbark, ...)")
    one.add_argument("--bars", type=Path, default=data_root() / "bars",
                     help="the folder of the rendered evaluation forests (scripts/render_eval_forests.sh)")
    one.add_argument("--work", type=Path, default=data_root() / "servicebars")
    one.add_argument("--limit-surfaces", type=int, help="query only N test surfaces (all stay enrolled)")
    one.add_argument("--limit-novel-surfaces", type=int, help="query only N never-enrolled surfaces")
    one.add_argument("--k", type=int, default=1000, help="visual words of the vocabulary (default 1000)")
    one.add_argument("--weights-dir", type=Path, help="barkid serve --weights-dir: other ONNX weights than the shipped")
    one.add_argument("--tag", help="appended to the run's folder name (e.g. the weights' name)")
    one.add_argument("--normalise", help="barkid index vocab --normalise: the detector's illumination normalisation "
                                         "(default: the preset's, clahe:2:8; none turns it off)")
    one.add_argument("--tilt", type=float, default=0.0,
                     help="turn every query this many degrees about the vertical axis (field photos taken "
                          "obliquely; the enrolled photos stay square on)")
    one.add_argument("--similarity-tolerance", help="BARKID_SIMILARITY_TOLERANCE of the service and of calibrate "
                                                    "(a number, or off)")
    draw = commands.add_parser("plot", help="GV score histograms of result files")
    draw.add_argument("results", nargs="+", type=Path)
    draw.add_argument("--out", type=Path, required=True)
    rows = commands.add_parser("table", help="markdown rows of result files")
    rows.add_argument("results", nargs="+", type=Path)
    args = parser.parse_args(argv)
    if args.command == "table":
        print("\n".join(table_rows(args.results)))
        return 0
    if args.command == "plot":
        print(plot(args.results, args.out))
        return 0
    print(summary_line(run(args)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
