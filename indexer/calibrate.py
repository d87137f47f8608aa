"""`barkid calibrate`: the novel-surface threshold on the GV score.

A query is called *known* when its best tree's GV score (verified matches) is ≥ threshold.
Given the best scores of known positives (held-out photos of enrolled surfaces) and of known
negatives (photos of never-enrolled surfaces, distractors), the threshold is the smallest score
that keeps the false-accept rate (negatives called known) at or below the target (default 1 %);
it is stored in the settings table (`threshold`) with the rates it achieves
(`threshold_calibration`), and every identification reports which threshold it used.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_TARGET_FAR = 0.01


@dataclass(frozen=True)
class Calibration:
    """A threshold and what it achieves on the calibration scores."""

    threshold: float
    target_false_accept_rate: float
    false_accept_rate: float  # negatives with score >= threshold / negatives
    true_accept_rate: float  # positives with score >= threshold / positives
    positives: int
    negatives: int
    descriptor_model: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def threshold_from_scores(positive_scores: np.ndarray, negative_scores: np.ndarray,
                          target_far: float = DEFAULT_TARGET_FAR) -> Calibration:
    """The smallest threshold whose false-accept rate on `negative_scores` (n,) is ≤ target_far.

    positive_scores (p,), negative_scores (n,): best GV score of each calibration query.
    """
    raise NotImplementedError


def store_calibration(store: Any, calibration: Calibration) -> None:
    """Write the threshold and its rates to the settings table."""
    raise NotImplementedError


def calibrate(identifier: Any, positives: list[Path], negatives: list[Path],
              target_far: float = DEFAULT_TARGET_FAR, *, store: bool = True,
              progress: bool = True) -> Calibration:
    """Identify each photo (no log, no geographic filter), take its best score, pick the threshold.

    positives: held-out photos of enrolled surfaces; negatives: photos of surfaces never enrolled.
    """
    raise NotImplementedError


def main(conf: dict[str, Any], inputs: dict[str, Path], out: Path) -> Path:
    raise NotImplementedError


def cli(argv: list[str]) -> int:
    raise NotImplementedError
