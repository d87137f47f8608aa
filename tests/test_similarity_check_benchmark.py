"""The pure parts of `benchmarks/similarity_check.py`: the score matrices it replays the service's
decision on, and the bounds it reports."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from benchmarks.similarity_check import bounds, score_matrices
from indexer.core.signatures import Signature


def _items(trees: int) -> list:
    """Per tree one surface: a front-lit photo (enrolled) and a side-lit one (query)."""
    return [SimpleNamespace(surface_id=f"T{t}_frame-1", tree_id=f"T{t}", path=Path(f"T{t}_frame-1_{light}_0.jpg"))
            for t in range(trees) for light in ("front", "left")]


def test_side_lit_rows_score_front_lit_columns_and_a_surface_scores_its_own_photo_highest():
    rng = np.random.default_rng(0)
    items = _items(3)
    sigs_a, sigs_b = [], []
    for t in range(3):  # a surface's two photos share descriptors at keypoints 30 px to the right
        xy = rng.uniform(0, 500, (120, 2))
        desc = rng.standard_normal((120, 32)).astype(np.float32)
        for shift in (0.0, 30.0):
            kp = np.column_stack([xy + [shift, 0.0], np.full(120, 4.0), np.zeros(120)]).astype(np.float32)
            noisy = desc + rng.normal(0, 0.05, desc.shape).astype(np.float32)
            sigs_a.append(Signature(kp, noisy, None, "a"))
            sigs_b.append(Signature(kp, -noisy, None, "b"))
    front = np.array(["_front_" in i.path.name for i in items])
    matrices = score_matrices((sigs_a, sigs_b), front, (0.027,), ("sift", "deepbark"))
    assert set(matrices) == {"gv_sum", "check_0.027_sift", "check_0.027_deepbark", "check_0.027_fused"}
    fused = matrices["check_0.027_fused"]
    assert not fused[front].any() and not fused[:, ~front].any()  # only side-lit rows, front-lit columns
    for q in np.where(~front)[0]:
        own = q - 1  # the front-lit photo of the same surface
        assert fused[q, own] == fused[q].max() > 100
    found = bounds(fused, items)
    assert found["genuine_min"] > 100 > found["impostor_max"]
