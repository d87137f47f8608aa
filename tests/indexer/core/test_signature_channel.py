"""`SignatureConf.channel` and the sift-chroma descriptor: SIFT's preset on the red chromaticity,
with a model id of its own, its channel part of the conf's key (grey confs keep theirs), voting
in RootSIFT's space like SIFT's rows."""

from __future__ import annotations

from dataclasses import asdict, replace

import cv2
import numpy as np
import pytest

from indexer.core.channels import GREY, RED_CHROMATICITY, PhotoWithoutColour
from indexer.core.signatures import SiftChromaBackend, SignatureConf, compute_signature, make_backend, preset
from indexer.store.vote_index import vote_space


def test_the_sift_chroma_preset_is_sift_s_on_the_red_chromaticity():
    assert preset("sift-chroma") == replace(preset("sift"), descriptor="sift-chroma", channel=RED_CHROMATICITY)
    assert preset("sift").channel == GREY == SignatureConf().channel


def test_a_grey_conf_keeps_its_key_and_a_chromaticity_conf_gets_its_own():
    # A conf stored before the field (no "channel") is grey, keyed as then.
    stored = {k: v for k, v in asdict(preset("sift")).items() if k != "channel"}
    assert SignatureConf(**stored) == preset("sift")
    assert SignatureConf(**stored).key() == SignatureConf(**stored, channel=GREY).key()
    chroma = preset("sift-chroma")
    assert chroma.key() != replace(chroma, channel=GREY).key()
    assert SignatureConf(**stored, channel=RED_CHROMATICITY).key() != preset("sift").key()


def test_an_unknown_channel_is_refused():
    with pytest.raises(ValueError, match="unknown channel"):
        SignatureConf(channel="hue")


def test_the_backend_has_its_own_model_id_and_votes_in_rootsift_space():
    backend = make_backend("sift-chroma")
    assert isinstance(backend, SiftChromaBackend) and backend.name == "sift-chroma"
    assert backend.model_id == f"sift-chroma:opencv-{cv2.__version__}" != make_backend("sift").model_id
    assert vote_space(backend.model_id) == vote_space(make_backend("sift").model_id) == "rootsift"
    assert vote_space(make_backend("deepbark").model_id) == "raw"


def test_a_sift_chroma_signature_reads_colour_and_refuses_a_grey_photo(crop):
    image, mask = crop
    ours = compute_signature(image, mask, make_backend("sift-chroma"), preset("sift-chroma"))
    grey = compute_signature(image, mask, make_backend("sift"), preset("sift"))
    assert len(ours) > 100 and ours.descriptors.shape == (len(ours), 128)
    assert ours.descriptor_model.startswith("sift-chroma:")
    assert not np.array_equal(ours.keypoints[:, :2], grey.keypoints[:len(ours), :2])
    with pytest.raises(PhotoWithoutColour):
        compute_signature(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), mask, make_backend("sift-chroma"),
                          preset("sift-chroma"))
