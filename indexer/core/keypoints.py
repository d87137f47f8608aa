"""SIFT keypoints on bark: the one detector of the project.

Query and enrolled photos (`indexer.core.signatures`) and the training points of the Bark-Aligned
tuples (`indexer.pipeline.bark_aligned`) are found by `detect_keypoints` on an image made by
`prepare`: the grey image downsized by φ or to the working size (area interpolation), blurred by
σ, and OpenCV's SIFT at a DoG contrast threshold. The same photo at the same settings therefore gives the same keypoints
(x, y, size, angle) bit for bit on both sides, which is what lets the models be trained on patches
cut around the keypoints a query will have (tests/indexer/core/test_keypoints.py).

A keypoint is kept on bark when the bark-distance map at its pixel (the distance to the nearest
non-bark pixel) is at least ``border + size_margin * size``. Where the two callers choose
differently, because what they have stored depends on it, the choice is a parameter:

- ``exact_distance``: the exact Euclidean distance, reaching past the image edge (training
  points), or OpenCV's 5×5 approximation with the image's outermost pixels counted as non-bark
  (signatures: every stored signature's keypoints were chosen on it);
- ``detector_mask``: whether OpenCV's detector is also given the bark mask, which drops the
  keypoints off bark whatever the border (training points); signatures filter by the distance
  map alone;
- ``max_keypoints``: the γ strongest, in a canonical order (signatures), or None: every keypoint
  in the detector's own order (training points, which `barkid align` thins by response itself).

``max_pixels`` bounds the memory of one detection: OpenCV's SIFT holds 11 float images an octave
at twice the frame (~430 MB at 1600 × 1200), so a frame of more pixels is detected in bands
across its long side (`detection_bands`), each with `BAND_OVERLAP` pixels of its neighbours'
image around it and aligned to `BAND_ALIGN` so that every octave samples the frame's own grid; a
band keeps the keypoints whose centre lies in its own part. 98–100 % of the γ strongest are the
whole frame's bit for bit; the rest are large keypoints whose support crosses a seam
(docs/decisions/working-pixels.md). None (training points) detects the whole frame at once.

``normalise`` (`normalise_illumination`) evens out the light of the downsized grey image before
the blur, for detection only: the DoG runs on the blurred normalised image (`PreparedImage.detection`),
while `small` and `blurred`, which the descriptors read, stay the original image's. "none" (the
default) leaves detection exactly as it always was.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

OPENCV_CONTRAST_THRESHOLD = 0.04  # cv2.SIFT_create's default
# Illumination normalisations of `normalise_illumination` and their parameters (spec "name:p1:p2").
NORMALISATIONS = {"none": (), "clahe": ("clip limit", "tiles"), "divide": ("scale",),
                  "standardise": ("scale",), "log": (), "gradient": ("scale",)}

_LOCAL = threading.local()
# Band detection (`detection_bands`): the image each band sees beyond its own part, and the grid
# its limits fall on (a multiple of the coarse octaves' sampling step), in frame pixels.
BAND_OVERLAP = 256
BAND_ALIGN = 64
MIN_BAND_PIXELS = 1 << 18


def sift(contrast_threshold: float = OPENCV_CONTRAST_THRESHOLD) -> cv2.SIFT:
    """This thread's OpenCV SIFT for a contrast threshold (one per thread: the service describes
    photos concurrently and OpenCV does not promise that one Feature2D object may be used from
    several threads). The threshold only moves detection; `compute` is the same for every one."""
    cache = getattr(_LOCAL, "sift", None)
    if cache is None:
        cache = _LOCAL.sift = {}
    detector = cache.get(contrast_threshold)
    if detector is None:
        detector = cache[contrast_threshold] = cv2.SIFT_create(contrastThreshold=contrast_threshold)
    return detector


def bark_distance(bark: np.ndarray, *, exact: bool) -> np.ndarray:
    """Distance of every pixel to the nearest non-bark pixel, 0 off bark. bark (h, w) u8
    (non-zero = bark) -> (h, w) float32.

    exact: the exact Euclidean distance, the pixels just outside the image counted as non-bark;
    else OpenCV's 5×5 approximation with the image's own outermost pixels counted as non-bark
    (the signatures' map)."""
    if exact:
        padded = cv2.copyMakeBorder(bark, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
        return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    ringed = bark.copy()
    ringed[0, :] = ringed[-1, :] = 0
    ringed[:, 0] = ringed[:, -1] = 0
    return cv2.distanceTransform(ringed, cv2.DIST_L2, 5)


def parse_normalisation(spec: str) -> tuple[str, tuple[float, ...]]:
    """A normalisation spec -> (name, parameters); ValueError for anything else.

    "none"; "clahe:C:T" (OpenCV's CLAHE, clip limit C > 0, T × T tiles); "divide:S" (the image
    over its bark-masked Gaussian mean of σ = S downsized pixels: a lamp's slow falloff cancels);
    "standardise:S" (minus that mean, over the local standard deviation at the same scale);
    "log" (log intensity: a lamp's gain becomes an offset, which the DoG ignores); "gradient:S"
    (the gradient magnitude of the log image smoothed by σ = S: blind to a lamp's gain and to which
    side of a ridge it lights). None of them is a preset's; what each does to repeatability and
    retrieval: docs/eval/detector_repeatability.md."""
    if not isinstance(spec, str):
        raise ValueError(f"normalise must be a string, got {spec!r}")
    name, *raw = spec.split(":")
    if name not in NORMALISATIONS or len(raw) != len(NORMALISATIONS[name]):
        forms = ", ".join(":".join([n, *(p.replace(" ", "_").upper() for p in ps)]) for n, ps in NORMALISATIONS.items())
        raise ValueError(f"unknown normalisation {spec!r}; expected one of {forms}")
    try:
        values = tuple(float(v) for v in raw)
    except ValueError:
        raise ValueError(f"normalisation {spec!r}: parameters must be numbers") from None
    if not all(np.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"normalisation {spec!r}: parameters must be > 0")
    if name == "clahe" and (values[1] != int(values[1]) or values[1] > 64):
        raise ValueError(f"normalisation {spec!r}: tiles must be an integer in 1..64")
    return name, values


def _masked_mean(image: np.ndarray, weight: np.ndarray, scale: float) -> np.ndarray:
    """Gaussian mean of image over the weight (normalised convolution), so that the painted
    surround of a crop does not leak into the bark's mean. (h, w) f32 each -> (h, w) f32."""
    num = cv2.GaussianBlur(image * weight, (0, 0), sigmaX=scale, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(weight, (0, 0), sigmaX=scale, borderType=cv2.BORDER_REFLECT)
    return num / np.maximum(den, 1e-3)


def normalise_illumination(grey: np.ndarray, bark: np.ndarray, spec: str) -> np.ndarray:
    """The grey image with its light evened out by `spec` (`parse_normalisation`). grey (h, w)
    u8; bark (h, w) u8, non-zero = bark -> (h, w) u8, on a fixed scale (not stretched per image),
    so that the contrast threshold means the same in every photo: divide maps the local mean to
    128, standardise maps it to 128 and one local standard deviation to 32 grey levels, gradient
    maps a log-intensity step of 1/320 a pixel to one grey level."""
    name, values = parse_normalisation(spec)
    if name == "none":
        return grey
    if name == "clahe":
        return cv2.createCLAHE(clipLimit=values[0], tileGridSize=(int(values[1]),) * 2).apply(grey)
    if name == "log":
        return np.round(np.log1p(grey.astype(np.float32)) * (255.0 / np.log(256.0))).astype(np.uint8)
    if name == "gradient":
        smooth = cv2.GaussianBlur(np.log1p(grey.astype(np.float32)), (0, 0), sigmaX=values[0])
        gx, gy = (cv2.Sobel(smooth, cv2.CV_32F, dx, 1 - dx, ksize=3) / 8.0 for dx in (1, 0))
        # 320 grey levels per unit of log intensity a pixel: the 99th percentile of bark ≈ 200
        return np.clip(np.round(320.0 * np.sqrt(gx * gx + gy * gy)), 0, 255).astype(np.uint8)
    image = grey.astype(np.float32)
    weight = (bark > 0).astype(np.float32)
    mean = _masked_mean(image, weight, values[0])
    if name == "divide":
        out = 128.0 * image / np.maximum(mean, 1.0)
    else:
        variance = _masked_mean(image * image, weight, values[0]) - mean * mean
        out = 128.0 + 32.0 * (image - mean) / np.maximum(np.sqrt(np.maximum(variance, 0.0)), 2.0)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


@dataclass
class PreparedImage:
    """The detector's input for one photo, in the downsized frame. small, blurred (h, w) u8: the
    image the descriptors read; allowed (h, w) f32: its bark-distance map; scale (sx, sy): input
    pixels per downsized pixel; detection (h, w) u8: the image the DoG runs on, None = blurred
    (no normalisation)."""

    small: np.ndarray
    blurred: np.ndarray
    allowed: np.ndarray
    scale: tuple[float, float]
    detection: np.ndarray | None = None

    @property
    def detector_input(self) -> np.ndarray:
        """The image SIFT's detector runs on: the blurred normalised image, or `blurred`."""
        return self.blurred if self.detection is None else self.detection


# The working frame's pixels are capped at a 4:3 frame of long side `max_side` (1600 × 1200 for the
# signature's 1,600): a squarer photo is brought down a little further than its long side alone
# would, so that SIFT's pyramid (its first octave at twice the frame) costs what a 4:3 photo's does
# (docs/decisions/working-pixels.md). 4:3 and wider photos are unchanged.
WORKING_ASPECT = 4 / 3


def working_factor(width: int, height: int, phi: float = 1.0, max_side: int | None = None) -> float:
    """The downsize factor from a (width, height) photo to the detector's frame: φ, or more where
    the long side would still exceed `max_side` or the frame would hold more pixels than a 4:3
    frame of that long side (None = no limit), so that SIFT's cost and memory stay bounded
    whatever the photo's size and shape."""
    if max_side is None:
        return phi
    max_pixels = max_side * max_side / WORKING_ASPECT
    return max(phi, max(width, height) / max_side, math.sqrt(width * height / max_pixels))


def prepare(grey: np.ndarray, mask: np.ndarray | None, *, phi: float = 1.0, sigma: float = 0.0,
            exact_distance: bool, max_side: int | None = None, normalise: str = "none") -> PreparedImage:
    """Downsize by φ, or further to a long side of `max_side` (`working_factor`; area
    interpolation; a factor of 1 keeps the image), blur by σ (0 = none) and map the distance to
    non-bark. grey (H, W) u8; mask (H, W) or (H, W, 1+) u8, non-zero = bark, or None = all bark
    (downsized with the image and cut at half). normalise: `normalise_illumination`'s spec for
    the detection image ("none": detection reads `blurred`)."""
    parse_normalisation(normalise)
    h, w = grey.shape
    if mask is not None:
        mask = np.asarray(mask)
        if mask.ndim == 3:
            mask = mask[:, :, 0]
        if mask.shape != grey.shape:
            raise ValueError(f"mask shape {mask.shape} differs from the image's {grey.shape}")
    factor = working_factor(w, h, phi, max_side)
    size = (max(1, int(round(w / factor))), max(1, int(round(h / factor))))
    small = grey if size == (w, h) else cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    blurred = cv2.GaussianBlur(small, (0, 0), sigmaX=sigma) if sigma > 0 else small
    if mask is None:
        bark = np.full(small.shape, 255, np.uint8)
    else:
        bark = (mask > 0).astype(np.uint8) * 255
        if size != (w, h):
            bark = cv2.resize(bark, size, interpolation=cv2.INTER_AREA)
            bark = np.where(bark >= 128, 255, 0).astype(np.uint8)
    allowed = bark_distance(bark, exact=exact_distance)
    detection = None
    if normalise != "none":
        even = normalise_illumination(small, bark, normalise)
        detection = cv2.GaussianBlur(even, (0, 0), sigmaX=sigma) if sigma > 0 else even
    return PreparedImage(small, blurred, allowed, (w / size[0], h / size[1]), detection)


@dataclass
class Keypoints:
    """SIFT keypoints of one prepared image. keypoints (N, 4) float32 (x, y, size, angle) in its
    frame; response (N,) float32; border_distance (N,) float32: `allowed` at each one's pixel."""

    keypoints: np.ndarray
    response: np.ndarray
    border_distance: np.ndarray

    def __len__(self) -> int:
        return int(len(self.keypoints))

    def take(self, index: np.ndarray) -> Keypoints:
        """The keypoints at `index` (a boolean mask (N,) or indices), in that order."""
        return Keypoints(self.keypoints[index], self.response[index], self.border_distance[index])


def on_bark(found: Keypoints, border: float, size_margin: float = 0.0) -> np.ndarray:
    """Which keypoints lie at least ``border + size_margin * size`` pixels inside the bark, so that
    their patch or SIFT support stays on bark. -> (N,) bool."""
    needed = border + size_margin * found.keypoints[:, 2].astype(np.float64)
    return found.border_distance >= needed


def check_max_pixels(max_pixels: int | None) -> None:
    """ValueError unless `max_pixels` (a detection's pixel budget) is None or an integer of at least
    MIN_BAND_PIXELS."""
    if max_pixels is not None and (isinstance(max_pixels, bool) or int(max_pixels) != max_pixels
                                   or max_pixels < MIN_BAND_PIXELS):
        raise ValueError(f"detect_max_pixels must be an integer >= {MIN_BAND_PIXELS} or None, got {max_pixels!r}")


def detection_bands(shape: tuple[int, int], max_pixels: int | None) -> tuple[int, list[tuple[int, int, int, int]]]:
    """How a frame of `shape` (h, w) is detected within `max_pixels` per detection: (axis, bands),
    axis 1 = bands of columns (a wide frame), 0 = of rows; each band (lo, hi, own_lo, own_hi): the
    slice it detects and the part whose keypoints it keeps. One band, the whole frame, when it fits
    (or max_pixels is None); else the fewest bands that fit, or that come nearest."""
    h, w = shape
    axis = 1 if w >= h else 0
    length, across = (w, h) if axis == 1 else (h, w)
    whole = [(0, length, 0, length)]
    if max_pixels is None or length * across <= max_pixels:
        return axis, whole
    best, best_extent = whole, length
    for n in range(2, length // BAND_ALIGN + 1):
        cuts = [0, *(int(round(length * i / n / BAND_ALIGN)) * BAND_ALIGN for i in range(1, n)), length]
        if any(b <= a for a, b in zip(cuts, cuts[1:])):
            break
        bands = [(max(0, a - BAND_OVERLAP), min(length, b + BAND_OVERLAP), a, b) for a, b in zip(cuts, cuts[1:])]
        extent = max(hi - lo for lo, hi, _, _ in bands)
        if extent < best_extent:
            best, best_extent = bands, extent
        if extent * across <= max_pixels:
            return axis, bands
    return axis, best


def _sift_rows(image: np.ndarray, mask: np.ndarray | None, contrast_threshold: float,
               max_pixels: int | None) -> np.ndarray:
    """OpenCV's SIFT keypoints of `image` as (N, 5) float64 rows (x, y, size, angle, response) in
    its frame, detected band by band within `max_pixels` (`detection_bands`)."""
    axis, bands = detection_bands(image.shape, max_pixels)
    detector = sift(contrast_threshold)
    parts = []
    for lo, hi, own_lo, own_hi in bands:
        cut = (slice(None), slice(lo, hi)) if axis == 1 else (slice(lo, hi), slice(None))
        part = image if len(bands) == 1 else np.ascontiguousarray(image[cut])
        part_mask = None if mask is None else (mask if len(bands) == 1 else np.ascontiguousarray(mask[cut]))
        # The one per-keypoint step: OpenCV hands back a list of KeyPoint objects.
        rows = np.array([(k.pt[0], k.pt[1], k.size, k.angle, k.response)
                         for k in detector.detect(part, part_mask)], np.float64).reshape(-1, 5)
        if len(bands) > 1:
            position = rows[:, 1 - axis] + lo
            rows[:, 1 - axis] = position
            rows = rows[(position >= own_lo) & (position < own_hi)]
        parts.append(rows)
        del part, part_mask
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def detect_keypoints(prepared: PreparedImage, *, contrast_threshold: float, border: float = 0.0,
                     size_margin: float = 0.0, max_keypoints: int | None = None,
                     detector_mask: bool = False, max_pixels: int | None = None) -> Keypoints:
    """SIFT keypoints of the detection image (`PreparedImage.detector_input`) that lie on bark
    (`on_bark`).

    With max_keypoints, the that many strongest in order of decreasing response, ties broken by
    position, size and angle (deterministic whatever order OpenCV found them in); with None,
    every one in OpenCV's order. detector_mask: OpenCV is also given the bark mask (see the
    module notes). max_pixels: detect in bands above that many pixels (module notes)."""
    mask = (prepared.allowed > 0).astype(np.uint8) if detector_mask else None
    rows = _sift_rows(prepared.detector_input, mask, contrast_threshold, max_pixels)
    if not len(rows):
        empty = np.zeros(0, np.float32)
        return Keypoints(np.zeros((0, 4), np.float32), empty, empty)
    h, w = prepared.allowed.shape
    col = np.clip(np.round(rows[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.round(rows[:, 1]).astype(int), 0, h - 1)
    found = Keypoints(rows[:, :4].astype(np.float32), rows[:, 4].astype(np.float32), prepared.allowed[row, col])
    kept = on_bark(found, border, size_margin)
    rows, found = rows[kept], found.take(kept)
    if max_keypoints is None or len(rows) == 0:
        return found
    rounded = np.round(rows[:, :4], 3)
    order = np.lexsort((rounded[:, 3], rounded[:, 2], rounded[:, 1], rounded[:, 0], -rows[:, 4]))
    return found.take(order[:max_keypoints])


def sift_octave_codes(sizes: np.ndarray, n_octave_layers: int = 3, sigma: float = 1.6) -> np.ndarray:
    """OpenCV's packed `KeyPoint.octave` (octave | layer << 8 | xi << 16) recovered from keypoint
    sizes (N,) -> (N,) int32, so that SIFT describes an (x, y, size, angle) row on the same pyramid
    level its detector found it on (size = 2σ·2^(o + (layer + xi)/L), o ≥ -1 with the upsampled base).
    """
    sizes = np.maximum(np.asarray(sizes, np.float64), 1e-3)
    t = n_octave_layers * np.log2(sizes / (2.0 * sigma))
    octave = np.floor((t - 0.5) / n_octave_layers).astype(np.int64)
    octave = np.maximum(octave, -1)
    rest = t - n_octave_layers * octave
    layer = np.clip(np.round(rest), 1, n_octave_layers).astype(np.int64)
    xi = np.clip(rest - layer, -0.5, 0.5)
    code = (octave & 255) | (layer << 8) | (np.round((xi + 0.5) * 255).astype(np.int64) << 16)
    return code.astype(np.int32)
