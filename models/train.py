"""`barkid train DATA OUT --arch deepbark|squeezebark`: metric learning on Bark-Aligned patches (§2.7).

Data: DATA/BarkAligned/<surface_id>.npy, each (n, 12, 64, 64) uint8 — n physical points of one
bark surface, seen in its 12 photos — read memory-mapped, and DATA/splits.json with the
"train" / "validation" / "test" lists of surface ids (and "by_family" for `--family`).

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
  and schedule), e.g. after the patches of the data changed;
- Adam, lr 1e-4, halved after `patience_lr` (20) validations without gain, stopped after
  `patience_stop` (40) or at the step budget;
- validation on a fixed set: two patches per validation point chosen once with the seed; mean
  P@1 over batches of 50 points (`validation_p1`). The best model is kept in OUT/best.pt.

Every validation writes OUT/last.pt (model, optimizer, sampler and RNG state, so that `--resume`
continues exactly as if never stopped), OUT/log.json and OUT/curve.png (loss and P@1 by step).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from models.networks import ARCHS, PATCH_SIZE, build_network, parameter_count
from models.runtime import LEGACY_PATCHES

CHECKPOINT_FORMAT = "barkid-checkpoint/1"
LOG_FORMAT = "barkid-train-log/1"

# Options that define the run: `--resume` refuses to continue with different values, because the
# sampler state, the validation set or the loss would no longer be the ones that were saved.
RESUME_FIXED = ("arch", "batch", "family", "train_surfaces", "lr", "scale", "seed", "val_points",
                "val_batch", "augment", "patience_lr", "patience_stop", "init")


@dataclass
class TrainConf:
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
    patience_lr: int = 20
    patience_stop: int = 40
    device: str = "cpu"
    init: str | None = None      # checkpoint whose weights start the run (fine-tuning)


# ---------------------------------------------------------------------------------------------
# Loss and validation metric


def npair_mc_loss(anchors: torch.Tensor, positives: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """N-pair-mc loss (Sohn 2016), without its l2 regulariser.

    anchors, positives (N, D): row i of both is the same point. Loss
    (1/N) Σ_i log(1 + Σ_{j≠i} exp(s·a_i·p_j − s·a_i·p_i)), which equals the cross-entropy of
    the logits s·A·Pᵀ against the diagonal.
    """
    if anchors.shape != positives.shape or anchors.dim() != 2:
        raise ValueError(f"anchors and positives must both be (N, D), got {tuple(anchors.shape)} "
                         f"and {tuple(positives.shape)}")
    logits = scale * anchors @ positives.T
    return F.cross_entropy(logits, torch.arange(len(anchors), device=anchors.device))


def pair_p1(descriptors: np.ndarray | torch.Tensor) -> float:
    """P@1 of a retrieval among 2·B patches of B points.

    descriptors (B, 2, D): each patch queries the 2B − 1 others (nearest by l2, i.e. by dot
    product for unit vectors); a hit is its own point's other patch.
    """
    d = torch.as_tensor(descriptors, dtype=torch.float32)
    b = d.shape[0]
    flat = d.reshape(2 * b, -1)
    sims = flat @ flat.T
    sims.fill_diagonal_(-math.inf)
    nearest = sims.argmax(dim=1)
    labels = torch.arange(2 * b) // 2
    return float((labels[nearest] == labels).float().mean())


@torch.no_grad()
def describe(net: torch.nn.Module, patches: np.ndarray, device: str = "cpu", chunk: int = 256) -> np.ndarray:
    """Descriptors of uint8 patches (N, 64, 64) → (N, 128) float32, in eval mode."""
    was_training = net.training
    net.eval()
    out = []
    for start in range(0, len(patches), chunk):
        x = torch.from_numpy(np.ascontiguousarray(patches[start:start + chunk])).float()
        out.append(net(x[:, None].to(device)).cpu())
    net.train(was_training)
    return torch.cat(out).numpy() if out else np.zeros((0, 128), np.float32)


def validation_p1(net: torch.nn.Module, pairs: np.ndarray, batch_points: int = 50, device: str = "cpu") -> float:
    """Mean P@1 over consecutive batches of `batch_points` points of the fixed validation set.

    pairs (V, 2, 64, 64) uint8. The remainder after the last full batch is left out (kept when
    V < batch_points, as a single batch).
    """
    v = len(pairs)
    desc = describe(net, pairs.reshape(2 * v, PATCH_SIZE, PATCH_SIZE), device).reshape(v, 2, -1)
    if v < batch_points:
        return pair_p1(desc)
    scores = [pair_p1(desc[s:s + batch_points]) for s in range(0, v - batch_points + 1, batch_points)]
    return float(np.mean(scores))


# ---------------------------------------------------------------------------------------------
# Data


class BarkAlignedPoints:
    """The points of some surfaces, read lazily from the memory-mapped Bark-Aligned arrays.

    Point k is (surface_index[k], point_index[k]); patches_per_point[k] is its number of photos.
    """

    def __init__(self, root: Path, surfaces: list[str]) -> None:
        self.surfaces = list(surfaces)
        self.arrays = [load_surface(root, s) for s in self.surfaces]
        counts = np.array([a.shape[0] for a in self.arrays], np.int64)
        self.counts = counts
        self.surface_index = np.repeat(np.arange(len(counts)), counts)
        self.point_index = np.concatenate([np.arange(c) for c in counts]) if len(counts) else np.zeros(0, np.int64)
        self.patches_per_point = np.repeat([a.shape[1] for a in self.arrays], counts).astype(np.int64)

    def __len__(self) -> int:
        return int(self.counts.sum())

    def gather(self, points: np.ndarray, photos: np.ndarray) -> np.ndarray:
        """points (B,) global point ids, photos (B, k) photo indices → (B, k, 64, 64) uint8."""
        out = np.empty((len(points), photos.shape[1], PATCH_SIZE, PATCH_SIZE), np.uint8)
        for row, (k, which) in enumerate(zip(points, photos)):
            array = self.arrays[self.surface_index[k]]
            out[row] = array[self.point_index[k]][which]
        return out


def load_surface(root: Path, surface: str) -> np.ndarray:
    """DATA/BarkAligned/<surface>.npy memory-mapped, checked to be (n, m≥2, 64, 64) uint8."""
    path = root / "BarkAligned" / f"{surface}.npy"
    if not path.is_file():
        raise FileNotFoundError(f"missing Bark-Aligned patches for surface {surface!r}: {path}")
    try:
        array = np.load(path, mmap_mode="r")
    except (ValueError, OSError) as error:
        raise ValueError(f"{path} is not a readable .npy array: {error}") from error
    if array.dtype != np.uint8 or array.ndim != 4 or array.shape[2:] != (PATCH_SIZE, PATCH_SIZE) or array.shape[1] < 2:
        raise ValueError(f"{path}: expected (n, 12, {PATCH_SIZE}, {PATCH_SIZE}) uint8 patches, "
                         f"got {array.shape} {array.dtype}")
    return array


def select_surfaces(root: Path, conf: TrainConf) -> tuple[list[str], list[str]]:
    """Training and validation surface ids from DATA/splits.json, `--family` and `--train-surfaces`."""
    splits_path = root / "splits.json"
    if not splits_path.is_file():
        raise FileNotFoundError(f"{splits_path} not found: DATA must be the output of `barkid align`")
    try:
        splits = json.loads(splits_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{splits_path} is not valid JSON: {error}") from error
    for key in ("train", "validation"):
        if not isinstance(splits.get(key), list):
            raise ValueError(f"{splits_path} has no {key!r} list of surface ids")
    held_out = set(splits["validation"]) | set(splits.get("test", []))
    if conf.train_surfaces:
        leaked = sorted(set(conf.train_surfaces) & held_out)
        if leaked:
            raise ValueError(f"--train-surfaces include validation/test surfaces: {leaked[:5]}")
        train = list(dict.fromkeys(conf.train_surfaces))
    else:
        train = list(splits["train"])
    validation = list(splits["validation"])
    if conf.family is not None:
        families = splits.get("by_family") or {}
        if conf.family not in families:
            raise ValueError(f"unknown family {conf.family!r}; splits.json has {sorted(families)}")
        keep = set(families[conf.family])
        train = [s for s in train if s in keep]
        validation = [s for s in validation if s in keep]
    if not train:
        raise ValueError("no training surfaces left after the split / family selection")
    if not validation:
        raise ValueError("no validation surfaces left after the split / family selection")
    return train, validation


def fixed_validation_pairs(points: BarkAlignedPoints, seed: int, limit: int | None) -> np.ndarray:
    """Two distinct photos of every validation point (or of `limit` points), chosen once.

    → (V, 2, 64, 64) uint8, the same for a given data set and seed.
    """
    rng = np.random.default_rng([seed, 7919])
    chosen = np.arange(len(points))
    if limit is not None and limit < len(points):
        chosen = np.sort(rng.choice(len(points), size=limit, replace=False))
    photos = distinct_pairs(rng, points.patches_per_point[chosen])
    return points.gather(chosen, photos)


def distinct_pairs(rng: np.random.Generator, photos_per_point: np.ndarray) -> np.ndarray:
    """For each point, two different photo indices drawn uniformly. (B,) → (B, 2) int64."""
    first = rng.integers(0, photos_per_point)
    second = rng.integers(0, photos_per_point - 1)
    second = second + (second >= first)
    return np.stack([first, second], axis=1)


class PairSampler:
    """Batches of `batch` distinct points, each with a random pair of its photos.

    The point order is a fresh permutation every epoch; an epoch's tail shorter than a batch is
    skipped so that no batch repeats a point (a repeated point would be its own negative).
    The whole state (rng, permutation, cursor) goes into the checkpoint.
    """

    def __init__(self, photos_per_point: np.ndarray, batch: int, seed: int) -> None:
        if batch < 2:
            raise ValueError(f"batch must be at least 2, got {batch}")
        if len(photos_per_point) < batch:
            raise ValueError(f"batch {batch} needs at least {batch} training points, "
                             f"the training surfaces have {len(photos_per_point)}")
        self.photos_per_point = photos_per_point
        self.batch = batch
        self.rng = np.random.default_rng([seed, 104729])
        self.epoch = 0
        self.permutation = self.rng.permutation(len(photos_per_point))
        self.cursor = 0

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        """→ points (B,), photos (B, 2)."""
        if self.cursor + self.batch > len(self.permutation):
            self.epoch += 1
            self.permutation = self.rng.permutation(len(self.photos_per_point))
            self.cursor = 0
        points = self.permutation[self.cursor:self.cursor + self.batch]
        self.cursor += self.batch
        return points, distinct_pairs(self.rng, self.photos_per_point[points])

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "epoch": self.epoch,
                "permutation": self.permutation.copy(), "cursor": self.cursor}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.epoch = int(state["epoch"])
        self.permutation = np.asarray(state["permutation"])
        self.cursor = int(state["cursor"])


# ---------------------------------------------------------------------------------------------
# Augmentation


@dataclass(frozen=True)
class Jitter:
    rotation_deg: float = 10.0
    # Structure-oriented patches take an axis, defined modulo 180°: a random half turn teaches the
    # descriptor that ambiguity (indexer.core.patches.structure_oriented). `jitter_for` sets it to 0 for
    # keypoint-oriented patches, whose angle has a direction.
    half_turn_probability: float = 0.5
    zoom: float = 0.1            # scale in [1 − zoom, 1 + zoom]
    blur_probability: float = 0.5
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    gamma: float = 1.5           # gamma in [1/gamma, gamma], log-uniform
    contrast: tuple[float, float] = (0.6, 1.4)
    brightness: float = 40.0     # added in [−b, b] grey levels
    noise_sigma: float = 6.0     # gaussian noise sigma in [0, noise_sigma] grey levels


def data_patches(data: Path) -> dict:
    """{"mode", "orientation", "detect_sigma", "detect_contrast"} of the Bark-Aligned patches in DATA, from the
    `barkid align` manifest DATA/alignment.json (`models.runtime.LEGACY_PATCHES` for an older
    manifest's missing keys; the current defaults when there is no manifest, e.g. hand-made
    arrays)."""
    manifest = Path(data) / "alignment.json"
    if not manifest.is_file():
        return {"mode": "oriented", "orientation": "keypoint", "detect_sigma": None, "detect_contrast": None}
    conf = json.loads(manifest.read_text()).get("conf") or {}
    return {"mode": conf.get("patch_mode", LEGACY_PATCHES["mode"]),
            "orientation": conf.get("orientation", LEGACY_PATCHES["orientation"]),
            "detect_sigma": conf.get("detect_sigma", LEGACY_PATCHES["detect_sigma"]),
            "detect_contrast": conf.get("detect_contrast", LEGACY_PATCHES["detect_contrast"])}


def jitter_for(patches: dict) -> Jitter:
    """The jitter for the data's patches: a half turn only for structure-oriented ones."""
    if patches.get("mode") == "oriented" and patches.get("orientation") == "structure":
        return Jitter()
    return Jitter(half_turn_probability=0.0)


def augment_patches(x: torch.Tensor, gen: torch.Generator, jitter: Jitter = Jitter()) -> torch.Tensor:
    """Independent random jitter of each patch. x (B, 1, 64, 64) float 0–255 → same shape, 0–255.

    All random numbers come from `gen` (a CPU generator) so that a run is reproducible and
    resumable whatever the device.
    """
    b, device = x.shape[0], x.device

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        return (low + (high - low) * torch.rand(shape or (b,), generator=gen)).to(device)

    angle = uniform(-jitter.rotation_deg, jitter.rotation_deg) * math.pi / 180
    angle = angle + math.pi * (uniform(0, 1) < jitter.half_turn_probability).float()
    zoom = uniform(1 - jitter.zoom, 1 + jitter.zoom)
    cos, sin = torch.cos(angle) / zoom, torch.sin(angle) / zoom
    zeros = torch.zeros_like(cos)
    theta = torch.stack([torch.stack([cos, -sin, zeros], 1), torch.stack([sin, cos, zeros], 1)], 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)

    blurred = uniform(0, 1) < jitter.blur_probability
    sigma = uniform(*jitter.blur_sigma).clamp_min(1e-3)
    radius = 3
    taps = torch.arange(-radius, radius + 1, dtype=torch.float32, device=device)
    kernel = torch.exp(-0.5 * (taps[None] / sigma[:, None]) ** 2)
    kernel = kernel / kernel.sum(1, keepdim=True)
    identity = (taps == 0).float()[None].expand(b, -1)
    kernel = torch.where(blurred[:, None], kernel, identity)  # (B, 7)
    padded = F.pad(x.transpose(0, 1), (radius, radius, radius, radius), mode="reflect")  # (1, B, H+6, W+6)
    x = F.conv2d(padded, kernel[:, None, None, :], groups=b)
    x = F.conv2d(x, kernel[:, None, :, None], groups=b).transpose(0, 1)

    log_gamma = math.log(jitter.gamma)
    gamma = torch.exp(uniform(-log_gamma, log_gamma))[:, None, None, None]
    x = 255.0 * (x.clamp(0, 255) / 255.0) ** gamma
    contrast = uniform(*jitter.contrast)[:, None, None, None]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = mean + (x - mean) * contrast
    x = x + uniform(-jitter.brightness, jitter.brightness)[:, None, None, None]
    noise = uniform(0, jitter.noise_sigma)[:, None, None, None]
    x = x + noise * torch.randn(x.shape, generator=gen).to(device)
    return x.clamp(0, 255)


# ---------------------------------------------------------------------------------------------
# Training loop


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


def _atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _atomic_write_text(text: str, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def plot_curves(history: list[dict], path: Path, title: str) -> None:
    """Training loss and validation P@1 by step, as a PNG."""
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
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def _resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for but torch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"unknown device {name!r}; expected cpu, cuda or auto")
    return name


def main(conf: TrainConf, inputs: Path, out: Path) -> Path:
    """Train on the Bark-Aligned folder `inputs`; write checkpoints, log and curve into `out`.

    Returns OUT/best.pt. Everything about the inputs is checked before OUT is touched.
    """
    inputs, out = Path(inputs), Path(out)
    if conf.arch not in ARCHS:
        raise ValueError(f"unknown architecture {conf.arch!r}; expected one of {ARCHS}")
    for name in ("steps", "batch", "val_every", "threads", "val_batch", "patience_lr", "patience_stop"):
        if getattr(conf, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(conf, name)}")
    if conf.val_points is not None and conf.val_points < 2:
        raise ValueError(f"val_points must be at least 2, got {conf.val_points}")
    if not inputs.is_dir():
        raise FileNotFoundError(f"data folder {inputs} not found")
    device = _resolve_device(conf.device)
    checkpoint: dict | None = None
    last_path, best_path = out / "last.pt", out / "best.pt"
    if conf.resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"--resume: {last_path} not found")
        checkpoint = torch.load(last_path, map_location="cpu", weights_only=False)
        saved = checkpoint["conf"]
        differing = [k for k in RESUME_FIXED if saved.get(k) != getattr(conf, k)]
        if differing:
            raise ValueError("--resume with options different from the saved run: "
                             + ", ".join(f"{k}={getattr(conf, k)!r} (saved {saved.get(k)!r})" for k in differing)
                             + "; only --steps, --val-every, --threads and --device may change")
    elif last_path.exists() or best_path.exists():
        raise FileExistsError(f"{out} already holds a training run; use --resume or another OUT")

    train_ids, validation_ids = select_surfaces(inputs, conf)
    train_points = BarkAlignedPoints(inputs, train_ids)
    validation_points = BarkAlignedPoints(inputs, validation_ids)
    if len(validation_points) < 2:
        raise ValueError(f"validation needs at least 2 points, the validation surfaces have {len(validation_points)}")
    sampler = PairSampler(train_points.patches_per_point, conf.batch, conf.seed)
    data_summary = {
        "data": str(inputs.resolve()), "family": conf.family,
        "train_surfaces": len(train_ids), "train_points": len(train_points),
        "validation_surfaces": len(validation_ids), "validation_points": len(validation_points),
        "train_surface_ids": train_ids, "train_points_per_surface": train_points.counts.tolist(),
        "patches": data_patches(inputs),
    }
    jitter = jitter_for(data_summary["patches"])
    initial = None
    if conf.init is not None and checkpoint is None:
        if not Path(conf.init).is_file():
            raise FileNotFoundError(f"--init: checkpoint {conf.init} not found")
        initial = torch.load(conf.init, map_location="cpu", weights_only=False)
        if not isinstance(initial, dict) or initial.get("arch") != conf.arch or "model" not in initial:
            raise ValueError(f"--init: {conf.init} is not a `barkid train` checkpoint of {conf.arch}")
    if checkpoint is not None:
        saved_data = checkpoint["data"]
        if (saved_data["train_surface_ids"] != train_ids
                or saved_data["train_points_per_surface"] != data_summary["train_points_per_surface"]):
            raise ValueError("--resume: the training surfaces or their point counts differ from the saved run")

    torch.set_num_threads(conf.threads)
    torch.manual_seed(conf.seed)
    validation_pairs = fixed_validation_pairs(validation_points, conf.seed, conf.val_points)
    data_summary["validation_pairs"] = len(validation_pairs)
    net = build_network(conf.arch).to(device)
    optimizer = torch.optim.Adam(net.parameters(), lr=conf.lr)
    gen = torch.Generator().manual_seed(conf.seed)
    progress = Progress(lr=conf.lr)
    if initial is not None:
        net.load_state_dict(initial["model"])
    if checkpoint is not None:
        net.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        sampler.load_state(checkpoint["sampler"])
        gen.set_state(checkpoint["rng"]["augment"])
        torch.set_rng_state(checkpoint["rng"]["torch"])
        progress = Progress(**checkpoint["progress"])
        progress.status = "running"
    out.mkdir(parents=True, exist_ok=True)

    stored_conf = asdict(conf)
    stored_conf.pop("resume")
    title = f"{conf.arch}: {len(train_points)} train points, {len(validation_pairs)} validation pairs"
    bar = tqdm(total=conf.steps, initial=progress.step, desc=f"train {conf.arch}", unit="step",
               dynamic_ncols=True, file=sys.stderr)
    losses: list[float] = []
    started = time.perf_counter()
    net.train()

    def save_and_log() -> None:
        state = {"format": CHECKPOINT_FORMAT, "arch": conf.arch, "model": net.state_dict(),
                 "step": progress.step, "val_p1": progress.history[-1]["val_p1"],
                 "conf": stored_conf, "data": data_summary, "torch": torch.__version__}
        if progress.best_step == progress.step:
            _atomic_save({**state, "best_p1": progress.best_p1}, best_path)
        _atomic_save({**state, "optimizer": optimizer.state_dict(), "sampler": sampler.state(),
                      "rng": {"augment": gen.get_state(), "torch": torch.get_rng_state()},
                      "progress": asdict(progress)}, last_path)
        log = {"format": LOG_FORMAT, "arch": conf.arch, "conf": stored_conf, "data": data_summary,
               "parameters": parameter_count(net), "status": progress.status,
               "step": progress.step, "best": {"step": progress.best_step, "val_p1": progress.best_p1},
               "train_seconds": progress.train_seconds, "history": progress.history}
        _atomic_write_text(json.dumps(log, indent=1), out / "log.json")
        plot_curves(progress.history, out / "curve.png", title)

    try:
        while progress.step < conf.steps and progress.status == "running":
            step_started, step_cpu_started = time.perf_counter(), time.process_time()
            points, photos = sampler.next()
            pairs = torch.from_numpy(train_points.gather(points, photos)).float().to(device)  # (B, 2, 64, 64)
            x = pairs.reshape(-1, 1, PATCH_SIZE, PATCH_SIZE)
            if conf.augment:
                x = augment_patches(x, gen, jitter)
            descriptors = net(x).reshape(len(points), 2, -1)
            loss = npair_mc_loss(descriptors[:, 0], descriptors[:, 1], conf.scale)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            progress.step += 1
            losses.append(float(loss.detach()))
            progress.step_seconds += time.perf_counter() - step_started
            progress.step_cpu_seconds += time.process_time() - step_cpu_started
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.3f}", best_p1=f"{max(progress.best_p1, 0):.3f}", lr=f"{progress.lr:.1e}")
            if progress.step % conf.val_every and progress.step < conf.steps:
                continue
            p1 = validation_p1(net, validation_pairs, conf.val_batch, device)
            now = time.perf_counter()
            progress.train_seconds += now - started
            started = now
            if p1 > progress.best_p1:
                progress.best_p1, progress.best_step = p1, progress.step
                progress.since_best = progress.since_lr_change = 0
            else:
                progress.since_best += 1
                progress.since_lr_change += 1
                if progress.since_lr_change >= conf.patience_lr:
                    progress.lr *= 0.5
                    progress.since_lr_change = 0
                    for group in optimizer.param_groups:
                        group["lr"] = progress.lr
                if progress.since_best >= conf.patience_stop:
                    progress.status = "stopped-early"
            if progress.status == "running" and progress.step >= conf.steps:
                progress.status = "step-budget"
            progress.history.append({
                "step": progress.step, "epoch": sampler.epoch, "train_loss": float(np.mean(losses)),
                "val_p1": p1, "lr": progress.lr, "train_seconds": round(progress.train_seconds, 2),
                "seconds_per_step": round(progress.step_seconds / progress.step, 4),
                "cpu_seconds_per_step": round(progress.step_cpu_seconds / progress.step, 4),
            })
            losses = []
            save_and_log()
            bar.set_postfix(loss=f"{progress.history[-1]['train_loss']:.3f}", p1=f"{p1:.3f}",
                            best_p1=f"{progress.best_p1:.3f}", lr=f"{progress.lr:.1e}")
    finally:
        bar.close()
    return best_path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="barkid train", description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="Bark-Aligned folder (BarkAligned/*.npy, splits.json)")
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
    parser.add_argument("--patience-lr", type=int, default=TrainConf.patience_lr)
    parser.add_argument("--patience-stop", type=int, default=TrainConf.patience_stop)
    parser.add_argument("--device", default=TrainConf.device, help="cpu, cuda or auto")
    parser.add_argument("--init", default=None, metavar="CHECKPOINT",
                        help="start from this checkpoint's weights (fine-tuning); with --resume it must be "
                        "the run's own --init and the run's last.pt weights continue")
    return parser


def cli(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    conf = TrainConf(arch=args.arch, steps=args.steps, batch=args.batch, val_every=args.val_every,
                     threads=args.threads, resume=args.resume, family=args.family,
                     train_surfaces=args.train_surfaces, lr=args.lr, scale=args.scale, seed=args.seed,
                     val_points=args.val_points, augment=args.augment, patience_lr=args.patience_lr,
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
