"""What `barkid align` tells the photographer: per photo the checks (reprojection error of the
markers' corners, sharpness, glare, scale), the problems found with what to retake, a thumbnail
with the detected markers and the crop drawn in, and OUT/contact_sheet.html, every photo at a
glance with the failures first.

The checks are measured on the photo itself, where its markers are (or, when they were not found,
where the found ones put them):
- reprojection: the markers' 16 corners against R's through the homography of their 4 centres,
  RMS in photo pixels and in mm on the frame (by the markers' size in the photo, so that one
  threshold holds at any resolution) — a bent frame, a misread corner or a badly printed sheet
  shows here;
- sharpness: the 99th percentile of |Laplacian| over the marker squares, per unit of their
  contrast (1.0 = a step edge; a Gaussian blur of σ pixels gives about 0.4 / σ²);
- glare: the share of saturated pixels (≥ 250) over the marker squares;
- scale: the marker's side in photo pixels (6 cells; ArUco needs about 3 pixels a cell) and the
  bark's resolution against R's.
"""

from __future__ import annotations

import html
import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from indexer.core.frame import MARKER_IDS
from indexer.core.imageio import write_jpeg
from indexer.core.patches import apply_homography
from indexer.pipeline.markers import MarkerResult, ReferenceFrame

SHEET = "contact_sheet.html"
THUMB_SIDE = 360
MIN_SHARPNESS = 0.05  # below: markers and bark blurred by σ ≳ 2 px more than a sharp phone photo
MAX_GLARE = 0.05  # above: a marker washed out
MIN_MARKER_PX = 24.0  # below: 4 px a cell or less, detection becomes unreliable
MAX_REPROJECTION_MM = 1.0  # rendered photos of a flat printed frame: 0.2–0.35 mm (benchmarks/printed_frame.py)
MIN_SCALE = 0.75  # the bark's px/cm in the photo against R's: below, the crops are upsampled
RETAKE = {
    "markers-missing": "keep all four markers in the photo, uncovered",
    "out-of-view": "step back or re-centre: the whole frame must be in the photo",
    "blur": "hold still, tap to focus on the frame, more light",
    "glare": "turn away from the sun or lamp, no flash; tilt the phone a little",
    "scale": "come closer: the frame should fill most of the photo",
    "reprojection": "lay the frame flat on the bark; reprint if the ruler was off",
    "layout": "check the frame's markers: a marker glued the wrong way or a second frame in view",
    "unreadable": "the file is not a photo or is truncated: copy it again from the phone",
}


def _marker_squares(frame: ReferenceFrame, H: np.ndarray) -> np.ndarray:
    """The black squares' corners (4, 4, 2) in the photo through H (R -> photo)."""
    return apply_homography(frame.marker_corners().reshape(-1, 2), H).astype(np.float64).reshape(4, 4, 2)


def predicted_homography(frame: ReferenceFrame, markers: MarkerResult) -> np.ndarray | None:
    """R -> photo from the markers found: a homography from 4, an affine map from 3, a similarity
    from 2 (so that the missing ones' places are known), None from fewer."""
    found = [i for i in MARKER_IDS if i in markers.centres]
    src = np.array([frame.marker_centres[i] for i in found], np.float32)
    dst = np.array([markers.centres[i] for i in found], np.float32)
    if len(found) == 4:
        return cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    if len(found) == 3:
        return np.vstack([cv2.getAffineTransform(src, dst), [0, 0, 1]]).astype(np.float64)
    if len(found) == 2:
        similarity, _ = cv2.estimateAffinePartial2D(src, dst)
        return None if similarity is None else np.vstack([similarity, [0, 0, 1]]).astype(np.float64)
    return None


def reprojection_px(frame: ReferenceFrame, markers: MarkerResult, H: np.ndarray) -> float | None:
    """RMS distance (photo pixels) of the detected marker corners from R's corners through H; each
    detected corner is matched to the nearest projected one (a mirrored layout turns the order)."""
    if len(markers.corners) < 4:
        return None
    projected = _marker_squares(frame, H)
    d2 = [np.min(((projected[i][:, None] - markers.corners[i][None]) ** 2).sum(-1), axis=0) for i in MARKER_IDS]
    return float(np.sqrt(np.mean(np.concatenate(d2))))


def _region_stats(grey: np.ndarray, square: np.ndarray) -> tuple[float, float, bool]:
    """(sharpness, glare share, inside the photo) of one marker square (4, 2) in the photo."""
    h, w = grey.shape
    inside = bool((square[:, 0] >= 0).all() and (square[:, 0] < w).all() and (square[:, 1] >= 0).all()
                  and (square[:, 1] < h).all())
    centre = square.mean(0)
    grown = (square - centre) * 1.15 + centre
    x0, y0 = np.clip(np.floor(grown.min(0)).astype(int), 0, [w, h])
    x1, y1 = np.clip(np.ceil(grown.max(0)).astype(int) + 1, 0, [w, h])
    if x1 - x0 < 4 or y1 - y0 < 4:
        return 0.0, 0.0, False
    patch = grey[y0:y1, x0:x1]
    contrast = float(np.percentile(patch, 99) - np.percentile(patch, 1))
    lap = np.abs(cv2.Laplacian(patch.astype(np.float32), cv2.CV_32F, ksize=1))
    sharp = float(np.percentile(lap, 99)) / max(contrast, 1.0)
    return sharp, float(np.mean(patch >= 250)), inside


def inspect_photo(grey: np.ndarray, frame: ReferenceFrame, markers: MarkerResult | None,
                  crop_px_per_cm: float | None, aligned: bool) -> dict:
    """The checks of one photo (grey (H, W) u8) and its problems, each with what to retake.
    markers: what detection found (None: the photo could not be read)."""
    checks: dict = {"reprojection_px": None, "reprojection_mm": None, "sharpness": None, "glare": None, "marker_side_px": None,
                    "scale": None, "problems": []}
    if markers is None:
        checks["problems"].append(problem("unreadable", "the file could not be decoded"))
        return checks
    H = predicted_homography(frame, markers)
    if markers.corners:
        sides = [np.linalg.norm(np.roll(q, 1, 0) - q, axis=1).mean() for q in markers.corners.values()]
        checks["marker_side_px"] = round(float(np.median(sides)), 1)
    if H is not None:
        stats = [_region_stats(grey, square) for square in _marker_squares(frame, H)]
        checks["sharpness"] = round(float(min(s[0] for s, i in zip(stats, MARKER_IDS) if i in markers.centres)), 3)
        checks["glare"] = round(float(max(s[1] for s in stats)), 3)
        if len(markers.centres) == 4:
            error = reprojection_px(frame, markers, H)
            if error is not None and checks["marker_side_px"]:
                checks["reprojection_px"] = round(error, 2)
                checks["reprojection_mm"] = round(error / checks["marker_side_px"] * frame.marker_cm * 10, 3)
    elif markers.corners:
        stats = [_region_stats(grey, q) for q in markers.corners.values()]
        checks["sharpness"] = round(float(min(s[0] for s in stats)), 3)
        checks["glare"] = round(float(np.mean(grey >= 250)), 3)
    else:
        stats = [_region_stats(grey, np.array([[0, 0], [grey.shape[1] - 1, 0], [grey.shape[1] - 1, grey.shape[0] - 1],
                                               [0, grey.shape[0] - 1]], np.float64))]
        checks["sharpness"], checks["glare"] = round(stats[0][0], 3), round(float(np.mean(grey >= 250)), 3)
    if crop_px_per_cm:
        checks["scale"] = round(crop_px_per_cm / frame.px_per_cm, 3)
    checks["problems"] = _problems(checks, markers, H, stats, aligned)
    return checks


def problem(kind: str, detail: str) -> dict:
    return {"kind": kind, "detail": detail, "retake": RETAKE[kind]}


def _problems(checks: dict, markers: MarkerResult, H: np.ndarray | None, stats: list, aligned: bool) -> list[dict]:
    """The problems the checks show, the likeliest cause of missing markers first."""
    problems = []
    missing = markers.missing
    if missing and H is not None:
        out = [i for i in missing if not stats[i][2]]
        if out:
            problems.append(problem("out-of-view", f"marker(s) {', '.join(map(str, out))} outside the photo"))
        glared = [i for i in missing if stats[i][1] > MAX_GLARE]
        if glared:
            problems.append(problem("glare", f"marker(s) {', '.join(map(str, glared))} washed out "
                                     f"({max(stats[i][1] for i in glared):.0%} saturated)"))
    if checks["glare"] is not None and checks["glare"] > MAX_GLARE and not any(p["kind"] == "glare" for p in problems):
        problems.append(problem("glare", f"{checks['glare']:.0%} of the marker area saturated"))
    if checks["sharpness"] is not None and checks["sharpness"] < MIN_SHARPNESS:
        problems.append(problem("blur", f"sharpness {checks['sharpness']:.2f} (needs ≥ {MIN_SHARPNESS:g})"))
    side = checks["marker_side_px"]
    if side is not None and side < MIN_MARKER_PX:
        problems.append(problem("scale", f"markers only {side:.0f} px wide (needs ≥ {MIN_MARKER_PX:g})"))
    if checks["scale"] is not None and checks["scale"] < MIN_SCALE:
        problems.append(problem("scale", f"bark at {checks['scale']:.2f} × the alignment's resolution "
                                 f"(needs ≥ {MIN_SCALE:g})"))
    error = checks["reprojection_mm"]
    if error is not None and error > MAX_REPROJECTION_MM:
        problems.append(problem("reprojection", f"marker corners {error:.1f} mm ({checks['reprojection_px']:.1f} px) "
                                f"off the frame's geometry (at most {MAX_REPROJECTION_MM:g} mm)"))
    if missing:
        problems.append(problem("markers-missing", f"marker(s) {', '.join(map(str, missing))} not found"))
    elif not aligned and not problems:
        problems.append(problem("layout", "the four markers do not make the frame"))
    return problems


def write_thumbnails(folder: Path, stem: str, image: np.ndarray, frame: ReferenceFrame, markers: MarkerResult | None,
                     quad_R: np.ndarray, crop: np.ndarray | None) -> dict:
    """<stem>.jpg: the photo with the detected markers (green), the missing ones' predicted places
    (red) and the crop (blue); <stem>_crop.jpg: the crop. -> the file names written."""
    scale = THUMB_SIDE / max(image.shape[:2])
    thumb = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    to_thumb = lambda pts: np.round((np.asarray(pts, np.float64) + 0.5) * scale - 0.5).astype(np.int32)  # noqa: E731
    names = {"photo": f"{stem}.jpg"}
    if markers is not None:
        for marker_id, quad in markers.corners.items():
            cv2.polylines(thumb, [to_thumb(quad)], True, (0, 200, 0), 2)
            cv2.putText(thumb, str(marker_id), tuple(int(v) for v in to_thumb(quad.mean(0))), cv2.FONT_HERSHEY_SIMPLEX,
                        0.6, (0, 200, 0), 2)
        H = predicted_homography(frame, markers)
        if H is not None:
            squares = _marker_squares(frame, H)
            for marker_id in markers.missing:
                cv2.polylines(thumb, [to_thumb(squares[marker_id])], True, (0, 0, 230), 2)
            cv2.polylines(thumb, [to_thumb(apply_homography(quad_R, H))], True, (230, 120, 0), 2)
    folder.mkdir(parents=True, exist_ok=True)
    write_jpeg(folder / names["photo"], thumb, 85)
    if crop is not None:
        small = THUMB_SIDE / max(crop.shape[:2])
        write_jpeg(folder / f"{stem}_crop.jpg", cv2.resize(crop, None, fx=small, fy=small,
                                                           interpolation=cv2.INTER_AREA), 85)
        names["crop"] = f"{stem}_crop.jpg"
    return names


def _card(entry: dict) -> str:
    checks = entry.get("checks") or {}
    thumbs = entry.get("thumbnails") or {}
    folder = f"contact/{entry['surface_id']}/"
    images = "".join(f'<img src="{html.escape(folder + thumbs[k])}" alt="{k}">' for k in ("photo", "crop") if k in thumbs)
    figures = [f"{name} {checks[key]:{fmt}}" for key, name, fmt in (
        ("reprojection_px", "reprojection px", ".2f"), ("reprojection_mm", "mm", ".2f"), ("sharpness", "sharpness", ".2f"), ("glare", "glare", ".1%"),
        ("marker_side_px", "marker px", ".0f"), ("scale", "scale", ".2f")) if checks.get(key) is not None]
    problems = "".join(f"<li><b>{html.escape(p['kind'])}</b>: {html.escape(p['detail'])} — retake: "
                       f"{html.escape(p['retake'])}</li>" for p in checks.get("problems", []))
    state = "failed" if entry["status"] != "ok" else "check" if checks.get("problems") else "ok"
    reason = f"<p>{html.escape(entry['reason'])}</p>" if entry.get("reason") else ""
    return (f'<div class="card {state}"><h3>{html.escape(entry["file"])} — {state}</h3>{images}'
            f'<p>{html.escape(" · ".join(figures))}</p>{reason}<ul>{problems}</ul></div>')


def write_contact_sheet(out: Path) -> Path:
    """OUT/contact_sheet.html from OUT/alignment.json: the failures, then the photos with
    problems, then the rest, each with its thumbnails, figures and what to retake."""
    alignment = json.loads((Path(out) / "alignment.json").read_text())
    photos = alignment["photos"]
    rank = lambda e: (e["status"] == "ok", not (e.get("checks") or {}).get("problems"), e["file"])  # noqa: E731
    kinds = Counter(p["kind"] for e in photos for p in (e.get("checks") or {}).get("problems", []))
    s = alignment["summary"]
    head = (f"<h1>barkid align: {s['photos_ok']}/{s['photos']} photos aligned</h1>"
            f"<p>frame {html.escape(str(alignment['reference_frame'].get('name')))}; problems: "
            f"{html.escape(', '.join(f'{k} {n}' for k, n in kinds.most_common()) or 'none')}. Green: markers found; "
            "red: where a missing marker should be; blue: the bark crop.</p>")
    style = ("body{font-family:sans-serif;margin:1em}.card{display:inline-block;vertical-align:top;width:760px;"
             "margin:4px;padding:6px;border:3px solid #8c8}.card.failed{border-color:#d44}.card.check{border-color:#e90}"
             "img{max-height:270px;margin-right:4px}h3{font-size:13px;margin:2px}p,li{font-size:12px;margin:2px}")
    body = "".join(_card(e) for e in sorted(photos, key=rank))
    target = Path(out) / SHEET
    target.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>barkid align</title>"
                      f"<style>{style}</style></head><body>{head}{body}</body></html>\n")
    return target
