"""Bark-Id names and the file layout of photo folders: the one place that says what a surface,
a tree, a family, a photo, a mask and a distractor are called.

A surface id is ``{CODE}-tree-{t}_frame-{f}`` (the Bark-Id dataset uses EL and RP; `barkid
synth` names its surfaces so, with a code per bark family it renders). Every other name is read
by the same two rules, so that the service's tree refs, the evaluation's trees and the
alignment's splits never disagree:

- the tree is the part before the first ``_frame`` (``EL-tree-5_frame-2`` -> ``EL-tree-5``), or
  the whole name when it has none (``oak-7`` -> ``oak-7``);
- the family is read from the tree's code, the part before its first ``-``, by `FAMILY_CODES`
  (either case): EL = ``elm``, RP = ``redpine`` (Bark-Id's two), LT = ``lenticel``, BI =
  ``birch``, BK = ``blocky`` (synthetic only); any other code is its own family, lower-cased
  (``oak-7`` -> ``oak``), and a tree without ``-`` is of family ``unknown`` (no species).

A photo folder holds photos (`PHOTO_SUFFIXES`), each with an optional bark mask
``<stem>_mask.png`` (255 = bark); ``distractors/`` holds photos of no surface; names starting
with ``.`` or ``__`` (.DS_Store, .git, __MACOSX) are never photos, surfaces or distractors.
"""

from __future__ import annotations

from pathlib import Path

# Two capital letters per bark family. EL and RP are Bark-Id's (elm, red pine); the others are
# families only `barkid synth` renders: smooth bark with lenticels (beech, cherry), peeling papery
# strips (birch), deep blocky ridges (oak, hickory).
FAMILY_CODES = {"EL": "elm", "RP": "redpine", "LT": "lenticel", "BI": "birch", "BK": "blocky"}
FAMILIES = tuple(FAMILY_CODES.values())
UNKNOWN_FAMILY = "unknown"
# The photo types `indexer.core.imageio.decode_image` accepts (JPEG, PNG, WebP, HEIC/HEIF), and
# TIFF and BMP, which it refuses with a clear UnsupportedFormat rather than being left out unseen.
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".heic", ".heif", ".tif", ".tiff", ".bmp")
MASK_SUFFIX = "_mask"
DISTRACTOR_DIR = "distractors"
HIDDEN_PREFIXES = (".", "__")
_FRAME_MARK = "_frame"


def tree_name(family: str, number: int) -> str:
    """The Bark-Id tree id of a known family: ("elm", 3) -> ``EL-tree-3``."""
    codes = {name: code for code, name in FAMILY_CODES.items()}
    if family not in codes:
        raise ValueError(f"no Bark-Id code for family {family!r}; known: {', '.join(FAMILIES)}")
    return f"{codes[family]}-tree-{number}"


def surface_name(tree_id: str, frame: int) -> str:
    """The Bark-Id surface id of a tree's frame: ("EL-tree-3", 1) -> ``EL-tree-3_frame-1``."""
    return f"{tree_id}{_FRAME_MARK}-{frame}"


def surface_to_tree_ref(surface_id: str) -> str:
    """The tree (the service's tree ref) a surface id belongs to: the part before ``_frame``."""
    return surface_id.split(_FRAME_MARK, 1)[0]


def surface_family(surface_id: str) -> str:
    """The family a surface id names by its tree's code (`FAMILY_CODES`: EL -> elm, RP -> redpine,
    ...), another code lower-cased, no code (no ``-`` in the tree) -> ``unknown``."""
    code, dash, _ = surface_to_tree_ref(surface_id).partition("-")
    if not dash:
        return UNKNOWN_FAMILY
    return FAMILY_CODES.get(code.upper(), code.lower())


def surface_species(surface_id: str) -> str | None:
    """The species stored for a surface's tree: its family, or None when the name has none."""
    family = surface_family(surface_id)
    return None if family == UNKNOWN_FAMILY else family


def parse_surface_id(surface_id: str) -> tuple[str, str]:
    """surface id -> (tree id, family)."""
    return surface_to_tree_ref(surface_id), surface_family(surface_id)


def is_hidden(name: str) -> bool:
    """Whether a file or folder name is left out of every listing (.DS_Store, .git, __MACOSX)."""
    return name.startswith(HIDDEN_PREFIXES)


def is_photo(path: Path) -> bool:
    """Whether a file name is a photo of a folder listing: a photo type, not a mask, not hidden."""
    return (path.suffix.lower() in PHOTO_SUFFIXES and not path.stem.endswith(MASK_SUFFIX)
            and not is_hidden(path.name))


def mask_path(photo: Path) -> Path:
    """Where the bark mask of a photo lies (``<stem>_mask.png`` beside it), whether or not it exists."""
    return photo.with_name(f"{photo.stem}{MASK_SUFFIX}.png")
