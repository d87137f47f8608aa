"""The marker frame's one definition: the bark window, the wood (or card) around it, the four
ArUco markers (dictionary, ids, size, white quiet square) and where they sit. `barkid frame`
prints it, `barkid align` reads it, `barkid synth` renders the thesis frame from it: a frame
printed from a `frame-<name>.json` aligns with that same file later.

Geometry in cm from the frame's top-left corner, x along the long side (the trunk axis), y down.
Markers ids 0..3 sit centred in the border at the top-left, top-right, bottom-right and
bottom-left corners, printed upright (the pattern's first row towards -y).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from indexer import MAX_IMAGE_PIXELS  # noqa: F401  (sets the OpenCV decode limit before cv2)

FRAME_FORMAT = "barkid-frame/1"
DICTIONARY = "DICT_4X4_50"  # the only one `barkid align` detects: 4 × 4 cells inside a 1-cell border
MARKER_IDS = (0, 1, 2, 3)
MARKER_CELLS = 6  # cells across a marker, its black border included


@dataclass(frozen=True)
class FrameSpec:
    """One frame. window_cm (width along the trunk, height); border_cm: the wood around the
    window; marker_cm: the black marker square's side (border cells included); quiet_cm: the white
    square the marker is printed on (≥ marker_cm + 2 cells keeps it detectable on dark wood)."""

    name: str
    window_cm: tuple[float, float]
    border_cm: float
    marker_cm: float
    quiet_cm: float
    dictionary: str = DICTIONARY
    marker_ids: tuple[int, ...] = MARKER_IDS

    def __post_init__(self) -> None:
        w, h = self.window_cm
        if not all(math.isfinite(v) and v > 0 for v in (w, h, self.border_cm, self.marker_cm, self.quiet_cm)):
            raise ValueError(f"frame {self.name!r}: every size must be a number of cm > 0")
        if self.dictionary != DICTIONARY or tuple(self.marker_ids) != MARKER_IDS:
            raise ValueError(f"frame {self.name!r}: markers must be {DICTIONARY} ids 0..3, "
                             f"got {self.dictionary} {list(self.marker_ids)}")
        if not self.marker_cm < self.quiet_cm <= self.border_cm:
            raise ValueError(f"frame {self.name!r}: need marker_cm < quiet_cm <= border_cm "
                             f"({self.marker_cm}, {self.quiet_cm}, {self.border_cm})")

    @property
    def size_cm(self) -> tuple[float, float]:
        """Outer size (width, height) of the frame."""
        return self.window_cm[0] + 2 * self.border_cm, self.window_cm[1] + 2 * self.border_cm

    def window_corners_cm(self) -> np.ndarray:
        """The bark window's corners (4, 2): top-left, top-right, bottom-right, bottom-left."""
        b, (w, h) = self.border_cm, self.window_cm
        return np.array([[b, b], [b + w, b], [b + w, b + h], [b, b + h]], np.float64)

    def marker_centres_cm(self) -> np.ndarray:
        """Marker centres (4, 2) for ids 0..3."""
        b, (w, h) = self.border_cm, self.window_cm
        return np.array([[b / 2, b / 2], [b + w + b / 2, b / 2], [b + w + b / 2, b + h + b / 2],
                         [b / 2, b + h + b / 2]])

    def marker_corners_cm(self) -> np.ndarray:
        """Corners (4 markers, 4, 2) of the black squares, in ArUco's order (the pattern's
        top-left, top-right, bottom-right, bottom-left)."""
        offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * self.marker_cm / 2
        return self.marker_centres_cm()[:, None, :] + offsets[None]

    def to_json(self) -> dict:
        return {"format": FRAME_FORMAT, **asdict(self), "window_cm": list(self.window_cm),
                "marker_ids": list(self.marker_ids), "size_cm": list(self.size_cm),
                "marker_centres_cm": self.marker_centres_cm().tolist()}

    @classmethod
    def from_json(cls, data: dict) -> "FrameSpec":
        if not isinstance(data, dict) or data.get("format") != FRAME_FORMAT:
            raise ValueError(f"not a frame definition (expected format {FRAME_FORMAT!r})")
        try:
            return cls(name=str(data["name"]), window_cm=tuple(float(v) for v in data["window_cm"]),
                       border_cm=float(data["border_cm"]), marker_cm=float(data["marker_cm"]),
                       quiet_cm=float(data["quiet_cm"]), dictionary=str(data.get("dictionary", DICTIONARY)),
                       marker_ids=tuple(int(i) for i in data.get("marker_ids", MARKER_IDS)))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"not a usable frame definition ({error})") from None


# The thesis's wooden frame (what `barkid synth` renders and `barkid align` assumes by default):
# a 50.5 × 15 cm window, 8.5 cm of wood, 6 cm markers on 7.2 cm of white fabric; 67.5 × 32 cm.
THESIS_FRAME = FrameSpec("thesis", (50.5, 15.0), 8.5, 6.0, 7.2)
# A frame that prints on one A4 or Letter page (landscape): 25 × 16 cm with a 17 × 8 cm window
# cut out of card, 3 cm markers (0.5 cm cells: about 60 px in a phone photo of the page).
PAGE_FRAME = FrameSpec("page", (17.0, 8.0), 4.0, 3.0, 3.6)
FRAMES = {f.name: f for f in (THESIS_FRAME, PAGE_FRAME)}


def load_frame(name_or_path: str | Path) -> FrameSpec:
    """A frame by name ("thesis", "page") or from a `frame-<name>.json` written by `barkid frame`."""
    if str(name_or_path) in FRAMES:
        return FRAMES[str(name_or_path)]
    path = Path(name_or_path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: cannot read a frame definition ({error}); "
                         f"or name one of {sorted(FRAMES)}") from None
    try:
        return FrameSpec.from_json(data.get("frame", data) if isinstance(data, dict) else data)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def aruco_dictionary(spec: FrameSpec = THESIS_FRAME) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))


@lru_cache(maxsize=8)
def marker_bits(marker_id: int, dictionary: str = DICTIONARY) -> np.ndarray:
    """The 6 × 6 cell pattern (1 = black) of a marker, border included. -> (6, 6) float32."""
    image = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
                                          marker_id, MARKER_CELLS, borderBits=1)
    return (image < 128).astype(np.float32)
