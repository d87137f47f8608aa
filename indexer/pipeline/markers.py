"""The frame's markers and reference frame (thesis §2.5): finding the four ArUco markers of a photo
(DICT_4X4_50, ids 0–3) with the thesis's retries, reducing each to one centre, and the rectangle R
they span, in which every photo of a surface is aligned.

A photo larger than DETECT_SIDE is searched on a reduced copy first (corners refined at full
resolution). When fewer than four markers are found the thesis's fixes are tried in order
(subtract 65, subtract 100, contrast normalisation, a blend with a sharpened copy), keeping every
marker any try found. A marker's centre is the intersection of its diagonals by default (exact
under perspective) or the thesis's mean of its corners.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from indexer import MAX_IMAGE_PIXELS  # noqa: F401  (sets the OpenCV decode limit before cv2)
from indexer.core.frame import MARKER_IDS, THESIS_FRAME, FrameSpec, aruco_dictionary

DETECT_SIDE = 2000  # markers are first searched on a copy of at most this long side
MARKER_CENTRES = ("mean", "diagonals")
# Default frame for real photos without a manifest or a frame definition: the thesis's frame, as
# `barkid synth` draws it (`indexer.core.frame.THESIS_FRAME`). Which way round the ids really go
# on a frame does not matter: a mirrored layout is recognised per surface (`indexer.pipeline.align`).
# The default margin puts the crop this far inside the bark window (frame edges, shadows).
WINDOW_INSET_CM = 0.5


@dataclass(frozen=True)
class ReferenceFrame:
    """The frame's rectangle R. marker_centres (4, 2) in R pixels for ids 0..3; bark_window
    (4, 2) or None; px_per_cm: R pixels per cm of the frame."""

    width: float
    height: float
    px_per_cm: float
    marker_centres: np.ndarray
    bark_window: np.ndarray | None = None
    marker_cm: float = THESIS_FRAME.marker_cm
    name: str = THESIS_FRAME.name

    @classmethod
    def default(cls, px_per_cm: float) -> "ReferenceFrame":
        """The thesis's frame at px_per_cm."""
        return cls.from_spec(THESIS_FRAME, px_per_cm)

    @classmethod
    def from_spec(cls, spec: FrameSpec, px_per_cm: float) -> "ReferenceFrame":
        """A frame definition (`indexer.core.frame`) at px_per_cm R pixels per cm."""
        k = float(px_per_cm)
        (w, h) = spec.size_cm
        return cls(w * k, h * k, k, spec.marker_centres_cm() * k - 0.5, spec.window_corners_cm() * k - 0.5,
                   spec.marker_cm, spec.name)

    def marker_corners(self) -> np.ndarray:
        """The black squares' corners (4 markers, 4, 2) in R, in ArUco's corner order."""
        offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * self.marker_cm * self.px_per_cm / 2
        return self.marker_centres[:, None, :] + offsets[None]

    def rescaled(self, px_per_cm: float) -> "ReferenceFrame":
        """The same frame at another resolution."""
        f = float(px_per_cm) / self.px_per_cm
        scale = lambda pts: (pts + 0.5) * f - 0.5  # noqa: E731  (pixel centres at c * k - 0.5)
        return ReferenceFrame(self.width * f, self.height * f, float(px_per_cm), scale(self.marker_centres),
                              None if self.bark_window is None else scale(self.bark_window), self.marker_cm, self.name)

    @classmethod
    def from_manifest(cls, frame: dict) -> "ReferenceFrame":
        ids = list(frame.get("marker_ids", MARKER_IDS))
        if sorted(ids) != list(MARKER_IDS):
            raise ValueError(f"manifest reference_frame.marker_ids must be 0..3, got {ids}")
        centres = np.asarray(frame["marker_centres"], np.float64)[np.argsort(ids)]
        window = frame.get("bark_window")
        return cls(float(frame["width"]), float(frame["height"]), float(frame["px_per_cm"]),
                   centres, None if window is None else np.asarray(window, np.float64),
                   float(frame.get("marker_cm", THESIS_FRAME.marker_cm)), str(frame.get("name", THESIS_FRAME.name)))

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
                "bark_window": None if self.bark_window is None else self.bark_window.tolist(),
                "marker_cm": self.marker_cm, "name": self.name}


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
        _DETECTOR = cv2.aruco.ArucoDetector(aruco_dictionary(), params)
    return _DETECTOR


@dataclass
class MarkerResult:
    """centres: marker id -> (x, y) in the photo; corners: marker id -> its corners (4, 2) in
    ArUco's order; tries: the fixes run; found_by: marker id -> the try that found it."""

    centres: dict[int, np.ndarray] = field(default_factory=dict)
    corners: dict[int, np.ndarray] = field(default_factory=dict)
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
                 centre: str = "diagonals") -> dict[int, tuple[float, np.ndarray, np.ndarray]]:
    """id -> (perimeter, centre, corners (4, 2)) for ids 0..3; a repeated id keeps its largest
    detection."""
    found: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
    for marker_id, quad in _marker_quads(grey, reduce_to):
        if marker_id not in MARKER_IDS:
            continue
        perimeter = float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).sum())
        if marker_id not in found or perimeter > found[marker_id][0]:
            found[marker_id] = (perimeter, marker_centre(quad, centre), quad)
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
            for marker_id, (_, found, quad) in sorted(_detect_once(image, reduce_to, centre).items()):
                if marker_id not in result.centres:
                    result.centres[marker_id] = found
                    result.corners[marker_id] = quad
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


def clockwise_order(points: np.ndarray) -> np.ndarray:
    """Indices that put 4 points in angular order around their mean."""
    d = points - points.mean(0)
    return np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")

