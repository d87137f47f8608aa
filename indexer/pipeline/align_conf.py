"""`AlignConf`: the settings of `barkid align`, shared by the step (`align`) and the Bark-Aligned
cutter (`bark_aligned`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from indexer.core.keypoints import OPENCV_CONTRAST_THRESHOLD, parse_normalisation
from indexer.core.patches import ORIENTATIONS, PATCH_MODES
from indexer.core.signatures import NORMALISE
from indexer.pipeline.markers import MARKER_CENTRES


@dataclass(frozen=True)
class AlignConf:
    """Settings of `barkid align`.

    downsize: φ ≥ 1, each crop is divided by it (thesis §2.5, step 2);
    margin_cm: inset of the bark quad from the marker centres, in cm of the frame; None = the
      manifest's bark window (or the default frame's) shrunk by WINDOW_INSET_CM;
    px_per_cm: resolution of R; None = the manifest's, else DEFAULT_PHOTO_PX_PER_CM / φ;
    marker_centre: intersection of the marker's "diagonals" (exact under perspective: on 13 MP
      synthetic photos 0.11 px median error against 0.68 px) or the "mean" of its corners (thesis);
    patch_mode: "oriented" (pose-normalised by the detector's own size / angle) or "thesis"
      (axis-aligned 64 px); seed, split: the train / validation / test split by tree;
    border_px: keypoints closer than this to the bark border are dropped (crop pixels; the
      training points are found by `indexer.core.keypoints`, as the service's query points);
    min_distance: minimum spacing of the Bark-Aligned points in R (R pixels);
    match_radius, size_ratio: how a photo's own SIFT keypoint is accepted for a point (oriented);
      of several detections there (SIFT repeats a keypoint once per orientation peak) the one
      whose angle is nearest the point's carried angle is taken;
    orientation: of oriented patches, "keypoint" (SIFT's angle, default) or "structure" (the
      structure-tensor axis, for models trained on it; see `indexer.core.patches`);
    detect_sigma: Gaussian σ (crop pixels) before SIFT detection, as `indexer.core.signatures` blurs
      before detecting at query time (the learned presets' σ = 3): the training patches are then
      cut around keypoints of the scales and angles the service will see. 0 = no blur.
    detect_contrast: SIFT's DoG contrast threshold for those detections (OpenCV's default 0.04;
      the service's `SignatureConf.contrast_threshold` is 0.02: the shipped models, trained on
      points found at 0.04, describe the weaker keypoints as well, and a fine-tune on points found
      at 0.02 retrieved no better: docs/decisions/contrast-threshold.md).
    detect_normalise: the illumination normalisation of the crop before that detection
      (`indexer.core.keypoints.parse_normalisation`, as `SignatureConf.normalise`): by default the
      presets' `NORMALISE` ("clahe:2:8", as the shipped DeepBark was trained), so that the training
      points are the keypoints a query detects; "none" as the shipped SqueezeBark was trained.
    paint_bgr: the colour outside the bark quad; workers: surfaces aligned in parallel processes;
    frame: the frame in photos without a manifest — a frame-<name>.json of `barkid frame` or a
      name of `indexer.core.frame.FRAMES`; None = IN/frame.json, else the thesis frame.
    """

    downsize: float = 1.0
    margin_cm: float | None = None
    px_per_cm: float | None = None
    marker_centre: str = "diagonals"
    patch_mode: str = "oriented"
    seed: int = 0
    split: tuple[float, float, float] = (0.6, 0.15, 0.25)
    border_px: float = 50.0
    min_distance: float = 32.0
    match_radius: float = 2.0
    size_ratio: tuple[float, float] = (0.7, 1.4)
    orientation: str = "keypoint"
    detect_sigma: float = 3.0
    detect_contrast: float = OPENCV_CONTRAST_THRESHOLD
    detect_normalise: str = NORMALISE
    paint_bgr: tuple[int, int, int] = (0, 0, 0)
    jpeg_quality: int = 95
    workers: int = 1
    progress: bool = True
    frame: str | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.downsize) and self.downsize >= 1.0):
            raise ValueError(f"downsize φ must be a number >= 1, got {self.downsize!r}")
        if self.margin_cm is not None and not (np.isfinite(self.margin_cm) and self.margin_cm >= 0):
            raise ValueError(f"margin must be a number of cm >= 0, got {self.margin_cm!r}")
        if self.px_per_cm is not None and not (np.isfinite(self.px_per_cm) and self.px_per_cm > 0):
            raise ValueError(f"px_per_cm must be a number > 0, got {self.px_per_cm!r}")
        if self.marker_centre not in MARKER_CENTRES:
            raise ValueError(f"unknown marker centre {self.marker_centre!r}; expected one of {MARKER_CENTRES}")
        if self.patch_mode not in PATCH_MODES:
            raise ValueError(f"unknown patch mode {self.patch_mode!r}; expected one of {PATCH_MODES}")
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"unknown orientation {self.orientation!r}; expected one of {ORIENTATIONS}")
        if not (np.isfinite(self.detect_sigma) and self.detect_sigma >= 0):
            raise ValueError(f"detect_sigma must be a number >= 0, got {self.detect_sigma!r}")
        if not (np.isfinite(self.detect_contrast) and 0.0 < self.detect_contrast < 1.0):
            raise ValueError(f"detect_contrast must be in (0, 1), got {self.detect_contrast!r}")
        parse_normalisation(self.detect_normalise)
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        split = tuple(float(s) for s in self.split)
        if len(split) != 3 or min(split) < 0 or abs(sum(split) - 1.0) > 1e-6:
            raise ValueError(f"split must be three fractions >= 0 that sum to 1, got {self.split!r}")
