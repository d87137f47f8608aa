"""Helpers of the pipeline tests: the manifest of a synthetic dataset, and a photo with one of its
markers painted over (found with OpenCV directly, independent of `indexer.pipeline.markers`)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


def manifest_of(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def marker_quad(grey: np.ndarray, marker_id: int) -> np.ndarray:
    """Corners (4, 2) of one marker of a grey photo (H, W) u8."""
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = detector.detectMarkers(grey)
    assert ids is not None and marker_id in ids.ravel()
    return corners[list(ids.ravel()).index(marker_id)].reshape(4, 2)


def over_marker(image: np.ndarray, marker_id: int, grow: float, paint) -> np.ndarray:
    """A copy of the photo (H, W, 3) u8 with `paint(values)` applied to the marker's square grown
    by `grow`."""
    quad = marker_quad(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), marker_id)
    centre = quad.mean(0)
    region = np.zeros(image.shape[:2], np.uint8)
    cv2.fillConvexPoly(region, np.round((quad - centre) * grow + centre).astype(np.int32), 255)
    out = image.astype(np.float32)
    out[region > 0] = paint(out[region > 0])
    return np.clip(out, 0, 255).astype(np.uint8)
