"""Bark-Id names and photo-folder layout: the rules every reader of surface ids shares."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from indexer.core.imageio import UnsupportedFormat, decode_image
from indexer.core.naming import (
    FAMILIES,
    PHOTO_SUFFIXES,
    is_hidden,
    is_photo,
    mask_path,
    parse_surface_id,
    surface_family,
    surface_name,
    surface_species,
    surface_to_tree_ref,
    tree_name,
)


@pytest.mark.parametrize("surface_id, tree, family", [
    ("EL-tree-5_frame-2", "EL-tree-5", "elm"),
    ("RP-tree-12_frame-1", "RP-tree-12", "redpine"),
    ("el-tree-3_frame-1", "el-tree-3", "elm"),  # the code in either case
    ("EL-tree-5_frame1", "EL-tree-5", "elm"),
    ("oak-7", "oak-7", "oak"),  # another code is its own family
    ("FLAT-tree-1_frame-1", "FLAT-tree-1", "flat"),
    ("birch12_frame-1", "birch12", "unknown"),  # no code at all
])
def test_a_surface_id_gives_its_tree_and_family(surface_id, tree, family):
    assert parse_surface_id(surface_id) == (tree, family)
    assert surface_to_tree_ref(surface_id) == tree and surface_family(surface_id) == family
    assert surface_species(surface_id) == (None if family == "unknown" else family)


def test_bark_id_names_are_made_and_read_back():
    for family in FAMILIES:
        tree = tree_name(family, 4)
        surface = surface_name(tree, 2)
        assert parse_surface_id(surface) == (tree, family)
    assert surface_name(tree_name("elm", 4), 2) == "EL-tree-4_frame-2"
    with pytest.raises(ValueError, match="no Bark-Id code"):
        tree_name("oak", 1)


def test_every_photo_type_is_decoded_or_refused_as_an_unsupported_format():
    """Folders list TIFF and BMP as photos so that such a file fails with a clear 415-style
    message instead of being skipped; HEIC is covered by test_imageio (OpenCV cannot write it)."""
    image = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    refused = {".tif", ".tiff", ".bmp"}
    for suffix in set(PHOTO_SUFFIXES) - {".heic", ".heif"}:
        ok, data = cv2.imencode(suffix, image)
        assert ok, suffix
        if suffix in refused:
            with pytest.raises(UnsupportedFormat, match="JPEG"):
                decode_image(data.tobytes(), name=f"photo{suffix}")
        else:
            assert decode_image(data.tobytes(), name=f"photo{suffix}").shape == image.shape, suffix


def test_photos_masks_and_hidden_names_of_a_folder():
    assert is_photo(Path("s/a.JPG")) and is_photo(Path("s/a.tif"))
    assert not is_photo(Path("s/a_mask.png"))  # a mask is not a photo
    assert not is_photo(Path("s/._a.jpg")) and not is_photo(Path("s/notes.txt"))
    assert mask_path(Path("s/a.jpg")) == Path("s/a_mask.png")
    assert is_hidden("__MACOSX") and is_hidden(".DS_Store") and not is_hidden("EL-tree-1_frame-1")
