"""`benchmarks/fusion_cost.py` on a small fused database: both identifiers answer every query, the
fusion's stages are timed beside SIFT's, and a database without the companion's rows is refused."""

from __future__ import annotations

import pytest

from benchmarks.fusion_cost import STAGES, measure
from indexer.core.imageio import read_image, read_mask
from indexer.core.signatures import compute_signature
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.demo import demo_signature_conf
from indexer.pipeline.photos import crop_synth_dataset, discover_photos
from indexer.serving.backends import resolve_descriptors
from indexer.serving.catalogue_edits import get_or_create_surface, get_or_create_tree
from indexer.serving.identifier import Identifier
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store, default_database_url

SURFACE = "RP-tree-1_frame-1"


def fused_data_dir(synth_small, root, *, with_companion: bool):
    items = [i for i in discover_photos(crop_synth_dataset(synth_small, root / "crops", progress=False),
                                        progress=False) if i.surface_label == SURFACE]
    data_dir = root / "data"
    store = Store(default_database_url(data_dir), data_dir)
    try:
        served = resolve_descriptors("sift+deepbark")
        conf = demo_signature_conf("sift")
        loaded = [(i, read_image(i.path), read_mask(i.mask_path)) for i in items[:4]]
        descriptors = [compute_signature(image, mask, served.backend, conf).descriptors for _, image, mask in loaded]
        save_vocabulary(store, train_vocabulary(descriptors, k=16, seed=0, descriptor_model=served.backend.model_id),
                        signature_conf=conf)
        identifier = Identifier.open(store, backend=served.backend,
                                     companion=served.companion if with_companion else None)
        with store.session() as session:
            surface = get_or_create_surface(session, get_or_create_tree(session, "RP-tree-1"), SURFACE).id
        for item, image, mask in loaded:
            identifier.enroll_image(surface, item.path.read_bytes(), item.path.name, image=image, mask=mask)
    finally:
        store.dispose()
    return data_dir, [i.path for i in items[4:5]]


def test_both_identifiers_are_timed_per_stage_on_one_database(synth_small, tmp_path):
    data_dir, photos = fused_data_dir(synth_small, tmp_path, with_companion=True)
    result = measure(data_dir, photos, 1, None, "deepbark")
    for name in ("sift", "fusion"):
        assert set(result[name]) == set(STAGES)
        assert result[name]["total"]["p50_ms"] > 0
    assert result["same_first_tree"] == "1/1" and result["candidates_searched"] == 4
    assert result["ratio_p50"] == pytest.approx(result["fusion"]["total"]["p50_ms"] / result["sift"]["total"]["p50_ms"])
    assert result["companion_model"].startswith("deepbark-int8:")


def test_a_database_without_the_companion_s_rows_is_refused(synth_small, tmp_path):
    data_dir, photos = fused_data_dir(synth_small, tmp_path, with_companion=False)
    with pytest.raises(SystemExit, match="not a fused database"):
        measure(data_dir, photos, 1, None, "deepbark")
