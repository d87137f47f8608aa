"""The signature conf stored with a vocabulary: what enrollments and queries of its descriptor
model are computed with, read back as stored, except the detection's pixel budget, which a conf
stored before it existed gets."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import pytest

from indexer.core.channels import GREY, RED_CHROMATICITY
from indexer.core.signatures import DETECT_MAX_PIXELS, preset
from indexer.serving.vocabularies import load_signature_conf, save_signature_conf, signature_conf_key
from indexer.store.database import Store


@pytest.fixture
def store(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 'barkid.sqlite'}", tmp_path / "data")
    yield store
    store.dispose()


def test_a_stored_conf_reads_back_as_it_was_saved(store):
    conf = preset("sift", max_side=1440)
    save_signature_conf(store, "sift", conf)
    assert load_signature_conf(store, "sift") == conf
    assert load_signature_conf(store, "deepbark-v1") is None


def test_a_conf_stored_before_detection_had_a_pixel_budget_gets_the_budget(store):
    older = {k: v for k, v in asdict(preset("sift")).items() if k != "detect_max_pixels"}
    store.set_setting(signature_conf_key("sift"), json.dumps(older, sort_keys=True))
    loaded = load_signature_conf(store, "sift")
    assert loaded == preset("sift") and loaded.detect_max_pixels == DETECT_MAX_PIXELS


def test_a_conf_that_detects_the_whole_frame_keeps_it(store):
    whole = replace(preset("sift"), detect_max_pixels=None)
    save_signature_conf(store, "sift", whole)
    assert load_signature_conf(store, "sift").detect_max_pixels is None


def test_a_chromaticity_conf_reads_back_with_its_channel(store):
    save_signature_conf(store, "sift-chroma:opencv", preset("sift-chroma"))
    loaded = load_signature_conf(store, "sift-chroma:opencv")
    assert loaded == preset("sift-chroma") and loaded.channel == RED_CHROMATICITY


def test_a_conf_stored_before_signatures_had_a_channel_reads_grey(store):
    older = {k: v for k, v in asdict(preset("sift")).items() if k != "channel"}
    store.set_setting(signature_conf_key("sift"), json.dumps(older, sort_keys=True))
    assert load_signature_conf(store, "sift").channel == GREY
