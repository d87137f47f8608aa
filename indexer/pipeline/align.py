"""Alignment (thesis §2.4–2.6): photos of bark inside the marker frame -> cropped bark images
(the published "CropDataset" layout, with bark masks) and Bark-Aligned patch tuples for training.

Per photo (`align_photo`):
1. the four ArUco markers (DICT_4X4_50, ids 0–3) are found (on a reduced copy of a large photo,
   corners refined at full resolution), each reduced to one centre: the intersection of its
   diagonals by default (exact under perspective), or the thesis's mean of its corners. When
   fewer than four are found the thesis's fixes are tried in order (subtract 65, subtract 100,
   contrast normalisation, a blend with a sharpened copy), keeping every marker any try found.
   A photo that still misses one is reported by name with the reason and skipped.
2. H_i (reference frame R -> photo) by `cv2.findHomography` on the four marker centres;
3. the inset bark quad (the marker rectangle of R shrunk by a margin) is carried into the photo,
   the photo is cropped to the quad's bounding box, optionally downsized by φ (the homography is
   rescaled with it, markers are detected at full resolution), and every pixel outside the quad
   is painted one colour; the mask says which pixels are bark.

Per surface (`bark_aligned`): SIFT keypoints of every aligned photo (on bark, at least 50 px from
its border) are carried to R, thinned greedily by response to points at least 32 px apart, and
each point's 64×64 patch is cut in every photo around H_i(p) with `indexer.core.patches` (mode
"oriented": the photo's own SIFT keypoint there when it found one — within 2 px, size ratio
0.7–1.4 — else the point's frame carried through H_i; mode "thesis": axis-aligned 64 px).
Points whose patch leaves the bark of any photo are dropped. The alignment itself comes only from
detected markers: a synthetic manifest is read for the frame's geometry (R), tree / family ids
and distractors, never for poses.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import sys
import time
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

from indexer import MAX_IMAGE_PIXELS  # noqa: F401  (sets the OpenCV decode limit before cv2)

import cv2
import numpy as np
from tqdm import tqdm

from indexer.core.imageio import ImageError, read_image, write_jpeg, write_png
from indexer.core.patches import (
    ORIENTATIONS,
    PATCH_MODES,
    PATCH_SIZE,
    PatchConf,
    apply_homography,
    extract_patches,
    patch_sides,
    structure_oriented,
    transfer_keypoints,
)

log = logging.getLogger(__name__)

ALIGNMENT_FORMAT = "barkid-align/1"
MARKER_IDS = (0, 1, 2, 3)
FAMILIES = {"EL": "elm", "RP": "redpine"}
DISTRACTOR_DIR = "distractors"
DETECT_SIDE = 2000  # markers are first searched on a copy of at most this long side
MARKER_CENTRES = ("mean", "diagonals")
CUT_CHUNK = 500  # patches per cv2.remap call (its maps must stay under 32767 rows)
HIDDEN_PREFIXES = (".", "__")  # .DS_Store, .git, __MACOSX: not photos, not surfaces
# Default frame for real photos without a manifest: the thesis's frame, laid out as `barkid synth`
# draws it: a 50.5 cm × 15 cm bark window (long side = trunk axis = R's x), 8.5 cm of wood around
# it, the markers centred in the wood at the corners, ids 0..3 = top-left, top-right,
# bottom-right, bottom-left. Which way round the ids really go on a frame does not matter: a
# mirrored layout is recognised per surface (see `main`).
DEFAULT_WINDOW_CM = (50.5, 15.0)
DEFAULT_BORDER_CM = 8.5
# R's resolution for real photos: about what a 4160 × 3120 phone photo of the frame shows, divided
# by φ, so that R's pixels are about the crops' pixels (the 32 px spacing is meant in patch pixels).
DEFAULT_PHOTO_PX_PER_CM = 36.0
# The default margin puts the crop this far inside the bark window (frame edges, shadows).
WINDOW_INSET_CM = 0.5


# --------------------------------------------------------------------------------------------
# Configuration and the reference frame
# --------------------------------------------------------------------------------------------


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
    border_px: keypoints closer than this to the bark border are dropped (crop pixels);
    min_distance: minimum spacing of the Bark-Aligned points in R (R pixels);
    match_radius, size_ratio: how a photo's own SIFT keypoint is accepted for a point (oriented);
      of several detections there (SIFT repeats a keypoint once per orientation peak) the one
      whose angle is nearest the point's carried angle is taken;
    orientation: of oriented patches, "keypoint" (SIFT's angle, default) or "structure" (the
      session-2 structure-tensor axis, see `indexer.core.patches`);
    detect_sigma: Gaussian σ (crop pixels) before SIFT detection, as `indexer.core.signatures` blurs
      before detecting at query time (the learned presets' σ = 3): the training patches are then
      cut around keypoints of the scales and angles the service will see. 0 = no blur (session 2).
    detect_contrast: SIFT's DoG contrast threshold for those detections (OpenCV's default 0.04;
      the service's `SignatureConf.contrast_threshold` is 0.02: the shipped models, trained on
      points found at 0.04, describe the weaker keypoints as well — a fine-tune on points found
      at 0.02 gave the same validation retrieval, session 4).
    paint_bgr: the colour outside the bark quad; workers: surfaces aligned in parallel processes.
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
    detect_contrast: float = 0.04
    paint_bgr: tuple[int, int, int] = (0, 0, 0)
    jpeg_quality: int = 95
    workers: int = 1
    progress: bool = True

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
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        split = tuple(float(s) for s in self.split)
        if len(split) != 3 or min(split) < 0 or abs(sum(split) - 1.0) > 1e-6:
            raise ValueError(f"split must be three fractions >= 0 that sum to 1, got {self.split!r}")


@dataclass(frozen=True)
class ReferenceFrame:
    """The frame's rectangle R. marker_centres (4, 2) in R pixels for ids 0..3; bark_window
    (4, 2) or None; px_per_cm: R pixels per cm of the frame."""

    width: float
    height: float
    px_per_cm: float
    marker_centres: np.ndarray
    bark_window: np.ndarray | None = None

    @classmethod
    def default(cls, px_per_cm: float) -> "ReferenceFrame":
        """The thesis's frame (DEFAULT_WINDOW_CM, DEFAULT_BORDER_CM) at px_per_cm."""
        k, b, (w, h) = float(px_per_cm), DEFAULT_BORDER_CM, DEFAULT_WINDOW_CM
        window = np.array([[b, b], [b + w, b], [b + w, b + h], [b, b + h]]) * k - 0.5
        markers = np.array([[b / 2, b / 2], [b + w + b / 2, b / 2], [b + w + b / 2, b + h + b / 2],
                            [b / 2, b + h + b / 2]]) * k - 0.5
        return cls((w + 2 * b) * k, (h + 2 * b) * k, k, markers, window)

    def rescaled(self, px_per_cm: float) -> "ReferenceFrame":
        """The same frame at another resolution."""
        f = float(px_per_cm) / self.px_per_cm
        scale = lambda pts: (pts + 0.5) * f - 0.5  # noqa: E731  (pixel centres at c * k - 0.5)
        return ReferenceFrame(self.width * f, self.height * f, float(px_per_cm), scale(self.marker_centres),
                              None if self.bark_window is None else scale(self.bark_window))

    @classmethod
    def from_manifest(cls, frame: dict) -> "ReferenceFrame":
        ids = list(frame.get("marker_ids", MARKER_IDS))
        if sorted(ids) != list(MARKER_IDS):
            raise ValueError(f"manifest reference_frame.marker_ids must be 0..3, got {ids}")
        centres = np.asarray(frame["marker_centres"], np.float64)[np.argsort(ids)]
        window = frame.get("bark_window")
        return cls(float(frame["width"]), float(frame["height"]), float(frame["px_per_cm"]),
                   centres, None if window is None else np.asarray(window, np.float64))

    def margin_for(self, margin_cm: float | None) -> float:
        """The margin (cm) actually used: the given one, or the one that reaches WINDOW_INSET_CM
        inside the bark window."""
        if margin_cm is not None:
            return float(margin_cm)
        if self.bark_window is None:
            return 2 * WINDOW_INSET_CM
        (mx0, my0), (mx1, my1) = self.marker_centres.min(0), self.marker_centres.max(0)
        (wx0, wy0), (wx1, wy1) = self.bark_window.min(0), self.bark_window.max(0)
        gap = max(wx0 - mx0, wy0 - my0, mx1 - wx1, my1 - wy1, 0.0)
        return gap / self.px_per_cm + WINDOW_INSET_CM

    def inset_quad(self, margin_cm: float) -> np.ndarray:
        """The bark quad in R: the marker rectangle shrunk by margin_cm. -> (4, 2) float64,
        clockwise from the top-left (y down)."""
        (x0, y0), (x1, y1) = self.marker_centres.min(0), self.marker_centres.max(0)
        m = margin_cm * self.px_per_cm
        if x1 - x0 <= 2 * m or y1 - y0 <= 2 * m:
            raise ValueError(f"margin {margin_cm} cm leaves no bark inside the markers")
        return np.array([[x0 + m, y0 + m], [x1 - m, y0 + m], [x1 - m, y1 - m], [x0 + m, y1 - m]])

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "px_per_cm": self.px_per_cm,
                "marker_ids": list(MARKER_IDS), "marker_centres": self.marker_centres.tolist(),
                "bark_window": None if self.bark_window is None else self.bark_window.tolist()}


# --------------------------------------------------------------------------------------------
# Markers
# --------------------------------------------------------------------------------------------


def _sharpen_blend(grey: np.ndarray) -> np.ndarray:
    kernel = np.array([[0, -1, 0], [-1, 5, -1], [0, -1, 0]], np.float32)
    return cv2.addWeighted(grey, 0.5, cv2.filter2D(grey, -1, kernel), 0.5, 0)


# The thesis's fixes (§2.5), tried in this order after the plain photo.
MARKER_FIXES = (
    ("subtract-65", lambda g: cv2.subtract(g, 65)),
    ("subtract-100", lambda g: cv2.subtract(g, 100)),
    ("clahe", lambda g: cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(g)),
    ("normalize", lambda g: cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX)),
    ("equalize", cv2.equalizeHist),
    ("sharpen-blend", _sharpen_blend),
)

_DETECTOR: cv2.aruco.ArucoDetector | None = None


def _detector() -> cv2.aruco.ArucoDetector:
    global _DETECTOR
    if _DETECTOR is None:
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        _DETECTOR = cv2.aruco.ArucoDetector(dictionary, params)
    return _DETECTOR


@dataclass
class MarkerResult:
    """centres: marker id -> (x, y) in the photo (mean of its corners); tries: the fixes run;
    found_by: marker id -> the try that found it."""

    centres: dict[int, np.ndarray] = field(default_factory=dict)
    tries: list[str] = field(default_factory=list)
    found_by: dict[int, str] = field(default_factory=dict)

    @property
    def missing(self) -> list[int]:
        return [i for i in MARKER_IDS if i not in self.centres]


def marker_centre(quad: np.ndarray, method: str = "diagonals") -> np.ndarray:
    """Centre (2,) of a marker from its corners (4, 2): "mean" of the corners (the thesis), or the
    intersection of the "diagonals" (the exact image of the square's centre under perspective)."""
    if method == "mean":
        return quad.mean(axis=0)
    p0, p1, p2, p3 = quad
    a = np.array([p2 - p0, p1 - p3]).T
    if abs(np.linalg.det(a)) < 1e-9:
        return quad.mean(axis=0)
    t = np.linalg.solve(a, p1 - p0)
    return p0 + t[0] * (p2 - p0)


def _marker_quads(grey: np.ndarray, reduce_to: int | None) -> list[tuple[int, np.ndarray]]:
    """(id, corners (4, 2)) of every detected marker. With reduce_to, detection runs on a copy
    whose long side is reduce_to pixels and the corners are refined on `grey` itself."""
    image, factor = grey, 1.0
    if reduce_to is not None and max(grey.shape) > reduce_to:
        factor = reduce_to / max(grey.shape)
        image = cv2.resize(grey, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
    corners, ids, _ = _detector().detectMarkers(image)
    if ids is None:
        return []
    quads = np.concatenate([c.reshape(4, 2) for c in corners]).astype(np.float32)
    if factor != 1.0:
        quads = (quads + 0.5) / factor - 0.5  # pixel centres
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        quads = cv2.cornerSubPix(grey, quads.reshape(-1, 1, 2), (5, 5), (-1, -1), criteria)
    return list(zip(ids.ravel().tolist(), quads.reshape(-1, 4, 2).astype(np.float64)))


def _detect_once(grey: np.ndarray, reduce_to: int | None = None,
                 centre: str = "diagonals") -> dict[int, tuple[float, np.ndarray]]:
    """id -> (perimeter, centre) for ids 0..3; a repeated id keeps its largest detection."""
    found: dict[int, tuple[float, np.ndarray]] = {}
    for marker_id, quad in _marker_quads(grey, reduce_to):
        if marker_id not in MARKER_IDS:
            continue
        perimeter = float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).sum())
        if marker_id not in found or perimeter > found[marker_id][0]:
            found[marker_id] = (perimeter, marker_centre(quad, centre))
    return found


def detect_markers(grey: np.ndarray, centre: str = "diagonals") -> MarkerResult:
    """Find markers 0..3 in a grey photo (H, W) uint8, with the thesis's retries.

    A photo larger than DETECT_SIDE is searched on a reduced copy first (corners refined at full
    resolution: 3x faster on 13 MP, as accurate); whatever is still missing after every try there
    is searched at full resolution ("…@full" tries)."""
    result = MarkerResult()
    stages = [None] if max(grey.shape) <= DETECT_SIDE else [DETECT_SIDE, None]
    for reduce_to in stages:
        suffix = "@full" if len(stages) > 1 and reduce_to is None else ""
        for name, fix in (("plain", None), *MARKER_FIXES):
            result.tries.append(name + suffix)
            image = grey if fix is None else fix(grey)
            for marker_id, (_, found) in sorted(_detect_once(image, reduce_to, centre).items()):
                if marker_id not in result.centres:
                    result.centres[marker_id] = found
                    result.found_by[marker_id] = name + suffix
            if not result.missing:
                return result
    return result


def _turns(quad: np.ndarray) -> np.ndarray:
    """Cross products of consecutive edges of a closed polygon (4, 2) -> (4,)."""
    e = np.roll(quad, -1, axis=0) - quad
    f = np.roll(e, -1, axis=0)
    return e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0]


def quad_orientation(quad: np.ndarray) -> int:
    """+1 / -1 for a convex quad (4, 2) turning one way or the other, 0 when it is not convex."""
    t = _turns(quad)
    if np.all(t > 1e-6):
        return 1
    if np.all(t < -1e-6):
        return -1
    return 0


# --------------------------------------------------------------------------------------------
# One photo: markers -> homography -> crop, paint, mask
# --------------------------------------------------------------------------------------------


class AlignError(ValueError):
    """A photo cannot be aligned (markers missing, inconsistent layout, bark outside the photo)."""


@dataclass
class AlignedPhoto:
    """crop (h, w, 3) uint8 BGR painted outside the bark; mask (h, w) uint8 255 = bark;
    H_R_to_photo, H_R_to_crop (3, 3); crop_box (x0, y0, x1, y1) in the photo; mirrored: the
    markers turn the other way round than in R; crop_px_per_cm: the crop's resolution at the
    centre of the bark."""

    crop: np.ndarray
    mask: np.ndarray
    H_R_to_photo: np.ndarray
    H_R_to_crop: np.ndarray
    crop_box: tuple[int, int, int, int]
    markers: MarkerResult
    mirrored: bool = False
    crop_px_per_cm: float = 0.0


def align_photo(image: np.ndarray, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                name: str = "photo") -> AlignedPhoto:
    """Align one photo (H, W, 3) uint8 BGR. Raises AlignError with the reason."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    markers = detect_markers(grey, conf.marker_centre)
    if markers.missing:
        found = sorted(markers.centres)
        raise AlignError(
            f"{name}: marker(s) {', '.join(map(str, markers.missing))} not found "
            f"(found {found if found else 'none'}) after tries: {', '.join(markers.tries)}"
        )
    photo_centres = np.array([markers.centres[i] for i in MARKER_IDS], np.float64)
    order = _clockwise_order(frame.marker_centres)  # the frame's corners in turning order
    turn = quad_orientation(photo_centres[order])
    if turn == 0:
        raise AlignError(f"{name}: the four markers do not form a convex quadrilateral "
                         f"(ids 0..3 at {np.round(photo_centres, 1).tolist()})")
    mirrored = turn != quad_orientation(frame.marker_centres[order])
    H, _ = cv2.findHomography(frame.marker_centres, photo_centres, 0)
    if H is None or not np.all(np.isfinite(H)):
        raise AlignError(f"{name}: no homography from the marker centres")
    height, width = grey.shape
    quad = apply_homography(quad_R, H).astype(np.float64)
    x0, y0 = np.floor(quad.min(0)).astype(int)
    x1, y1 = np.ceil(quad.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise AlignError(f"{name}: the bark quad lies outside the photo")
    crop = image[y0:y1, x0:x1]
    to_crop = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    if conf.downsize != 1.0:
        h, w = crop.shape[:2]
        new_w, new_h = max(1, round(w / conf.downsize)), max(1, round(h / conf.downsize))
        crop = cv2.resize(crop, (new_w, new_h), interpolation=cv2.INTER_AREA)
        sx, sy = new_w / w, new_h / h  # cv2.resize maps pixel centres: x' = (x + .5) s - .5
        to_crop = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ to_crop
    else:
        crop = crop.copy()
    H_crop = to_crop @ H
    H_crop /= H_crop[2, 2]
    mask = np.zeros(crop.shape[:2], np.uint8)
    poly = np.round(apply_homography(quad_R, H_crop).astype(np.float64) * 16).astype(np.int32)
    cv2.fillConvexPoly(mask, poly, 255, lineType=cv2.LINE_8, shift=4)
    if not mask.any():
        raise AlignError(f"{name}: the bark quad lies outside the photo")
    crop[mask == 0] = conf.paint_bgr
    return AlignedPhoto(crop, mask, H / H[2, 2], H_crop, (int(x0), int(y0), int(x1), int(y1)), markers,
                        mirrored, frame.px_per_cm * local_scale(H_crop, quad_R.mean(0)))


def local_scale(homography: np.ndarray, point: np.ndarray) -> float:
    """How many target pixels one source pixel spans at `point` (2,): sqrt |det J|."""
    p = np.asarray(point, np.float64)
    ends = apply_homography(np.array([p, p + [1.0, 0.0], p + [0.0, 1.0]]), homography).astype(np.float64)
    u, v = ends[1] - ends[0], ends[2] - ends[0]
    return float(np.sqrt(abs(u[0] * v[1] - u[1] * v[0])))


def _clockwise_order(points: np.ndarray) -> np.ndarray:
    """Indices that put 4 points in angular order around their mean."""
    d = points - points.mean(0)
    return np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")


# --------------------------------------------------------------------------------------------
# Bark-Aligned
# --------------------------------------------------------------------------------------------


@dataclass
class Detections:
    """One photo's SIFT keypoints on bark: kp (m, 4) float32 (x, y, size, angle) in the crop,
    response (m,) float32, border_distance (m,) float32 (pixels to the bark border)."""

    kp: np.ndarray
    response: np.ndarray
    border_distance: np.ndarray


def bark_distance(mask: np.ndarray) -> np.ndarray:
    """Distance of every pixel to the nearest non-bark pixel or the image edge (exact Euclidean).
    mask (h, w) uint8 -> (h, w) float32, 0 off bark."""
    padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def _sample(distance: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """distance (h, w) at the nearest pixel of each point (N, 2); 0 outside the image. -> (N,)."""
    xi, yi = np.round(xy[:, 0]).astype(np.int64), np.round(xy[:, 1]).astype(np.int64)
    h, w = distance.shape
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(xy), np.float32)
    out[inside] = distance[yi[inside], xi[inside]]
    return out


def detect_keypoints(grey: np.ndarray, mask: np.ndarray, distance: np.ndarray,
                     sigma: float = 0.0, contrast_threshold: float = 0.04) -> Detections:
    """SIFT keypoints of a crop (h, w) u8 inside its bark mask (h, w) u8, detected after a
    Gaussian blur σ (0 = none) at a DoG contrast threshold; distance = its `bark_distance`."""
    source = cv2.GaussianBlur(grey, (0, 0), sigmaX=sigma) if sigma > 0 else grey
    keypoints = cv2.SIFT_create(contrastThreshold=contrast_threshold).detect(source, mask)
    if not keypoints:
        empty = np.zeros(0, np.float32)
        return Detections(np.zeros((0, 4), np.float32), empty, empty)
    # The one per-keypoint step: OpenCV hands back a list of KeyPoint objects.
    rows = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response) for k in keypoints], np.float32)
    return Detections(rows[:, :4].copy(), rows[:, 4].copy(), _sample(distance, rows[:, :2]))


def greedy_spacing(xy: np.ndarray, order: np.ndarray, min_distance: float) -> np.ndarray:
    """Greedy thinning: walk points in `order` (best first) and keep one unless a kept point lies
    closer than min_distance. xy (N, 2) -> kept indices (K,) int64, in walk order.

    The walk is sequential by nature, so each step is made O(1): every kept point paints two
    disks into 1-px rasters, an inner one (radius d - √2: surely too close) and an outer one
    (d + √2: maybe too close). A candidate is dropped on the inner disk, kept off the outer
    one, and only on the thin rim between them measured exactly against the kept points of the
    neighbouring grid cells. The result is exactly the greedy one.
    """
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    xy = np.asarray(xy, np.float64)
    rim = 1.4143  # both the kept point and the candidate are rounded to their pixel
    radius = int(np.ceil(min_distance + rim))
    origin = np.floor(xy.min(0)) - radius - 1
    cells = np.round(xy - origin).astype(np.int64)
    width, height = int(cells[:, 0].max()) + radius + 2, int(cells[:, 1].max()) + radius + 2
    inner_buf, outer_buf = bytearray(width * height), bytearray(width * height)
    inner = np.frombuffer(inner_buf, np.uint8).reshape(height, width)
    outer = np.frombuffer(outer_buf, np.uint8).reshape(height, width)
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    r2 = xx**2 + yy**2
    inner_disk = (r2 <= max(min_distance - rim, 0.0) ** 2).astype(np.uint8)
    outer_disk = (r2 <= (min_distance + rim) ** 2).astype(np.uint8)
    flat = (cells[:, 1] * width + cells[:, 0]).tolist()
    cx, cy = cells[:, 0].tolist(), cells[:, 1].tolist()
    px, py = xy[:, 0].tolist(), xy[:, 1].tolist()
    grid: dict[tuple[int, int], list[int]] = {}
    d2 = min_distance * min_distance
    kept: list[int] = []
    for i in order.tolist():
        k = flat[i]
        if inner_buf[k]:
            continue
        gx, gy = int(px[i] // min_distance), int(py[i] // min_distance)
        if outer_buf[k] and any((px[i] - px[j]) ** 2 + (py[i] - py[j]) ** 2 < d2
                                for ox in (-1, 0, 1) for oy in (-1, 0, 1)
                                for j in grid.get((gx + ox, gy + oy), ())):
            continue
        kept.append(i)
        grid.setdefault((gx, gy), []).append(i)
        rows, cols = slice(cy[i] - radius, cy[i] + radius + 1), slice(cx[i] - radius, cx[i] + radius + 1)
        np.bitwise_or(inner[rows, cols], inner_disk, out=inner[rows, cols])
        np.bitwise_or(outer[rows, cols], outer_disk, out=outer[rows, cols])
    return np.asarray(kept, np.int64)


def match_detections(queries: np.ndarray, detections: np.ndarray, radius: float,
                     size_ratio: tuple[float, float]) -> np.ndarray:
    """For each query keypoint (n, 4), the index of the nearest detection (m, 4) within `radius`
    px whose size / query size lies in size_ratio, else -1; among equally near detections (SIFT
    repeats a keypoint at one place for each orientation peak) the one with the nearest angle,
    then the lowest index. -> (n,) int64."""
    n, m = len(queries), len(detections)
    best = np.full(n, -1, np.int64)
    if n == 0 or m == 0:
        return best
    by_x = np.argsort(detections[:, 0], kind="stable")
    xs = detections[by_x, 0]
    lo = np.searchsorted(xs, queries[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, queries[:, 0] + radius, side="right")
    counts = hi - lo
    if counts.sum() == 0:
        return best
    q = np.repeat(np.arange(n), counts)
    starts = np.repeat(lo - np.r_[0, np.cumsum(counts)[:-1]], counts)
    d = by_x[starts + np.arange(len(q))]
    dist2 = ((detections[d, :2] - queries[q, :2]) ** 2).sum(1)
    ratio = detections[d, 2] / np.maximum(queries[q, 2], 1e-6)
    ok = (dist2 <= radius**2) & (ratio >= size_ratio[0]) & (ratio <= size_ratio[1])
    if not ok.any():
        return best
    q, d, dist2 = q[ok], d[ok], dist2[ok]
    turn = np.abs((detections[d, 3] - queries[q, 3] + 180.0) % 360.0 - 180.0)
    pick = np.lexsort((d, turn, dist2, q))  # per query: nearest, nearest angle, lowest index
    q, d = q[pick], d[pick]
    first = np.r_[True, q[1:] != q[:-1]]
    best[q[first]] = d[first]
    return best


def cut_patches(grey: np.ndarray, keypoints: np.ndarray, pconf: PatchConf) -> tuple[np.ndarray, np.ndarray]:
    """`extract_patches` in chunks (one cv2.remap holds at most 511 patches of 64 rows), with the
    structure-tensor orientation made explicit so the frames actually cut are known.
    grey (h, w) u8, keypoints (N, 4) -> patches (N, 64, 64) u8, frames (N, 4) f32."""
    keypoints = np.asarray(keypoints, np.float32)
    patches = np.zeros((len(keypoints), pconf.patch_size, pconf.patch_size), np.uint8)
    frames = keypoints.copy()
    plain = replace(pconf, orientation="keypoint")
    for lo in range(0, len(keypoints), CUT_CHUNK):
        chunk = keypoints[lo:lo + CUT_CHUNK]
        if pconf.mode == "oriented" and pconf.orientation == "structure":
            chunk = structure_oriented(grey, chunk, pconf)
        frames[lo:lo + CUT_CHUNK] = chunk
        patches[lo:lo + CUT_CHUNK] = extract_patches(grey, chunk, plain)
    return patches, frames


@dataclass
class BarkAligned:
    """patches (n, k, 64, 64) uint8; points (n, 4) float32 in R; frames (n, k, 4) float32: the
    keypoint each patch was cut around in its crop (angle after re-orientation); stats."""

    patches: np.ndarray
    points: np.ndarray
    frames: np.ndarray
    stats: dict


def bark_aligned(greys: list[np.ndarray], masks: list[np.ndarray], homographies: list[np.ndarray],
                 conf: AlignConf) -> BarkAligned:
    """Cut the Bark-Aligned tuples of one surface.

    greys: k crops (h_i, w_i) uint8; masks: k bark masks (h_i, w_i) uint8; homographies: k
    3×3 H_R_to_crop. Returns patches (n, k, 64, 64) uint8 in the given photo order.
    """
    k = len(greys)
    pconf = PatchConf(mode=conf.patch_mode, orientation=conf.orientation)
    distances = [bark_distance(m) for m in masks]
    detections = [detect_keypoints(g, m, d, conf.detect_sigma, conf.detect_contrast) for g, m, d in zip(greys, masks, distances)]
    inner = [d.border_distance >= conf.border_px for d in detections]
    in_R = [transfer_keypoints(d.kp[keep], np.linalg.inv(H))
            for d, keep, H in zip(detections, inner, homographies)]
    candidates = np.concatenate(in_R) if k else np.zeros((0, 4), np.float32)
    response = np.concatenate([d.response[keep] for d, keep in zip(detections, inner)])
    order = np.lexsort((np.arange(len(response)), -response))  # best response first, stable
    kept = greedy_spacing(candidates[:, :2].astype(np.float64), order, conf.min_distance)
    points = candidates[kept]
    # Each point's keypoint in every photo, and whether its patch stays on bark there: the patch,
    # whatever its final orientation, lies in the circle of radius side/√2 (+1 px of rounding
    # and interpolation) around its centre.
    per_photo, on_bark, own = [], np.ones(len(points), bool), np.zeros(len(points), np.int64)
    for i in range(k):
        kp = transfer_keypoints(points, homographies[i])
        if conf.patch_mode == "oriented":
            match = match_detections(kp, detections[i].kp, conf.match_radius, conf.size_ratio)
            found = match >= 0
            kp[found, 2:] = detections[i].kp[match[found], 2:]
            own += found
        per_photo.append(kp)
        on_bark &= _sample(distances[i], kp[:, :2]) >= patch_sides(kp, pconf) * np.sqrt(0.5) + 1.0
    patches = np.zeros((int(on_bark.sum()), k, PATCH_SIZE, PATCH_SIZE), np.uint8)
    frames = np.zeros((int(on_bark.sum()), k, 4), np.float32)
    for i in range(k):
        patches[:, i], frames[:, i] = cut_patches(greys[i], per_photo[i][on_bark], pconf)
    stats = {
        "keypoints_detected": int(sum(len(d.kp) for d in detections)),
        "keypoints_inner": int(len(candidates)),
        "points_spaced": int(len(points)),
        "points": int(on_bark.sum()),
        "own_keypoint_fraction": (float(own[on_bark].mean() / k) if conf.patch_mode == "oriented"
                                  and on_bark.any() else None),
    }
    return BarkAligned(patches, points[on_bark].astype(np.float32), frames, stats)


# --------------------------------------------------------------------------------------------
# Dataset discovery, splits
# --------------------------------------------------------------------------------------------


@dataclass
class Surface:
    surface_id: str
    tree_id: str
    family: str
    folder: Path
    files: list[Path]


def surface_family(surface_id: str) -> str:
    """Family from the Bark-Id prefix: EL -> elm, RP -> redpine, else unknown."""
    return FAMILIES.get(surface_id.split("-", 1)[0].upper(), "unknown")


def surface_tree(surface_id: str) -> str:
    """Tree id of a surface: the name before `_frame-N` (two surfaces per tree)."""
    match = re.match(r"^(.*?)_frame-?\d+$", surface_id)
    return match.group(1) if match else surface_id


def _visible_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(HIDDEN_PREFIXES))


def discover(inputs: Path) -> tuple[list[Surface], list[Path], dict, ReferenceFrame | None]:
    """Surfaces, distractor files, the manifest (or {}) and the manifest's R (or None)."""
    if not inputs.is_dir():
        raise ValueError(f"{inputs}: not a folder")
    manifest: dict = {}
    frame: ReferenceFrame | None = None
    manifest_path = inputs / "manifest.json"
    ids: dict[str, tuple[str, str]] = {}
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text())
            frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
            ids = {s["surface_id"]: (s["tree_id"], s["family"]) for s in manifest.get("surfaces", [])}
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{manifest_path}: not a usable manifest ({error})") from None
    surfaces = []
    for folder in sorted(p for p in inputs.iterdir() if p.is_dir()):
        if folder.name == DISTRACTOR_DIR or folder.name.startswith(HIDDEN_PREFIXES):
            continue
        files = _visible_files(folder)
        if not files:
            continue
        tree_id, family = ids.get(folder.name, (surface_tree(folder.name), surface_family(folder.name)))
        surfaces.append(Surface(folder.name, tree_id, family, folder, files))
    if manifest.get("distractors"):
        distractors = [inputs / d["file"] for d in manifest["distractors"]]
    elif (inputs / DISTRACTOR_DIR).is_dir():
        distractors = _visible_files(inputs / DISTRACTOR_DIR)
    else:
        distractors = []
    return surfaces, distractors, manifest, frame


def make_splits(surfaces: list[tuple[str, str, str]], fractions: tuple[float, float, float],
                seed: int) -> dict:
    """Split (surface_id, tree_id, family) rows by tree into train / validation / test.

    Trees are shuffled with `seed` within each family and each family is cut by `fractions`
    (largest remainder), so both surfaces of a tree share a split and each split keeps the
    family mix. With 3 trees or more, no split with a fraction > 0 is left empty (a tree moves
    from the largest split), so that small datasets can still train and validate.
    Also "by_family": family -> surface ids.
    """
    rng = np.random.default_rng(seed)
    names = ("train", "validation", "test")
    trees: dict[str, dict[str, list[str]]] = {}
    by_family: dict[str, list[str]] = {}
    for surface_id, tree_id, family in surfaces:
        trees.setdefault(family, {}).setdefault(tree_id, []).append(surface_id)
        by_family.setdefault(family, []).append(surface_id)
    # assigned[name][family] = tree ids, in shuffled order
    assigned: dict[str, dict[str, list[str]]] = {name: {} for name in names}
    for family in sorted(trees):
        tree_ids = sorted(trees[family])
        tree_ids = [tree_ids[i] for i in rng.permutation(len(tree_ids))]
        raw = np.asarray(fractions, np.float64) * len(tree_ids)
        counts = np.floor(raw).astype(int)
        for j in np.argsort(-(raw - counts), kind="stable")[: len(tree_ids) - counts.sum()]:
            counts[j] += 1
        bounds = np.r_[0, np.cumsum(counts)]
        for name, lo, hi in zip(names, bounds[:-1], bounds[1:]):
            assigned[name][family] = tree_ids[lo:hi]
    size = lambda name: sum(len(t) for t in assigned[name].values())  # noqa: E731
    if sum(size(n) for n in names) >= 3:
        for name, fraction in zip(names, fractions):
            if fraction > 0 and size(name) == 0:
                donor = max((n for n in names if n != name), key=lambda n: (size(n), -names.index(n)))
                family = max(sorted(assigned[donor]), key=lambda f: len(assigned[donor][f]))
                assigned[name].setdefault(family, []).append(assigned[donor][family].pop())
    splits: dict = {name: sorted(sid for family in assigned[name].values() for tree in family
                                 for sid in trees_of(trees, tree)) for name in names}
    splits["by_family"] = {f: sorted(s) for f, s in sorted(by_family.items())}
    splits["seed"] = int(seed)
    splits["fractions"] = [float(f) for f in fractions]
    return splits


def trees_of(trees: dict[str, dict[str, list[str]]], tree_id: str) -> list[str]:
    """Surface ids of one tree (trees: family -> tree -> surfaces)."""
    return next(t[tree_id] for t in trees.values() if tree_id in t)


# --------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------


def _example_figure(path: Path, surface_id: str, patches: np.ndarray, point: np.ndarray,
                    frames: np.ndarray, homographies: list[np.ndarray], stems: list[str],
                    mode: str) -> None:
    """Thesis figure 2.6: one point's patch in every photo (k, 64, 64); the red arrow is the
    frame's "up" (R's -y) seen in each patch, i.e. how the photo was turned. frames (k, 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = patches.shape[0]
    cols = min(6, k)
    rows = (k + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 2.2 * rows + 0.5), squeeze=False)
    centre = np.array(point[:2], np.float64)
    for i, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if i >= k:
            continue
        ax.imshow(patches[i], cmap="gray", vmin=0, vmax=255)
        ends = apply_homography(np.array([centre, centre - [0.0, 10.0]]), homographies[i])
        up = (ends[1] - ends[0]).astype(np.float64)
        up /= max(float(np.linalg.norm(up)), 1e-9)
        if mode == "oriented":  # express it in the patch's axes u = (cos, -sin), v = (sin, cos)
            a = np.deg2rad(frames[i, 3])
            up = np.array([up @ [np.cos(a), -np.sin(a)], up @ [np.sin(a), np.cos(a)]])
        c = PATCH_SIZE / 2
        ax.annotate("", xy=(c + 20 * up[0], c + 20 * up[1]), xytext=(c, c),
                    arrowprops={"color": "red", "width": 1.0, "headwidth": 5, "headlength": 5})
        label = stems[i][len(surface_id):].lstrip("_-") if stems[i].startswith(surface_id) else stems[i]
        ax.set_title(label[-28:] or stems[i][-28:], fontsize=7)
    fig.suptitle(f"{surface_id}: one point at ({point[0]:.0f}, {point[1]:.0f}) in R, "
                 f"its {mode} patch in {k} photos (red: the frame's up)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(conf: AlignConf, inputs: Path, out: Path) -> Path:
    """Align every photo under `inputs`, write CropDataset, BarkAligned, alignment.json,
    splits.json and aligned_example.png under `out`. Returns `out`."""
    inputs, out = Path(inputs), Path(out)
    surfaces, distractors, manifest, frame = discover(inputs)
    if not surfaces:
        raise ValueError(f"{inputs}: no surface folders with photos (expected IN/<surface_id>/*.jpg)")
    if out.resolve() == inputs.resolve() or inputs.resolve() in out.resolve().parents:
        raise ValueError(f"{out}: the output folder must not be the input folder or inside it")
    if frame is None:
        frame = ReferenceFrame.default(conf.px_per_cm or DEFAULT_PHOTO_PX_PER_CM / conf.downsize)
    elif conf.px_per_cm is not None:
        frame = frame.rescaled(conf.px_per_cm)
    margin_cm = frame.margin_for(conf.margin_cm)
    quad_R = frame.inset_quad(margin_cm)
    crop_root, aligned_root = out / "CropDataset", out / "BarkAligned"
    (aligned_root / "points").mkdir(parents=True, exist_ok=True)
    crop_root.mkdir(parents=True, exist_ok=True)

    photos_json: list[dict] = []
    surfaces_json: dict[str, dict] = {}
    failures: list[str] = []
    example: tuple | None = None
    started = time.perf_counter()
    job = partial(process_surface, frame=frame, quad_R=quad_R, conf=conf, strict_chirality=bool(manifest),
                  crop_root=crop_root, aligned_root=aligned_root)
    with tqdm(total=sum(len(s.files) for s in surfaces), desc="align", unit="photo",
              disable=not conf.progress) as bar:
        if conf.workers == 1:
            results = (job(surface, progress=bar.update) for surface in surfaces)
        else:
            # spawn, not fork: a forked child inherits locks held by the parent's other threads
            # (BLAS, onnxruntime, a server's threads) and can hang forever (seen in the test run).
            pool = ProcessPoolExecutor(max_workers=conf.workers, initializer=cv2.setNumThreads, initargs=(1,),
                                       mp_context=multiprocessing.get_context("spawn"))
            results = pool.map(job, surfaces)
        try:
            for surface, (entries, info, surface_example) in zip(surfaces, results):
                if conf.workers != 1:
                    bar.update(len(surface.files))
                bar.set_postfix_str(surface.surface_id)
                for entry in entries:
                    if entry["status"] != "ok":
                        log.warning("%s", entry["reason"])
                        failures.append(entry["reason"])
                if "reason" in info:
                    log.warning("%s: %s", surface.surface_id, info["reason"])
                photos_json.extend(entries)
                surfaces_json[surface.surface_id] = info
                if example is None and surface_example is not None:
                    example = surface_example
        finally:
            if conf.workers != 1:
                pool.shutdown(cancel_futures=True)

    distractors_json = _copy_distractors(distractors, inputs, crop_root / DISTRACTOR_DIR, manifest, failures)
    usable = [(sid, i["tree_id"], i["family"]) for sid, i in surfaces_json.items() if i["n_points"] > 0]
    splits = make_splits(usable, conf.split, conf.seed)
    (out / "splits.json").write_text(json.dumps(splits, indent=1))
    if example is not None:
        _example_figure(out / "aligned_example.png", *example, mode=conf.patch_mode)

    ok = sum(p["status"] == "ok" for p in photos_json)
    points = [i["n_points"] for i in surfaces_json.values()]
    scales = [p["crop_px_per_cm"] for p in photos_json if p["status"] == "ok"]
    summary = {
        "photos": len(photos_json), "photos_ok": ok, "photos_failed": len(photos_json) - ok,
        "surfaces": len(surfaces_json), "surfaces_with_points": len(usable),
        "points_per_surface": {sid: i["n_points"] for sid, i in surfaces_json.items()},
        "points_min": min(points), "points_median": float(np.median(points)), "points_max": max(points),
        "crop_px_per_cm_median": round(float(np.median(scales)), 2) if scales else None,
        "R_px_per_cm": frame.px_per_cm,
        "distractors": sum(d["status"] == "ok" for d in distractors_json),
        "seconds": round(time.perf_counter() - started, 2),
        "seconds_per_surface": round(float(np.median([i["seconds"] for i in surfaces_json.values()])), 2),
        "cpu_seconds_per_surface": round(float(np.median([i["cpu_seconds"] for i in surfaces_json.values()])), 2),
        "failures": failures,
    }
    alignment = {
        "format": ALIGNMENT_FORMAT, "input": str(inputs),
        "conf": {**asdict(conf), "margin_cm_used": margin_cm},
        "reference_frame": {**frame.to_json(), "inset_quad": quad_R.tolist()},
        "patch_size": PATCH_SIZE, "photos": photos_json, "surfaces": surfaces_json,
        "distractors": distractors_json, "summary": summary,
    }
    (out / "alignment.json").write_text(json.dumps(alignment, indent=1))
    return out


def process_surface(surface: Surface, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                    strict_chirality: bool, crop_root: Path, aligned_root: Path,
                    progress=lambda n: None) -> tuple[list[dict], dict, tuple | None]:
    """Align one surface and write its crops, masks and Bark-Aligned files.
    -> (alignment.json entry per file, the surface's entry, the example figure's data or None)."""
    t0, c0 = time.perf_counter(), time.process_time()
    entries, aligned = _align_surface(surface, frame, quad_R, conf, strict_chirality, progress)
    folder = crop_root / surface.surface_id
    folder.mkdir(exist_ok=True)
    greys, masks, homs, stems = [], [], [], []
    for entry, photo in zip(entries, aligned):
        stem = Path(entry["file"]).stem
        if photo is None:
            if not any(e["status"] == "ok" and Path(e["file"]).stem == stem for e in entries):
                for stale in (folder / f"{stem}.jpg", folder / f"{stem}_mask.png"):
                    stale.unlink(missing_ok=True)  # left by an earlier run
            continue
        write_jpeg(folder / f"{stem}.jpg", photo.crop, conf.jpeg_quality)
        write_png(folder / f"{stem}_mask.png", photo.mask)
        greys.append(cv2.cvtColor(photo.crop, cv2.COLOR_BGR2GRAY))
        masks.append(photo.mask)
        homs.append(photo.H_R_to_crop)
        stems.append(stem)
    del aligned
    info: dict = {"tree_id": surface.tree_id, "family": surface.family, "photos": stems,
                  "n_points": 0, "bark_aligned": None}
    target = aligned_root / f"{surface.surface_id}.npy"
    points_target = aligned_root / "points" / f"{surface.surface_id}.npy"
    example = None
    if len(greys) >= 2:
        result = bark_aligned(greys, masks, homs, conf)
        np.save(target, result.patches)
        np.save(points_target, result.points)
        info.update(n_points=len(result.points), bark_aligned=f"BarkAligned/{surface.surface_id}.npy",
                    stats=result.stats)
        if len(result.points):
            example = (surface.surface_id, result.patches[0], result.points[0], result.frames[0], homs, stems)
    else:
        info["reason"] = f"only {len(greys)} photo(s) aligned; Bark-Aligned needs at least 2"
        target.unlink(missing_ok=True)
        points_target.unlink(missing_ok=True)
    info["seconds"] = round(time.perf_counter() - t0, 3)
    info["cpu_seconds"] = round(time.process_time() - c0, 3)  # all threads of this process
    return entries, info, example


def _align_surface(surface: Surface, frame: ReferenceFrame, quad_R: np.ndarray, conf: AlignConf,
                   strict_chirality: bool, progress=lambda n: None) -> tuple[list[dict], list[AlignedPhoto | None]]:
    """Align the photos of one surface (in memory). -> one alignment.json entry per file and the
    aligned photo (or None). The markers of every photo must turn the same way as R's
    (`strict_chirality`, known frame) or as most photos of the surface (unknown real frame)."""
    entries: list[dict] = []
    aligned: list[AlignedPhoto | None] = []
    seen_stems: set[str] = set()
    for path in surface.files:
        rel = f"{surface.surface_id}/{path.name}"
        entry: dict = {"surface_id": surface.surface_id, "file": rel, "status": "ok", "reason": None}
        photo = None
        try:
            if path.stem in seen_stems:
                raise AlignError(f"{rel}: another photo of this folder has the same stem {path.stem!r}")
            photo = align_photo(read_image(path), frame, quad_R, conf, name=rel)
            seen_stems.add(path.stem)
        except ImageError as error:
            entry.update(status="error", reason=str(error))
        except AlignError as error:
            entry.update(status="failed", reason=str(error))
        entries.append(entry)
        aligned.append(photo)
        progress(1)
    flags = [p.mirrored for p in aligned if p is not None]
    expected = False if strict_chirality or not flags else sum(flags) > len(flags) / 2
    for i, (entry, photo) in enumerate(zip(entries, aligned)):
        if photo is None:
            continue
        if photo.mirrored != expected:
            entry.update(status="failed", reason=(
                f"{entry['file']}: markers 0..3 go round the other way than "
                f"{'in the frame' if strict_chirality else 'in the other photos of the surface'} "
                f"(a misread marker id?)"))
            aligned[i] = None
            continue
        stem = Path(entry["file"]).stem
        entry.update(
            crop=f"CropDataset/{surface.surface_id}/{stem}.jpg",
            mask=f"CropDataset/{surface.surface_id}/{stem}_mask.png",
            H_R_to_photo=photo.H_R_to_photo.tolist(), H_R_to_crop=photo.H_R_to_crop.tolist(),
            crop_box=list(photo.crop_box), crop_size=[photo.crop.shape[1], photo.crop.shape[0]],
            crop_px_per_cm=round(photo.crop_px_per_cm, 3),
            markers_found_by={str(k): n for k, n in sorted(photo.markers.found_by.items())},
        )
    return entries, aligned


def _copy_distractors(files: list[Path], inputs: Path, target: Path, manifest: dict,
                      failures: list[str]) -> list[dict]:
    """Copy distractor photos through (they are already cropped) with full bark masks."""
    entries = []
    if files:
        target.mkdir(parents=True, exist_ok=True)
    families = {str(inputs / d["file"]): d.get("family") for d in manifest.get("distractors", [])}
    for path in files:
        rel = f"{DISTRACTOR_DIR}/{path.name}"
        entry = {"file": rel, "family": families.get(str(path)), "status": "ok", "reason": None}
        try:
            image = read_image(path)
        except ImageError as error:
            entry.update(status="error", reason=str(error))
            log.warning("%s", error)
            failures.append(str(error))
        else:
            shutil.copyfile(path, target / path.name)
            write_png(target / f"{path.stem}_mask.png", np.full(image.shape[:2], 255, np.uint8))
            entry["crop"] = f"CropDataset/{rel}"
        entries.append(entry)
    return entries


def summary_line(out: Path) -> str:
    """One line for the command's output, from OUT/alignment.json."""
    s = json.loads((Path(out) / "alignment.json").read_text())["summary"]
    return (f"aligned {s['photos_ok']}/{s['photos']} photos ({s['photos_failed']} failed), "
            f"{s['surfaces_with_points']}/{s['surfaces']} surfaces with points "
            f"(min {s['points_min']}, median {s['points_median']:.0f}, max {s['points_max']} per surface), "
            f"{s['distractors']} distractors, {s['seconds']:.1f} s "
            f"({s['seconds_per_surface']:.1f} s, {s['cpu_seconds_per_surface']:.1f} CPU s per surface)")


def _split_arg(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three fractions like 0.6,0.15,0.25, got {text!r}") from None
    if len(parts) != 3 or min(parts) < 0 or abs(sum(parts) - 1.0) > 1e-6:
        raise argparse.ArgumentTypeError(f"expected three fractions >= 0 that sum to 1, got {text!r}")
    return parts  # type: ignore[return-value]


def _positive(text: str, low: float, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
    if not (np.isfinite(value) and value >= low):
        raise argparse.ArgumentTypeError(f"{what} must be >= {low:g}, got {text!r}")
    return value


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="barkid align",
        description="Crop frame photos to bark (CropDataset) and cut Bark-Aligned patch tuples.",
    )
    parser.add_argument("inputs", metavar="IN", type=Path,
                        help="IN/<surface_id>/*.jpg (Bark-Id layout) or a `barkid synth` folder")
    parser.add_argument("out", metavar="OUT", type=Path, help="output folder")
    parser.add_argument("--downsize", metavar="PHI", type=lambda t: _positive(t, 1.0, "--downsize"),
                        default=1.0, help="divide each crop by PHI >= 1 (default 1)")
    parser.add_argument("--margin", metavar="CM", type=lambda t: _positive(t, 0.0, "--margin"),
                        default=None, help="inset of the crop from the marker centres, cm "
                        "(default: just inside the frame's bark window)")
    parser.add_argument("--px-per-cm", metavar="K", type=lambda t: _positive(t, 1e-3, "--px-per-cm"),
                        default=None, help="resolution of the reference frame R (default: the "
                        f"manifest's, else {DEFAULT_PHOTO_PX_PER_CM:g}/PHI)")
    parser.add_argument("--marker-centre", choices=MARKER_CENTRES, default="diagonals",
                        help="intersection of the marker's diagonals (default, exact under "
                        "perspective) or the mean of its corners (the thesis)")
    parser.add_argument("--patch-mode", choices=PATCH_MODES, default="oriented",
                        help="oriented: pose-normalised by the detector (default); thesis: fixed 64 px")
    parser.add_argument("--orientation", choices=ORIENTATIONS, default="keypoint",
                        help="oriented patches: SIFT's angle (default) or the structure-tensor axis")
    parser.add_argument("--detect-sigma", metavar="SIGMA", type=lambda t: _positive(t, 0.0, "--detect-sigma"),
                        default=3.0, help="Gaussian blur before SIFT detection, crop pixels "
                        "(default 3 = the learned descriptors' query-time σ; 0 = none)")
    parser.add_argument("--detect-contrast", metavar="T", type=float, default=AlignConf.detect_contrast,
                        help="SIFT's DoG contrast threshold of those detections (default "
                        f"{AlignConf.detect_contrast:g}, OpenCV's, as the shipped models were trained; the "
                        "service detects at 0.02, and a fine-tune on points found at 0.02 did not retrieve better)")
    parser.add_argument("--min-distance", metavar="PX", type=lambda t: _positive(t, 1.0, "--min-distance"),
                        default=AlignConf.min_distance, help="minimum spacing of the points in R, "
                        f"pixels (default {AlignConf.min_distance:g})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the split (default 0)")
    parser.add_argument("--split", type=_split_arg, default=(0.6, 0.15, 0.25),
                        help="train,validation,test fractions by tree (default 0.6,0.15,0.25)")
    parser.add_argument("--workers", type=int, default=1,
                        help="surfaces aligned in parallel processes (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        conf = AlignConf(downsize=args.downsize, margin_cm=args.margin, px_per_cm=args.px_per_cm,
                         marker_centre=args.marker_centre, patch_mode=args.patch_mode,
                         orientation=args.orientation, detect_sigma=args.detect_sigma,
                         detect_contrast=args.detect_contrast, seed=args.seed,
                         min_distance=args.min_distance, split=args.split, workers=args.workers,
                         progress=not args.quiet)
        out = main(conf, args.inputs, args.out)
    except ValueError as error:
        print(f"barkid align: {error}", file=sys.stderr)
        return 2
    print(summary_line(out))
    failures = json.loads((out / "alignment.json").read_text())["summary"]["failures"]
    for reason in failures:
        print(f"  not aligned: {reason}")
    return 0 if json.loads((out / "alignment.json").read_text())["summary"]["surfaces_with_points"] else 1
