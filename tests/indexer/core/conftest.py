"""Shared fixtures of the core tests."""

from __future__ import annotations

import numpy as np
import pytest

from indexer.core.imageio import read_image
from indexer.pipeline.align import align_photo
from indexer.pipeline.align_conf import AlignConf
from indexer.pipeline.markers import ReferenceFrame
from tests.indexer.pipeline.conftest import manifest_of


@pytest.fixture(scope="module")
def crop(synth_small) -> tuple[np.ndarray, np.ndarray]:
    """An aligned crop (h, w, 3) u8 of a synthetic frame photo and its bark mask (h, w) u8."""
    manifest = manifest_of(synth_small)
    frame = ReferenceFrame.from_manifest(manifest["reference_frame"])
    photo = align_photo(read_image(synth_small / manifest["surfaces"][1]["images"][4]["file"]), frame,
                        frame.inset_quad(frame.margin_for(None)), AlignConf())
    return photo.crop, photo.mask
