"""`barkid adopt PHOTOS OUT`: from photos of trees in a marker frame to a model of one's own, and
whether the service would serve it. One command runs the existing steps in order, each a
`barkid` command of its own with its progress bar, each skipped when its output is complete, so
that the same command continues after any stop:

1. align   `barkid align PHOTOS OUT/aligned`   crops, Bark-Aligned tuples, the contact sheet, the
           split by tree (the held-out test trees are never trained or validated on);
2. train   `barkid train OUT/aligned OUT/run`  DeepBark fine-tuned from the shipped model (CPU,
           `--resume` after a stop; a run trained elsewhere, e.g. on a GPU, can be put in OUT/run);
3. export  `barkid export OUT/run/best.pt OUT/weights`;
4. eval    `barkid eval OUT/aligned` on the test trees with the service's GV and similarity
           check, twice: SIFT and the
           new model, then SIFT and the shipped model (the same queries, one signature cache);
5. select  OUT/selection.json: the new model would be served (`--descriptor deepbark
           --weights-dir OUT/weights`) only when its GV mAP leads both SIFT's and the shipped
           model's on those trees, measured on at least `min_test_surfaces` held-out surfaces;
6. report  OUT/report.md with the contact sheet, the training curve, the aligned patches and
           the curves of both evaluations.

The steps run as subprocesses: training imports torch, which `indexer` never does.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from indexer.pipeline.selection import SelectionError, read_condition
from indexer.serving.backends import BASELINE_DESCRIPTOR, SHIPPED_WEIGHTS_DIR
from indexer.serving.defaults import GV_ALPHA, GV_RHO, GV_SIMILARITY_TOLERANCE
from models.files import write_durable

ADOPT_FORMAT = "barkid-adopt/1"
ARCH = "deepbark"
STEPS = ("align", "train", "export", "eval-new", "eval-shipped")


@dataclass(frozen=True)
class AdoptConf:
    """frame: as `barkid align --frame`; split: train,validation,test fractions by tree; steps,
    batch, val_every, lr, threads, device: `barkid train`'s; init: the checkpoint or fp32 ONNX the
    run starts from ("" = random weights); min_test_surfaces: fewer held-out surfaces cannot
    tell models apart, and the new model is then not served."""

    frame: str | None = None
    split: tuple[float, float, float] = (0.6, 0.15, 0.25)
    seed: int = 0
    min_distance: float = 20.0
    steps: int = 2000
    batch: int = 128
    val_every: int = 50
    lr: float = 1e-4
    threads: int = 2
    device: str = "cpu"
    init: str = str(SHIPPED_WEIGHTS_DIR / f"{ARCH}.onnx")
    min_test_surfaces: int = 8
    workers: int = 1

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and self.steps >= 1 and self.batch >= 2 and self.val_every >= 1):
            raise ValueError("steps and val_every must be >= 1, batch >= 2")
        if len(self.split) != 3 or min(self.split) < 0 or abs(sum(self.split) - 1) > 1e-6 or not self.split[2] > 0:
            raise ValueError(f"split must be three fractions that sum to 1, with test trees (> 0): {self.split}")


def _barkid(*args: str) -> list[str]:
    return [sys.executable, "-m", "app.cli", *args]


def plan(conf: AdoptConf, photos: Path, out: Path) -> dict[str, list[str]]:
    """The command of each step."""
    aligned, run, weights = out / "aligned", out / "run", out / "weights"
    align = ["align", str(photos), str(aligned), "--split", ",".join(map(str, conf.split)), "--seed", str(conf.seed),
             "--min-distance", str(conf.min_distance), "--workers", str(conf.workers)]
    if conf.frame:
        align += ["--frame", str(conf.frame)]
    train = ["train", str(aligned), str(run), "--arch", ARCH, "--steps", str(conf.steps), "--batch", str(conf.batch),
             "--val-every", str(conf.val_every), "--lr", str(conf.lr), "--threads", str(conf.threads),
             "--device", conf.device, "--seed", str(conf.seed)]
    if (run / "last.pt").is_file():
        train.append("--resume")
    elif conf.init:
        train += ["--init", conf.init]
    evaluate = ["eval", str(aligned), "--scoring", "gv", "--gv-alpha", str(GV_ALPHA), "--gv-rho", str(GV_RHO),
                "--similarity-tolerance", str(GV_SIMILARITY_TOLERANCE), "--split", "test", "--train-split", "validation", "--cache", str(out / "cache"), "--quiet"]
    return {
        "align": _barkid(*align),
        "train": _barkid(*train),
        "export": _barkid("export", str(run / "best.pt"), str(weights), "--name", ARCH, "--threads", str(conf.threads)),
        "eval-new": _barkid(*evaluate, "--descriptor", f"{BASELINE_DESCRIPTOR},{ARCH}", "--weights-dir", str(weights),
                            "--out", str(out / "eval-new")),
        "eval-shipped": _barkid(*evaluate, "--descriptor", f"{BASELINE_DESCRIPTOR},{ARCH}", "--weights-dir",
                                str(SHIPPED_WEIGHTS_DIR), "--out", str(out / "eval-shipped")),
    }


def done(step: str, conf: AdoptConf, out: Path) -> bool:
    """Whether a step's output is complete (then it is skipped)."""
    if step == "align":  # splits.json is what `barkid align` writes last
        return (out / "aligned" / "splits.json").is_file()
    if step == "train":
        try:
            log = json.loads((out / "run" / "log.json").read_text())
        except (OSError, ValueError):
            return False
        return (out / "run" / "best.pt").is_file() and (log.get("status") == "stopped-early"
                                                         or log.get("step", 0) >= conf.steps)
    if step == "export":
        record, best = out / "weights" / f"{ARCH}.json", out / "run" / "best.pt"
        return record.is_file() and best.is_file() and record.stat().st_mtime >= best.stat().st_mtime
    report = out / step / "report.json"
    return report.is_file() and report.stat().st_mtime >= (out / "weights" / f"{ARCH}.json").stat().st_mtime


def _held_out(out: Path) -> dict:
    """The held-out test surfaces and trees of the split."""
    splits = json.loads((out / "aligned" / "splits.json").read_text())
    alignment = json.loads((out / "aligned" / "alignment.json").read_text())
    test = list(splits.get("test", []))
    trees = sorted({alignment["surfaces"][s]["tree_id"] for s in test if s in alignment["surfaces"]})
    return {"surfaces": test, "trees": trees}


def select(conf: AdoptConf, out: Path) -> dict:
    """OUT/selection.json: the three GV mAPs on the held-out trees and the verdict with its reason."""
    new, shipped = read_condition(out / "eval-new" / "report.json"), read_condition(out / "eval-shipped" / "report.json")
    sift, ours, theirs = new["maps"][BASELINE_DESCRIPTOR], new["maps"].get(ARCH), shipped["maps"].get(ARCH)
    if ours is None or theirs is None:
        raise SelectionError(f"an evaluation has no {ARCH} GV result")
    held_out = _held_out(out)
    n = len(held_out["surfaces"])
    if n < conf.min_test_surfaces:
        served, reason = False, (f"too few held-out surfaces to tell the models apart: {n} "
                                 f"(at least {conf.min_test_surfaces}); photograph more trees")
    elif not ours > sift:
        served, reason = False, f"the new model does not lead SIFT on the held-out trees ({ours:.4f} vs {sift:.4f})"
    elif not ours > theirs:
        served, reason = False, (f"the new model does not lead the shipped model on the held-out trees "
                                 f"({ours:.4f} vs {theirs:.4f})")
    else:
        served, reason = True, (f"the new model leads SIFT by {ours - sift:.4f} and the shipped model by "
                                f"{ours - theirs:.4f} GV mAP on {n} held-out surfaces")
    log = json.loads((out / "run" / "log.json").read_text())
    record = {
        "format": ADOPT_FORMAT, "made": datetime.now(UTC).isoformat(timespec="seconds"),
        "served": served, "reason": reason,
        "rule": (f"served only when the new model's GV mAP (α={GV_ALPHA}, ρ={GV_RHO}, the similarity check at "
                 f"{GV_SIMILARITY_TOLERANCE:g}: the service's scoring) on the held-out test trees "
                 f"leads both SIFT's and the shipped model's, on ≥ {conf.min_test_surfaces} held-out surfaces"),
        "gv_map": {BASELINE_DESCRIPTOR: sift, "new": ours, "shipped": theirs},
        "model_ids": {"new": new["model_ids"].get(ARCH), "shipped": shipped["model_ids"].get(ARCH)},
        "held_out": held_out, "training": {"status": log.get("status"), "step": log.get("step"),
                                           "best": log.get("best"), "device": conf.device},
        "serve": (f"barkid serve --descriptor {ARCH} --weights-dir {out / 'weights'}" if served else None),
        "conf": asdict(conf), "steps": "adopt.json",
    }
    write_durable(out / "selection.json", (json.dumps(record, indent=1) + "\n").encode())
    return record


def write_report(out: Path, record: dict) -> Path:
    """OUT/report.md: the verdict, the figures and the pictures of every step."""
    m = record["gv_map"]
    pictures = [("aligned/aligned_example.png", "one bark point's patches in every aligned photo of its surface"),
                ("run/curve.png", "training: loss and validation P@1 by step")]
    for run in ("eval-new", "eval-shipped"):
        pictures += [(p.relative_to(out).as_posix(), f"{run}: {p.stem}") for p in sorted((out / run).rglob("*.png"))]
    images = "\n".join(f"![{text}]({path})\n\n*{text}*\n" for path, text in pictures if (out / path).is_file())
    training = record["training"]
    aligned = json.loads((out / "aligned" / "alignment.json").read_text())["summary"]
    text = (f"# Your own model\n\n**{'Would be served' if record['served'] else 'Not served'}**: {record['reason']}.\n\n"
            f"Rule: {record['rule']}.\n\n"
            f"| on {len(record['held_out']['surfaces'])} held-out surfaces of {len(record['held_out']['trees'])} trees "
            f"| GV mAP |\n|---|---|\n| SIFT | {m[BASELINE_DESCRIPTOR]:.4f} |\n| shipped {ARCH} | {m['shipped']:.4f} |\n"
            f"| new {ARCH} | {m['new']:.4f} |\n\n"
            f"Alignment: {aligned['photos_ok']} of {aligned['photos']} photos aligned, "
            f"{aligned['surfaces_with_points']} of {aligned['surfaces']} surfaces with training points. "
            f"Which photos aligned, and what to retake: [the contact sheet](aligned/contact_sheet.html). "
            f"Training: {training['status']} at step {training['step']} on {training['device']}.\n\n"
            + (f"Serve it: `{record['serve']}`\n\n" if record["serve"] else "") + images)
    write_durable(out / "report.md", text.encode())
    return out / "report.md"


def main(conf: AdoptConf, photos: Path, out: Path) -> Path:
    """Run the steps not yet done, then select and report. Returns OUT/selection.json."""
    photos, out = Path(photos), Path(out)
    if not photos.is_dir():
        raise ValueError(f"{photos}: not a folder of photos (PHOTOS/<tree>_frame-<f>/*.jpg)")
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "adopt.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"format": ADOPT_FORMAT, "runs": []}
    ran: dict[str, str] = {}
    state["runs"].append(ran)
    for number, step in enumerate(STEPS, 1):
        if done(step, conf, out):
            print(f"[adopt {number}/{len(STEPS)}] {step}: done, skipped", flush=True)
            ran[step] = "skipped"
            continue
        command = plan(conf, photos, out)[step]
        ran[step] = " ".join(["barkid", *command[3:]])
        write_durable(state_path, (json.dumps(state, indent=1) + "\n").encode())
        print(f"[adopt {number}/{len(STEPS)}] {step}: {ran[step]}", flush=True)
        if subprocess.run(command).returncode != 0:
            raise RuntimeError(f"step {step} failed; fix what it says and run the same barkid adopt again")
    write_durable(state_path, (json.dumps(state, indent=1) + "\n").encode())
    record = select(conf, out)
    write_report(out, record)
    return out / "selection.json"


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="barkid adopt", description="Align, train, export, evaluate and select a model of your own photos "
        "(resumable: run the same command again after a stop).")
    parser.add_argument("photos", metavar="PHOTOS", type=Path, help="PHOTOS/<tree>_frame-<f>/*.jpg, the frame in view")
    parser.add_argument("out", metavar="OUT", type=Path, help="output folder (aligned, run, weights, eval-*, report.md)")
    parser.add_argument("--frame", default=None, help="the frame: frame-<name>.json of barkid frame, or its name")
    parser.add_argument("--split", default="0.6,0.15,0.25", help="train,validation,test fractions by tree")
    parser.add_argument("--steps", type=int, default=AdoptConf.steps, help="training step budget")
    parser.add_argument("--batch", type=int, default=AdoptConf.batch, help="points (pairs) per training step")
    parser.add_argument("--val-every", type=int, default=AdoptConf.val_every)
    parser.add_argument("--threads", type=int, default=AdoptConf.threads)
    parser.add_argument("--device", default=AdoptConf.device, help="cpu, cuda or auto")
    parser.add_argument("--init", default=AdoptConf.init, help="start from this checkpoint or fp32 ONNX (default: "
                        "the shipped DeepBark; '' = random weights)")
    parser.add_argument("--min-test-surfaces", type=int, default=AdoptConf.min_test_surfaces)
    parser.add_argument("--workers", type=int, default=1, help="align's parallel processes")
    args = parser.parse_args(argv)
    try:
        split = tuple(float(v) for v in args.split.split(","))
        conf = AdoptConf(frame=args.frame, split=split, steps=args.steps, batch=args.batch, val_every=args.val_every,
                         threads=args.threads, device=args.device, init=args.init,
                         min_test_surfaces=args.min_test_surfaces, workers=args.workers)
        record = json.loads(main(conf, args.photos, args.out).read_text())
    except (ValueError, RuntimeError) as error:
        print(f"barkid adopt: {error}", file=sys.stderr)
        return 2
    print(f"{'would be served' if record['served'] else 'not served'}: {record['reason']}")
    print(f"report: {args.out / 'report.md'}")
    return 0
