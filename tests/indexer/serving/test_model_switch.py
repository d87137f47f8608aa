"""The served model in the settings table: a new model's signatures computed beside the served
ones (resumed, never replacing them), the switch refused without a calibration, the switch and the
rollback each one transaction, and each model's queries decided with that model's calibration."""

from __future__ import annotations

import json
import time

import pytest

from indexer.serving.catalogue_edits import create_surface, create_tree
from indexer.serving.defaults import SURFACE_PHOTOS
from indexer.serving.model_switch import (
    UpgradeConflict,
    UpgradeLeaseLost,
    claim_upgrade,
    keep_served_calibration,
    model_spec,
    renew_upgrade_lease,
    replace_upgrade_record,
    rollback,
    save_upgrade_record,
    served_model,
    stored_upgrade_record,
    switch,
    upgrade_record,
)
from indexer.serving.thresholds import ThresholdLookup, calibration_key, save_threshold
from indexer.store.database import SETTING_THRESHOLD, SETTING_THRESHOLD_INFO, Store, model_index_path
from tests.support.tiny_gallery import bark, identifier_of, rows_by_model

HOLDER, OTHER = "host-a:101:0a0a0a0a", "host-b:202:0b0b0b0b"  # process names (`leases.process_name`)


@pytest.fixture
def store(database_url, tmp_path):
    """A real store on each database engine (SQLite file, PostgreSQL server)."""
    store = Store(database_url, tmp_path)
    yield store
    store.dispose()


def test_reindex_beside_keeps_the_served_rows_and_skips_photos_already_done(store):
    served = identifier_of(store, "sift")
    tree = create_tree(store, "EL-tree-1", species=None, latitude=None, longitude=None, metadata={})
    surface = create_surface(store, tree.id, "EL-tree-1_frame-1")
    for seed in range(3):
        served.enroll_image(surface.id, bark(seed), f"{seed}.png")
    new = identifier_of(store, "rootsift", model_index_path(store.index_path, "rootsift"))
    seen = []
    first = new.reindex(progress=False, beside=True, on_progress=lambda done, total, counts: seen.append((done, total)))
    assert first["recomputed"] == 3 and seen[-1] == (3, 3)
    assert rows_by_model(store) == {served.descriptor_model: 3, new.descriptor_model: 3}
    again = new.reindex(progress=False, beside=True)  # a resumed job: nothing read again
    assert again == {"current": 3, "bow": 0, "recomputed": 0, "missing": 0}
    assert served.ensure_consistent() is not None and served.index.ntotal == new.index.ntotal == 3


def test_the_switch_is_refused_without_a_calibration_of_the_new_model(store):
    with pytest.raises(UpgradeConflict, match="no calibrated model upgrade"):
        switch(store, HOLDER)
    replace_upgrade_record(store, None, {"status": "calibrated", "target": model_spec("rootsift"), "calibration": None,
                                         "lease_owner": HOLDER, "lease_until": time.time() + 30})
    with pytest.raises(UpgradeConflict, match="no calibration"):
        switch(store, HOLDER)
    assert served_model(store) is None and store.get_setting(SETTING_THRESHOLD) is None


def test_the_switch_and_the_rollback_write_model_and_calibration_together(store):
    old = {"threshold": 20.0, "descriptor_model": "sift:x", "gv_alpha": 15}
    save_threshold(store, 20.0, old)
    calibration = {"threshold": 31.0, "descriptor_model": "rootsift:x", "gv_alpha": 15}
    replace_upgrade_record(store, None, {"status": "calibrated", "target": model_spec("rootsift"),
                                         "calibration": calibration, "lease_owner": HOLDER,
                                         "lease_until": time.time() + 30})
    record = switch(store, HOLDER)
    assert record["status"] == "switched" and served_model(store) == model_spec("rootsift")
    assert record["lease_owner"] is None  # the lease given back with the switch
    assert store.get_json_setting(SETTING_THRESHOLD) == 31.0
    assert store.get_json_setting(SETTING_THRESHOLD_INFO) == calibration
    back = rollback(store)
    assert back["status"] == "rolled_back" and served_model(store) is None  # the service's own setting again
    assert store.get_json_setting(SETTING_THRESHOLD) == 20.0 and store.get_json_setting(SETTING_THRESHOLD_INFO) == old
    assert rollback(store)["status"] == "switched" and served_model(store) == model_spec("rootsift")
    assert upgrade_record(store)["previous"]["served_model"] is None


def test_a_query_of_either_model_is_decided_with_its_own_calibration_across_a_switch(store):
    kept = {"descriptor_model": "sift:x", "gv_alpha": 15, "gv_rho": 0.33, "surface_photos": SURFACE_PHOTOS}
    save_threshold(store, 20.0, kept)
    keep_served_calibration(store)
    assert store.get_json_setting(calibration_key("sift:x"))["threshold"] == 20.0
    save_threshold(store, 31.0, kept | {"descriptor_model": "rootsift:x"})  # the new model's, after the switch
    lookup = ThresholdLookup(store)
    common = {"override": None, "gv_alpha": 15, "gv_rho": 0.33}
    assert lookup.settings(descriptor_model="sift:x", **common)[:2] == (20.0, "calibrated")
    assert lookup.settings(descriptor_model="rootsift:x", **common)[:2] == (31.0, "calibrated")
    assert lookup.settings(descriptor_model="other:x", **common).threshold_source == "default"


def test_a_model_index_file_is_its_own_beside_the_served_one(store):
    path = model_index_path(store.index_path, "sift:opencv-5.1.0+deepbark-int8:7176c71359a6")
    assert path.parent == store.index_path.parent and path != store.index_path
    assert path.name.endswith(".bow.faiss") and ":" not in path.name and "+" not in path.name
    assert json.loads(json.dumps(model_spec("sift", "int8", None))) == {"descriptor": "sift", "precision": "int8",
                                                                        "weights_dir": None}


def running_record(owner: str | None, lease_until: float) -> dict:
    return {"status": "reindexing", "target": model_spec("rootsift"), "previous": None, "done": 0,
            "lease_owner": owner, "lease_until": lease_until, "claims": [owner] if owner else []}


def test_the_upgrade_record_is_replaced_only_by_a_writer_that_read_the_stored_one(store):
    assert replace_upgrade_record(store, None, running_record(HOLDER, time.time() + 30)) is not None
    assert replace_upgrade_record(store, None, running_record(OTHER, time.time() + 30)) is None  # a second start
    text, record = stored_upgrade_record(store)
    assert record["lease_owner"] == HOLDER
    assert replace_upgrade_record(store, text, record | {"done": 1}) is not None
    assert replace_upgrade_record(store, text, record | {"done": 2}) is None  # read before the last write
    assert upgrade_record(store)["done"] == 1


def test_an_upgrade_held_by_a_live_process_is_neither_claimed_nor_written_nor_rolled_back_by_another(store):
    replace_upgrade_record(store, None, running_record(HOLDER, time.time() + 30))
    assert claim_upgrade(store, OTHER, 30) is None
    with pytest.raises(UpgradeLeaseLost):
        save_upgrade_record(store, {"done": 5}, OTHER)
    assert not renew_upgrade_lease(store, OTHER, 30)
    with pytest.raises(UpgradeConflict, match=f"reindexing \\(held by {HOLDER}\\)"):
        rollback(store)
    assert save_upgrade_record(store, {"done": 5}, HOLDER)["done"] == 5 and renew_upgrade_lease(store, HOLDER, 30)
    assert upgrade_record(store)["lease_owner"] == HOLDER and served_model(store) is None


def test_an_upgrade_whose_lease_ran_out_or_whose_holder_is_gone_is_taken_over_once(store):
    replace_upgrade_record(store, None, running_record(HOLDER, time.time() - 1))  # its holder stopped renewing
    record, previous = claim_upgrade(store, OTHER, 30)
    assert previous == HOLDER and record["lease_owner"] == OTHER and record["claims"] == [HOLDER, OTHER]
    assert claim_upgrade(store, HOLDER, 30) is None  # the old holder, back, does not take it again
    with pytest.raises(UpgradeLeaseLost):
        save_upgrade_record(store, {"done": 1}, HOLDER)
    third = "host-a:303:0c0c0c0c"
    assert claim_upgrade(store, third, 30, holder_gone=lambda owner: owner == OTHER)[1] == OTHER  # died on this host
    assert upgrade_record(store)["claims"] == [HOLDER, OTHER, third]
