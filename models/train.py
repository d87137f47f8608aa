"""`barkid train DATA [DATA ...] OUT --arch deepbark|squeezebark`: metric learning on Bark-Aligned patches (§2.7).

Data: DATA/BarkAligned/<surface_id>.npy, each (n, 12, 64, 64) uint8 — n physical points of one
bark surface, seen in its 12 photos — read memory-mapped, and DATA/splits.json with the
"train" / "validation" / "test" lists of surface ids (and "by_family" for `--family`). Several
DATA folders (e.g. `barkid align` outputs of renders under standard, harsh and mixed light) train
one model on all their surfaces: each folder's own train and validation splits, merged; their
patches must have been cut with the same settings.

Training, as in the thesis:
- one step = one pair of patches drawn at random from the 12 of each of `batch` points (two
  distinct photos, every pair equally likely); the point order is reshuffled every epoch, so the
  negatives of a point change from epoch to epoch;
- N-pair-mc loss (Sohn 2016) on l2-normalised descriptors, without the l2 regulariser
  (`npair_mc_loss`);
- online jitter of each patch independently: small rotation and zoom, gaussian blur, gamma,
  contrast, brightness and sensor noise (`augment_patches`) — the "colour" of the thesis is
  brightness / contrast / gamma here since the patches are grey; a random half turn only when
  the data's patches are structure-oriented (an axis without a direction);
- the data's patch settings (DATA/alignment.json: mode, orientation, detection σ) travel with
  the checkpoint into the export report, so that the service cuts the patches the model knows;
- `--init CHECKPOINT` starts from another run's weights (fine-tuning; fresh optimizer, sampler
  and schedule), e.g. after the patches of the data changed. CHECKPOINT is a `barkid train`
  checkpoint or an fp32 ONNX file of `barkid export` (e.g. models/weights/deepbark.onnx; not an
  int8 one): its folded weights are loaded (`models.onnx_import.network_from_onnx`) and the batch
  norms recalibrated on 256 training patches, jittered as in training, drawn with the seed alone
  (`recalibrate_batchnorm`), so that the first steps in train mode start from the model's
  function. The run's checkpoints and log record what it started from under "init";
- Adam, lr 1e-4, halved after `patience_lr` (20) validations without gain, stopped after
  `patience_stop` (40) or at the step budget;
- validation on a fixed set: two patches per validation point chosen once with the seed; mean
  P@1 over batches of 50 points (`validation_p1`). The best model is kept in OUT/best.pt.

Every validation writes OUT/last.pt (model, optimizer, sampler and RNG state, so that `--resume`
continues exactly as if never stopped), OUT/log.json and OUT/curve.png (loss and P@1 by step).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.augment import PROFILES, Jitter, augment_patches, jitter_for
from models.data import BarkAlignedPoints, PairSampler, data_patches, fixed_validation_pairs, select_sources
from models.files import write_durable
from models.held_out import refuse_held_out
from models.loss import npair_mc_loss
from models.networks import ARCHS, PATCH_SIZE, build_network, parameter_count
from models.onnx_import import network_from_onnx, recalibrate_batchnorm
from models.paths import recorded_path, resolve_recorded
from models.runtime import sha256_of
from models.validation import validation_p1

CHECKPOINT_FORMAT = "barkid-checkpoint/1"
LOG_FORMAT = "barkid-train-log/1"
# Training patches that recalibrate the batch norms of a network imported from ONNX (`--init X.onnx`).
INIT_CALIBRATION_PATCHES = 256

# Options that define the run: `--resume` refuses to continue with different values, because the
# sampler state, the validation set or the loss would no longer be the ones that were saved.
RESUME_FIXED = ("arch", "batch", "family", "train_surfaces", "lr", "scale", "seed", "val_points",
                "val_batch", "augment", "jitter", "patience_lr", "patience_stop", "init")


@dataclass
class TrainConf:
    """Settings of `barkid train` (see the module docstring and `build_parser`)."""

    arch: str = "deepbark"
    steps: int = 10_000          # step budget (total, across resumes)
    batch: int = 128             # points per step = pairs per step
    val_every: int = 100         # steps between validations
    threads: int = 2
    resume: bool = False
    family: str | None = None    # keep only surfaces of this family (splits.json "by_family")
    train_surfaces: list[str] | None = None  # explicit training surfaces instead of splits "train"
    lr: float = 1e-4
    # Logit scale s of the N-pair loss on unit descriptors. With unit vectors the logits a·p lie
    # in [-1, 1]: the softmax over 128 candidates can never get confident (loss floor ≈ 3.9 at
    # s = 1) and every negative keeps a weight near 1/128, so hard negatives are not emphasised.
    # Sohn's unnormalised embeddings reach larger logits (their l2 regulariser only keeps the
    # norm moderate); a fixed s restores that (NormFace, Wang et al. 2017). Fixed rather than
    # learnt so that runs are comparable and nothing drifts without a regulariser; s = 1 gives
    # the plain loss.
    scale: float = 10.0
    seed: int = 0
    val_points: int | None = None  # cap on validation points (None: all)
    val_batch: int = 50
    augment: bool = True
    jitter: str = "standard"     # jitter profile (models.augment.PROFILES): standard or appearance
    allow_held_out: bool = False  # train on data of a held-out generator all the same (models.held_out)
    patience_lr: int = 20
    patience_stop: int = 40
    device: str = "cpu"
    init: str | None = None      # checkpoint or fp32 ONNX whose weights start the run (fine-tuning)


@dataclass
class Progress:
    """Everything besides weights that a resumed run needs to continue exactly."""
    step: int = 0
    best_p1: float = -1.0
    best_step: int = 0
    since_best: int = 0          # validations without gain (early stop counter)
    since_lr_change: int = 0     # validations without gain since the last lr change
    lr: float = 1e-4
    train_seconds: float = 0.0   # wall time of the run, validations included
    step_seconds: float = 0.0    # time inside training steps only
    step_cpu_seconds: float = 0.0  # CPU time of the steps (all threads; unaffected by other jobs)
    status: str = "running"
    history: list[dict] = field(default_factory=list)


def save_checkpoint(checkpoint: dict, path: Path) -> None:
    """torch.save of `checkpoint` through `write_durable`: a crash leaves the previous file whole,
    so that `--resume` always finds a readable last.pt."""
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    write_durable(path, buffer.getvalue())


def plot_curves(history: list[dict], path: Path, title: str) -> None:
    """Training loss and validation P@1 by step, as a PNG."""
    # Imported here, when a curve is drawn, so that importing models.train does not choose the
    # Agg backend for the whole process.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, (ax_loss, ax_p1) = plt.subplots(1, 2, figsize=(10, 4))
    ax_loss.plot(steps, [h["train_loss"] for h in history], marker=".")
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("N-pair-mc loss (mean since last validation)")
    ax_p1.plot(steps, [h["val_p1"] for h in history], marker=".", color="tab:green")
    if history:
        best = max(history, key=lambda h: h["val_p1"])
        ax_p1.scatter([best["step"]], [best["val_p1"]], color="tab:red", zorder=3,
                      label=f"best {best['val_p1']:.3f} @ {best['step']}")
        ax_p1.legend(loc="lower right")
    ax_p1.set_xlabel("step")
    ax_p1.set_ylabel("validation P@1 (batches of 50 points)")
    ax_p1.set_ylim(0, 1.02)
    for ax in (ax_loss, ax_p1):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    image = io.BytesIO()
    fig.savefig(image, format="png", dpi=100)
    plt.close(fig)
    write_durable(path, image.getvalue())


def _resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for but torch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"unknown device {name!r}; expected cpu, cuda or auto")
    return name


def data_folders_patches(folders: list[Path]) -> dict:
    """The patch settings (`data_patches`) the DATA folders share; an error when they differ, since
    one model learns one way of cutting patches."""
    settings = [data_patches(folder) for folder in folders]
    for folder, patches in zip(folders[1:], settings[1:]):
        if patches != settings[0]:
            raise ValueError(f"the DATA folders cut their patches differently: {folders[0]} {settings[0]}, "
                             f"{folder} {patches}")
    return settings[0]


def initial_weights(path: str, arch: str) -> tuple[dict, dict]:
    """The state dict that `--init path` starts a run of `arch` from, and what to record of it.

    path: a `barkid train` checkpoint, or an fp32 `.onnx` of `barkid export` (its batch norms are
    then the identities carrying the folded shifts, `network_from_onnx`; they still need
    `recalibrate_batchnorm` before training). Raises ValueError / FileNotFoundError with "--init".
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"--init: {path} not found")
    if Path(path).suffix == ".onnx":
        try:
            net = network_from_onnx(Path(path), arch)
        except ValueError as error:
            raise ValueError(f"--init: {error}") from error
        return net.state_dict(), {"path": recorded_path(path), "format": "onnx", "sha256": sha256_of(Path(path))}
    try:
        initial = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises several types for a file that is not a checkpoint
        raise ValueError(f"--init: {path} is neither a readable torch checkpoint nor an .onnx file: {error}") from error
    if not isinstance(initial, dict) or initial.get("arch") != arch or "model" not in initial:
        raise ValueError(f"--init: {path} is not a `barkid train` checkpoint of {arch} "
                         "(nor an .onnx file of `barkid export`)")
    return initial["model"], {"path": recorded_path(path), "format": initial.get("format", CHECKPOINT_FORMAT),
                              "step": initial.get("step")}


def calibration_patches(points: BarkAlignedPoints, count: int, seed: int, jitter: Jitter | None) -> torch.Tensor:
    """`count` distinct training patches (random photos of random points, fewer when there are
    fewer), jittered when `jitter` is given, for `recalibrate_batchnorm`: (count, 1, 64, 64) float
    0–255. Drawn from generators of their own seeded with `seed`, so that the sampler's and the
    augmentation's random streams — and so `--resume` — are those of a run without it."""
    rng = np.random.default_rng([seed, 65537])
    ends = np.cumsum(points.patches_per_point)
    cells = np.sort(rng.choice(int(ends[-1]), size=min(count, int(ends[-1])), replace=False))
    chosen = np.searchsorted(ends, cells, side="right")
    photos = (cells - (ends[chosen] - points.patches_per_point[chosen]))[:, None]
    x = torch.from_numpy(points.gather(chosen, photos)).float()  # (count, 1, 64, 64)
    if jitter is not None:
        x = augment_patches(x, torch.Generator().manual_seed(seed + 65537), jitter)
    return x


def _check_conf(conf: TrainConf, folders: list[Path]) -> None:
    """Refuse bad settings and missing DATA folders before anything is read or written."""
    if conf.arch not in ARCHS:
        raise ValueError(f"unknown architecture {conf.arch!r}; expected one of {ARCHS}")
    for name in ("steps", "batch", "val_every", "threads", "val_batch", "patience_lr", "patience_stop"):
        if getattr(conf, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(conf, name)}")
    if conf.val_points is not None and conf.val_points < 2:
        raise ValueError(f"val_points must be at least 2, got {conf.val_points}")
    if conf.jitter not in PROFILES:
        raise ValueError(f"unknown jitter profile {conf.jitter!r}; expected one of {', '.join(PROFILES)}")
    for folder in folders:
        if not folder.is_dir():
            raise FileNotFoundError(f"data folder {folder} not found")
    refuse_held_out(folders, "training", conf.allow_held_out)


def _saved_run(conf: TrainConf, last_path: Path, best_path: Path) -> dict | None:
    """OUT/last.pt with `--resume` (its fixed options must be `conf`'s), else None; a run folder
    that already holds a run without `--resume` is refused."""
    if not conf.resume:
        if last_path.exists() or best_path.exists():
            raise FileExistsError(f"{last_path.parent} already holds a training run; use --resume or another OUT")
        return None
    if not last_path.is_file():
        raise FileNotFoundError(f"--resume: {last_path} not found")
    checkpoint = torch.load(last_path, map_location="cpu", weights_only=False)
    saved = checkpoint["conf"]
    # An option a run saved before it existed had its default value then.
    defaults = {k: TrainConf.__dataclass_fields__[k].default for k in RESUME_FIXED}
    differing = [k for k in RESUME_FIXED if saved.get(k, defaults[k]) != getattr(conf, k)]
    if differing:
        raise ValueError("--resume with options different from the saved run: "
                         + ", ".join(f"{k}={getattr(conf, k)!r} (saved {saved.get(k)!r})" for k in differing)
                         + "; only --steps, --val-every, --threads and --device may change")
    return checkpoint


def _training_data(conf: TrainConf, folders: list[Path]) -> tuple[BarkAlignedPoints, BarkAlignedPoints, dict]:
    """The training and validation points of the DATA folders, and the summary the checkpoints
    and log record of them."""
    train_sources, validation_sources = select_sources(folders, conf.train_surfaces, conf.family)
    patches = data_folders_patches(folders)
    train_ids = [surface for _, surface in train_sources]
    train_folders = [folders.index(folder) for folder, _ in train_sources]
    train_points = BarkAlignedPoints([folder for folder, _ in train_sources], train_ids)
    validation_points = BarkAlignedPoints([folder for folder, _ in validation_sources],
                                          [surface for _, surface in validation_sources])
    if len(validation_points) < 2:
        raise ValueError(f"validation needs at least 2 points, the validation surfaces have {len(validation_points)}")
    data_summary = {
        "data": recorded_path(folders[0]), "data_folders": [recorded_path(folder) for folder in folders],
        "family": conf.family,
        "train_surfaces": len(train_ids), "train_points": len(train_points),
        "validation_surfaces": len(validation_sources), "validation_points": len(validation_points),
        "train_surface_ids": train_ids, "train_surface_folders": train_folders,
        "train_points_per_surface": train_points.counts.tolist(),
        "patches": patches,
    }
    return train_points, validation_points, data_summary


def _check_resumed_data(checkpoint: dict, data_summary: dict, folders: list[Path]) -> None:
    """`--resume` reads the training surfaces of the saved run, from its DATA folders."""
    saved_data = checkpoint["data"]
    if (saved_data["train_surface_ids"] != data_summary["train_surface_ids"]
            or saved_data.get("train_surface_folders", [0] * len(saved_data["train_surface_ids"]))
            != data_summary["train_surface_folders"]
            or saved_data["train_points_per_surface"] != data_summary["train_points_per_surface"]):
        raise ValueError("--resume: the training surfaces, their DATA folders or their point counts differ "
                         "from the saved run")
    saved_folders = saved_data.get("data_folders", [saved_data["data"]])
    if len(folders) > 1 and [resolve_recorded(f).resolve() for f in saved_folders] != [f.resolve() for f in folders]:
        raise ValueError("--resume: several DATA folders must be the saved run's, in its order: "
                         + " ".join(saved_folders))


@dataclass
class _Run:
    """What a training run updates step by step, and what it saves at each validation."""

    conf: TrainConf
    net: torch.nn.Module
    optimizer: torch.optim.Optimizer
    sampler: PairSampler
    gen: torch.Generator
    progress: Progress
    train_points: BarkAlignedPoints
    validation_pairs: object
    jitter: Jitter
    data_summary: dict
    init_summary: dict | None
    out: Path
    device: str

    def save_and_log(self, title: str) -> None:
        """OUT/best.pt when this validation is the best, OUT/last.pt, OUT/log.json and OUT/curve.png."""
        conf, progress, net = self.conf, self.progress, self.net
        stored_conf = asdict(conf)
        stored_conf.pop("resume")
        state = {"format": CHECKPOINT_FORMAT, "arch": conf.arch, "model": net.state_dict(),
                 "step": progress.step, "val_p1": progress.history[-1]["val_p1"],
                 "conf": stored_conf, "data": self.data_summary, "init": self.init_summary,
                 "torch": torch.__version__}
        if progress.best_step == progress.step:
            save_checkpoint({**state, "best_p1": progress.best_p1}, self.out / "best.pt")
        save_checkpoint({**state, "optimizer": self.optimizer.state_dict(), "sampler": self.sampler.state(),
                         "rng": {"augment": self.gen.get_state(), "torch": torch.get_rng_state()},
                         "progress": asdict(progress)}, self.out / "last.pt")
        log = {"format": LOG_FORMAT, "arch": conf.arch, "conf": stored_conf, "data": self.data_summary,
               "init": self.init_summary, "parameters": parameter_count(net), "status": progress.status,
               "step": progress.step, "best": {"step": progress.best_step, "val_p1": progress.best_p1},
               "train_seconds": progress.train_seconds, "history": progress.history}
        write_durable(self.out / "log.json", json.dumps(log, indent=1).encode())
        plot_curves(progress.history, self.out / "curve.png", title)


def _start_run(conf: TrainConf, folders: list[Path], out: Path, checkpoint: dict | None, device: str) -> _Run:
    """Data, network, optimizer, sampler and random generators of a run: fresh (from `--init`
    when given) or, with `checkpoint`, exactly where the saved run stopped."""
    train_points, validation_points, data_summary = _training_data(conf, folders)
    sampler = PairSampler(train_points.patches_per_point, conf.batch, conf.seed)
    jitter = jitter_for(data_summary["patches"], conf.jitter)
    initial = None
    init_summary = checkpoint.get("init") if checkpoint is not None else None
    if conf.init is not None and checkpoint is None:
        initial, init_summary = initial_weights(conf.init, conf.arch)
    if checkpoint is not None:
        _check_resumed_data(checkpoint, data_summary, folders)
    torch.set_num_threads(conf.threads)
    torch.manual_seed(conf.seed)
    validation_pairs = fixed_validation_pairs(validation_points, conf.seed, conf.val_points)
    data_summary["validation_pairs"] = len(validation_pairs)
    net = build_network(conf.arch).to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=conf.lr)
    gen = torch.Generator().manual_seed(conf.seed)
    progress = Progress(lr=conf.lr)
    if initial is not None:
        net.load_state_dict(initial)
        if init_summary["format"] == "onnx":
            calibration = calibration_patches(train_points, INIT_CALIBRATION_PATCHES, conf.seed,
                                              jitter if conf.augment else None)
            init_summary["batchnorm_layers"] = recalibrate_batchnorm(net, calibration)
            init_summary["batchnorm_calibration_patches"] = len(calibration)
    if checkpoint is not None:
        net.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        sampler.load_state(checkpoint["sampler"])
        gen.set_state(checkpoint["rng"]["augment"])
        torch.set_rng_state(checkpoint["rng"]["torch"])
        progress = Progress(**checkpoint["progress"])
        progress.status = "running"
    return _Run(conf, net, optimizer, sampler, gen, progress, train_points, validation_pairs, jitter, data_summary,
                init_summary, out, device)


def _train_step(run: _Run) -> float:
    """One optimizer step on a batch of pairs (B, 2, 64, 64); returns its loss."""
    conf, progress = run.conf, run.progress
    step_started, step_cpu_started = time.perf_counter(), time.process_time()
    points, photos = run.sampler.next()
    pairs = torch.from_numpy(run.train_points.gather(points, photos)).float().to(run.device)  # (B, 2, 64, 64)
    x = pairs.reshape(-1, 1, PATCH_SIZE, PATCH_SIZE)
    if conf.augment:
        x = augment_patches(x, run.gen, run.jitter)
    descriptors = run.net(x).reshape(len(points), 2, -1)
    loss = npair_mc_loss(descriptors[:, 0], descriptors[:, 1], conf.scale)
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    run.optimizer.step()
    progress.step += 1
    progress.step_seconds += time.perf_counter() - step_started
    progress.step_cpu_seconds += time.process_time() - step_cpu_started
    return float(loss.detach())


def _schedule(run: _Run, p1: float) -> None:
    """After a validation of P@1 `p1`: keep the best, halve the learning rate after `patience_lr`
    validations without gain, stop after `patience_stop` or at the step budget."""
    conf, progress = run.conf, run.progress
    if p1 > progress.best_p1:
        progress.best_p1, progress.best_step = p1, progress.step
        progress.since_best = progress.since_lr_change = 0
    else:
        progress.since_best += 1
        progress.since_lr_change += 1
        if progress.since_lr_change >= conf.patience_lr:
            progress.lr *= 0.5
            progress.since_lr_change = 0
            for group in run.optimizer.param_groups:
                group["lr"] = progress.lr
        if progress.since_best >= conf.patience_stop:
            progress.status = "stopped-early"
    if progress.status == "running" and progress.step >= conf.steps:
        progress.status = "step-budget"


def main(conf: TrainConf, inputs: Path | list[Path], out: Path) -> Path:
    """Train on the Bark-Aligned folder(s) `inputs`; write checkpoints, log and curve into `out`.

    Returns OUT/best.pt. Everything about the inputs is checked before OUT is touched.
    """
    folders = [Path(folder) for folder in inputs] if isinstance(inputs, (list, tuple)) else [Path(inputs)]
    out = Path(out)
    _check_conf(conf, folders)
    device = _resolve_device(conf.device)
    checkpoint = _saved_run(conf, out / "last.pt", out / "best.pt")
    run = _start_run(conf, folders, out, checkpoint, device)
    progress = run.progress
    out.mkdir(parents=True, exist_ok=True)
    title = f"{conf.arch}: {len(run.train_points)} train points, {len(run.validation_pairs)} validation pairs"
    bar = tqdm(total=conf.steps, initial=progress.step, desc=f"train {conf.arch}", unit="step",
               dynamic_ncols=True, file=sys.stderr)
    losses: list[float] = []
    started = time.perf_counter()
    run.net.train()
    try:
        while progress.step < conf.steps and progress.status == "running":
            losses.append(_train_step(run))
            # refresh=False: the bar redraws at its own pace (tqdm's mininterval, TQDM_MININTERVAL),
            # so that a log file of a long run gets a line a minute, not one a step
            bar.set_postfix(loss=f"{losses[-1]:.3f}", best_p1=f"{max(progress.best_p1, 0):.3f}", lr=f"{progress.lr:.1e}",
                            refresh=False)
            bar.update(1)
            if progress.step % conf.val_every and progress.step < conf.steps:
                continue
            p1 = validation_p1(run.net, run.validation_pairs, conf.val_batch, device)
            now = time.perf_counter()
            progress.train_seconds += now - started
            started = now
            _schedule(run, p1)
            progress.history.append({
                "step": progress.step, "epoch": run.sampler.epoch, "train_loss": float(np.mean(losses)),
                "val_p1": p1, "lr": progress.lr, "train_seconds": round(progress.train_seconds, 2),
                "seconds_per_step": round(progress.step_seconds / progress.step, 4),
                "cpu_seconds_per_step": round(progress.step_cpu_seconds / progress.step, 4),
            })
            losses = []
            run.save_and_log(title)
            bar.set_postfix(loss=f"{progress.history[-1]['train_loss']:.3f}", p1=f"{p1:.3f}",
                            best_p1=f"{progress.best_p1:.3f}", lr=f"{progress.lr:.1e}")
    finally:
        bar.close()
    return out / "best.pt"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="barkid train", description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, nargs="+",
                        help="Bark-Aligned folder(s) (BarkAligned/*.npy, splits.json); several are merged")
    parser.add_argument("out", type=Path, help="run folder: best.pt, last.pt, log.json, curve.png")
    parser.add_argument("--arch", required=True, choices=ARCHS)
    parser.add_argument("--steps", type=int, default=TrainConf.steps, help="step budget (total)")
    parser.add_argument("--batch", type=int, default=TrainConf.batch, help="points (pairs) per step")
    parser.add_argument("--val-every", type=int, default=TrainConf.val_every, help="steps between validations")
    parser.add_argument("--threads", type=int, default=TrainConf.threads, help="torch intra-op threads")
    parser.add_argument("--resume", action="store_true", help="continue OUT/last.pt exactly")
    parser.add_argument("--family", default=None, help="train and validate on one family (splits by_family)")
    parser.add_argument("--train-surfaces", nargs="+", default=None, metavar="SURFACE_ID",
                        help="train on these surfaces instead of the 'train' split")
    parser.add_argument("--lr", type=float, default=TrainConf.lr)
    parser.add_argument("--scale", type=float, default=TrainConf.scale, help="logit scale of the N-pair loss")
    parser.add_argument("--seed", type=int, default=TrainConf.seed)
    parser.add_argument("--val-points", type=int, default=None, help="cap on validation points (default all)")
    parser.add_argument("--no-augment", dest="augment", action="store_false", help="switch the online jitter off")
    parser.add_argument("--jitter", choices=sorted(PROFILES), default=TrainConf.jitter,
                        help="jitter profile: standard, or appearance (also shading gradients, shot noise, "
                        "JPEG, wider blur / gamma / contrast / noise)")
    parser.add_argument("--allow-held-out", action="store_true",
                        help="train on data that a held-out generator rendered (refused otherwise)")
    parser.add_argument("--patience-lr", type=int, default=TrainConf.patience_lr)
    parser.add_argument("--patience-stop", type=int, default=TrainConf.patience_stop)
    parser.add_argument("--device", default=TrainConf.device, help="cpu, cuda or auto")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT",
                        help="start from these weights (fine-tuning): a `barkid train` checkpoint or an fp32 "
                        ".onnx of `barkid export` (batch norms recalibrated on 256 training patches); with "
                        "--resume it must be the run's own --init and the run's last.pt weights continue")
    return parser


def cli(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    conf = TrainConf(arch=args.arch, steps=args.steps, batch=args.batch, val_every=args.val_every,
                     threads=args.threads, resume=args.resume, family=args.family,
                     train_surfaces=args.train_surfaces, lr=args.lr, scale=args.scale, seed=args.seed,
                     val_points=args.val_points, augment=args.augment, jitter=args.jitter,
                     allow_held_out=args.allow_held_out, patience_lr=args.patience_lr,
                     patience_stop=args.patience_stop, device=args.device,
                     init=str(args.init) if args.init else None)
    try:
        best = main(conf, args.data, args.out)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        print(f"barkid train: error: {error}", file=sys.stderr)
        return 2
    log = json.loads((args.out / "log.json").read_text())
    print(f"{log['status']} at step {log['step']}: best validation P@1 {log['best']['val_p1']:.4f} "
          f"at step {log['best']['step']} -> {best}")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli(sys.argv[1:]))
