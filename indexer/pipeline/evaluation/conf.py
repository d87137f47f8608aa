"""Settings of `barkid eval` (`EvalConf`) and the thesis's default experiment grids."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from indexer.core.signatures import DESCRIPTORS

SCORINGS = ("bow", "lr", "gv")
SWEEP_LEVELS = (0, 600, 1600, 3300, 6700)  # distractors added in the sweep (Table 3.6)
GRID_PHIS = (1.0, 1.5, 2.0)  # downsize factors φ of the grid search (Table 3.1)
GRID_SIGMAS = (0.0, 1.0, 2.0, 3.0)  # blur σ of the grid search


@dataclass(frozen=True)
class EvalConf:
    """Settings of `barkid eval` (the experiments: `indexer.pipeline.evaluation.evaluate`; the options:
    `indexer.pipeline.evaluation.args`). Checked on creation, so that a bad value fails before any work."""

    descriptors: tuple[str, ...] = ("sift",)
    scorings: tuple[str, ...] = SCORINGS
    split: str = "test"
    train_split: str = "train"
    distractors: int = 0
    sweep: bool = False
    sweep_levels: tuple[int, ...] = SWEEP_LEVELS
    sweep_budget_s: float | None = None
    vocabulary: Path | None = None
    k: int = 1000
    max_clustered: int = 200_000
    phi: float | None = None
    sigma: float | None = None
    contrast_threshold: float | None = None
    normalise: str | None = None  # illumination normalisation before detection (`parse_normalisation`)
    patch_mode: str | None = None
    grid_search: bool = False
    grid_phis: tuple[float, ...] = GRID_PHIS
    grid_sigmas: tuple[float, ...] = GRID_SIGMAS
    grid_queries: int = 36
    grid_split: str = "validation"
    grid_only: bool = False
    generalisation: bool = False
    generalisation_only: bool = False
    family_weights: dict[str, Path] | None = None  # family → weights dir of a model trained on it alone
    max_surfaces: int | None = None
    fusion: tuple[str, str] | None = None  # two descriptors of the same keypoints, fused GV (`fusion`)
    calibration_split: str = "validation"  # the split the fused GV's calibrators are fit on
    generalisation_max_surfaces: int | None = None
    precision: str = "int8"
    weights_dir: Path | None = None
    cache_dir: Path | None = None
    align_split: tuple[float, float, float] = (0.4, 0.1, 0.5)
    lr_ratio: float = 0.8
    gv_alpha: int = 15
    gv_rho: float = 0.33
    gv_one_to_one: bool = True
    # The service's similarity check after GV (`matching.similarity_check`; None: the thesis's GV
    # count). With it, a fusion's union row is the service's: the check on both descriptors'
    # GV matches and mutual matches together.
    similarity_tolerance: float | None = None
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        if not self.descriptors:
            raise ValueError("give at least one descriptor")
        for name in self.descriptors:
            if name not in DESCRIPTORS:
                raise ValueError(f"unknown descriptor {name!r}; expected some of {', '.join(DESCRIPTORS)}")
        if not self.scorings:
            raise ValueError("give at least one scoring")
        for name in self.scorings:
            if name not in SCORINGS:
                raise ValueError(f"unknown scoring {name!r}; expected some of {', '.join(SCORINGS)}")
        if len(set(self.descriptors)) != len(self.descriptors) or len(set(self.scorings)) != len(self.scorings):
            raise ValueError("descriptors and scorings must not repeat")
        if self.distractors < 0:
            raise ValueError(f"--distractors must be >= 0 or 'sweep', got {self.distractors}")
        if any(level < 0 for level in self.sweep_levels) or list(self.sweep_levels) != sorted(set(self.sweep_levels)):
            raise ValueError(f"sweep levels must be increasing counts >= 0, got {self.sweep_levels}")
        if self.similarity_tolerance is not None and not (0 < self.similarity_tolerance < 1):
            raise ValueError(f"--similarity-tolerance must be in (0, 1), got {self.similarity_tolerance}")
        if self.similarity_tolerance is not None and not self.gv_one_to_one:
            raise ValueError("--similarity-tolerance counts mutual matches: it cannot go with --gv-many-to-one")
        if self.k < 2:
            raise ValueError(f"--k must be >= 2, got {self.k}")
        if self.vocabulary is not None and len(self.descriptors) != 1:
            raise ValueError("--vocabulary goes with exactly one --descriptor (a vocabulary belongs to one model)")
        for name, value in (("--max-surfaces", self.max_surfaces),
                            ("--generalisation-max-surfaces", self.generalisation_max_surfaces)):
            if value is not None and value < 2:
                raise ValueError(f"{name} must be >= 2, got {value}")
        if self.generalisation_only and not self.generalisation:
            raise ValueError("--generalisation-only needs --generalisation")
        if self.family_weights and not self.generalisation:
            raise ValueError("--family-weights goes with --generalisation")
        if self.grid_only and not self.grid_search:
            raise ValueError("--grid-only needs --grid-search")
        if self.grid_queries < 1:
            raise ValueError(f"--grid-queries must be >= 1, got {self.grid_queries}")
        if self.sweep_budget_s is not None and self.sweep_budget_s < 0:
            raise ValueError("--sweep-budget must be >= 0 seconds")
        if self.fusion is not None:
            self._check_fusion()

    def _check_fusion(self) -> None:
        """--fusion A+B: two different descriptors, both run, with GV, on the main experiment
        without distractors; calibrated on a split other than the queries'."""
        if len(self.fusion) != 2 or self.fusion[0] == self.fusion[1]:
            raise ValueError(f"--fusion takes two different descriptors A+B, got {'+'.join(self.fusion)!r}")
        missing = [name for name in self.fusion if name not in self.descriptors]
        if missing:
            raise ValueError(f"--fusion {'+'.join(self.fusion)}: {', '.join(missing)} must also be in --descriptor")
        if "gv" not in self.scorings:
            raise ValueError("--fusion fuses GV scores: --scoring must include gv")
        if self.distractors or self.sweep:
            raise ValueError("--fusion runs without distractors (--distractors 0)")
        if self.generalisation_only or self.grid_only:
            raise ValueError("--fusion needs the main experiment (not --generalisation-only / --grid-only)")
        if self.calibration_split == self.split:
            raise ValueError(f"the fusion calibrators are fit on split {self.calibration_split!r}, "
                             f"which must not be the query split")
