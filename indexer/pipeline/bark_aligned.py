"""Bark-Aligned tuples (thesis §2.6): the same bark point's 64×64 patch in every aligned photo of a
surface, (n, k, 64, 64) for n points and k photos.

SIFT keypoints of every aligned photo (on bark, at least `AlignConf.border_px` from its border),
found by the shared detector `indexer.core.keypoints` at the service's blur (so that the models are
trained on the keypoints they are queried with), are carried to R, thinned greedily by response to
points at least `AlignConf.min_distance` apart, and each point's patch is cut in every photo around
H_i(p) with `indexer.core.patches` (mode "oriented": the photo's own SIFT keypoint there when it
found one — within 2 px, size ratio 0.7–1.4 — else the point's frame carried through H_i; mode
"thesis": axis-aligned 64 px). Points whose patch leaves the bark of any photo are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from indexer.core.keypoints import Keypoints, PreparedImage, detect_keypoints, on_bark, prepare
from indexer.core.patches import (
    PATCH_SIZE,
    PatchConf,
    apply_homography,
    extract_patches,
    patch_sides,
    structure_oriented,
    transfer_keypoints,
)
from indexer.pipeline.align_conf import AlignConf

CUT_CHUNK = 500  # patches per cv2.remap call (its maps must stay under 32767 rows)


def _sample(distance: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """distance (h, w) at the nearest pixel of each point (N, 2); 0 outside the image. -> (N,)."""
    xi, yi = np.round(xy[:, 0]).astype(np.int64), np.round(xy[:, 1]).astype(np.int64)
    h, w = distance.shape
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(xy), np.float32)
    out[inside] = distance[yi[inside], xi[inside]]
    return out


def photo_keypoints(grey: np.ndarray, mask: np.ndarray, conf: AlignConf) -> tuple[PreparedImage, Keypoints]:
    """Every SIFT keypoint on the bark of an aligned crop (h, w) u8 with its mask (h, w) u8, found
    by the shared detector after a blur of conf.detect_sigma at conf.detect_contrast (the crop
    evened out by conf.detect_normalise first, as a query's), with the exact bark-distance map and the mask given to the detector (`indexer.core.keypoints`).
    -> the prepared crop (its `allowed` is the crop's bark-distance map) and the keypoints, in
    the detector's order."""
    prepared = prepare(grey, mask, sigma=conf.detect_sigma, exact_distance=True, normalise=conf.detect_normalise)
    return prepared, detect_keypoints(prepared, contrast_threshold=conf.detect_contrast, detector_mask=True)


def training_keypoints(found: Keypoints, conf: AlignConf) -> Keypoints:
    """The keypoints of a crop that may become training points: conf.border_px inside the bark."""
    return found.take(on_bark(found, conf.border_px))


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
    per_crop = [photo_keypoints(g, m, conf) for g, m in zip(greys, masks)]
    distances = [prepared.allowed for prepared, _ in per_crop]  # the blurred crops are let go
    detections = [keypoints for _, keypoints in per_crop]
    del per_crop
    inner = [training_keypoints(d, conf) for d in detections]
    in_R = [transfer_keypoints(d.keypoints, np.linalg.inv(H)) for d, H in zip(inner, homographies)]
    candidates = np.concatenate(in_R) if k else np.zeros((0, 4), np.float32)
    response = np.concatenate([d.response for d in inner])
    order = np.lexsort((np.arange(len(response)), -response))  # best response first, stable
    kept = greedy_spacing(candidates[:, :2].astype(np.float64), order, conf.min_distance)
    points = candidates[kept]
    # Each point's keypoint in every photo, and whether its patch stays on bark there: the patch,
    # whatever its final orientation, lies in the circle of radius side/√2 (+1 px of rounding
    # and interpolation) around its centre.
    per_photo, stays_on_bark, own = [], np.ones(len(points), bool), np.zeros(len(points), np.int64)
    for i in range(k):
        kp = transfer_keypoints(points, homographies[i])
        if conf.patch_mode == "oriented":
            match = match_detections(kp, detections[i].keypoints, conf.match_radius, conf.size_ratio)
            matched = match >= 0
            kp[matched, 2:] = detections[i].keypoints[match[matched], 2:]
            own += matched
        per_photo.append(kp)
        stays_on_bark &= _sample(distances[i], kp[:, :2]) >= patch_sides(kp, pconf) * np.sqrt(0.5) + 1.0
    patches = np.zeros((int(stays_on_bark.sum()), k, PATCH_SIZE, PATCH_SIZE), np.uint8)
    frames = np.zeros((int(stays_on_bark.sum()), k, 4), np.float32)
    for i in range(k):
        patches[:, i], frames[:, i] = cut_patches(greys[i], per_photo[i][stays_on_bark], pconf)
    stats = {
        "keypoints_detected": int(sum(len(d) for d in detections)),
        "keypoints_inner": int(len(candidates)),
        "points_spaced": int(len(points)),
        "points": int(stays_on_bark.sum()),
        "own_keypoint_fraction": (float(own[stays_on_bark].mean() / k) if conf.patch_mode == "oriented"
                                  and stays_on_bark.any() else None),
    }
    return BarkAligned(patches, points[stays_on_bark].astype(np.float32), frames, stats)


def example_figure(path: Path, surface_id: str, patches: np.ndarray, point: np.ndarray,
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
