"""`barkid index reindex --background` and `barkid index rollback` on a real SQLite store: the new
model's rows beside the served ones, calibrated, switched to, and back."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.core.signatures import SIGNATURE_PRESETS, make_backend
from indexer.core.vocabulary import train_vocabulary
from indexer.pipeline.index import cli
from indexer.pipeline.upgrade import start_upgrade
from indexer.serving.backends import choose_descriptor
from indexer.serving.catalogue_edits import create_surface, create_tree
from indexer.serving.model_switch import UpgradeConflict, model_spec, served_model, upgrade_record
from indexer.serving.vocabularies import save_vocabulary
from indexer.store.database import Store
from tests.support.tiny_gallery import bark, identifier_of, rows_by_model


@pytest.fixture
def served(tmp_path):
    """Four photos enrolled under SIFT, a RootSIFT vocabulary stored beside, calibration folders."""
    store = Store(f"sqlite:///{tmp_path / 'barkid.sqlite'}", tmp_path)
    identifier = identifier_of(store, "sift")
    tree = create_tree(store, "EL-tree-1", species=None, latitude=None, longitude=None, metadata={})
    surface = create_surface(store, tree.id, "EL-tree-1_frame-1")
    for folder in ("positives", "negatives"):
        (tmp_path / folder).mkdir()
    for seed in range(4):
        identifier.enroll_image(surface.id, bark(seed), f"{seed}.png")
    for seed in range(2):
        (tmp_path / "positives" / f"{seed}.png").write_bytes(bark(seed))
        (tmp_path / "negatives" / f"{seed + 10}.png").write_bytes(bark(seed + 10))
    backend = make_backend("rootsift")
    rng = np.random.default_rng(1)
    save_vocabulary(store, train_vocabulary([rng.random((400, 128)).astype(np.float32)], k=8,
                                            descriptor_model=backend.model_id),
                    signature_conf=SIGNATURE_PRESETS["rootsift"])
    yield store, identifier
    store.dispose()


def test_the_cli_upgrades_beside_the_served_model_then_rolls_back(served, tmp_path, capsys):
    store, identifier = served
    common = ["--database-url", store.url, "--data-dir", str(tmp_path), "--descriptor", "sift", "--no-progress"]
    assert cli(["reindex", "--background", *common]) == 1  # nothing recorded to carry on
    assert "no model upgrade" in capsys.readouterr().err
    assert cli(["reindex", "--background", "--to", "rootsift", "--positives", str(tmp_path / "positives"),
                "--negatives", str(tmp_path / "negatives"), *common]) == 0
    record = upgrade_record(store)
    assert record["status"] == "switched" and record["counts"]["recomputed"] == 4
    assert record["calibration"]["positives"] == 2 and record["calibration"]["negatives"] == 2
    assert served_model(store) == model_spec("rootsift")
    assert rows_by_model(store) == {identifier.descriptor_model: 4, make_backend("rootsift").model_id: 4}
    assert cli(["rollback", *common]) == 0
    assert served_model(store) is None and upgrade_record(store)["status"] == "rolled_back"
    assert cli(["rollback", *common]) == 0 and served_model(store) == model_spec("rootsift")  # forward again


def test_an_upgrade_to_the_served_model_under_another_name_is_refused_before_it_starts(served, tmp_path):
    store, _ = served
    folders = {"positives": [tmp_path / "positives"], "negatives": [tmp_path / "negatives"]}
    with pytest.raises(UpgradeConflict, match="the model served now"):
        start_upgrade(store, model_spec(choose_descriptor("auto").descriptor), model_spec("auto"), owner="host:1:0",
                      **folders)
    with pytest.raises(UpgradeConflict, match="the model served now"):
        start_upgrade(store, model_spec("sift", "fp32"), model_spec("sift"), owner="host:1:0", **folders)  # SIFT has no precision
    assert upgrade_record(store) is None  # nothing recorded
