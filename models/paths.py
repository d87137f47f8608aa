"""Where experiment data lives, and how records name a path, so that no record names one machine.

Forests, aligned crops, training runs and evaluation caches live under the data root:
``$BARKID_DATA_ROOT``, else ``data/`` in the repository (ignored by git), so that a fresh clone
works as it is. A record meant to be committed (a checkpoint's and an export report's data,
`barkid select`'s selection.json) writes a path under the data root as
``$BARKID_DATA_ROOT/<relative>``, one in the repository relative to it, and any other path
absolute; `resolve_recorded` reads each form back.
"""

from __future__ import annotations

import os
from pathlib import Path

DATA_ROOT_ENV = "BARKID_DATA_ROOT"
DATA_ROOT_TOKEN = f"${DATA_ROOT_ENV}"
REPO_ROOT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The folder of experiment data: $BARKID_DATA_ROOT, else REPO/data."""
    return Path(os.environ.get(DATA_ROOT_ENV) or REPO_ROOT / "data")


def recorded_path(path: str | Path) -> str:
    """`path` as a record writes it: "$BARKID_DATA_ROOT/..." under the data root, repo-relative
    in the repository, else absolute."""
    resolved = Path(path).resolve()
    for root, token in ((data_root().resolve(), DATA_ROOT_TOKEN), (REPO_ROOT, "")):
        if resolved == root or root in resolved.parents:
            relative = resolved.relative_to(root).as_posix()
            return "/".join(part for part in (token, relative) if part and part != ".") or "."
    return str(resolved)


def recorded_text(text: str) -> str:
    """A recorded command line with the data root's absolute prefix written as $BARKID_DATA_ROOT."""
    root = str(data_root().resolve())
    return text.replace(root + "/", DATA_ROOT_TOKEN + "/") if root != "/" else text


def resolve_recorded(text: str) -> Path:
    """The path a record names (any form `recorded_path` writes) on this machine."""
    if text == DATA_ROOT_TOKEN or text.startswith(DATA_ROOT_TOKEN + "/"):
        return data_root() / text[len(DATA_ROOT_TOKEN) + 1:]
    path = Path(text)
    return path if path.is_absolute() else REPO_ROOT / path
