"""Data rendered by a held-out generator must not train, build a vocabulary or calibrate.

`barkid synth --generator cellular` marks its forest's manifest `"held_out": true`; `barkid align`
carries the mark into its `alignment.json` (`source`). A step that learns or chooses something
from photos asks `held_out_generator(path)` first and refuses such data unless told
explicitly (`--allow-held-out`), so that the held-out generator stays a test that no choice saw.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

# How far above a given path a manifest.json or alignment.json is looked for: a forest or aligned
# folder itself, its CropDataset, a surface folder in it, a photo there.
_LEVELS = 4


def _mark(document: Path) -> str | None:
    """The held-out generator a manifest.json / alignment.json names, or None."""
    stat = document.stat()
    mark, forest = _read_mark(str(document), stat.st_mtime_ns, stat.st_size)
    if forest is not None:  # an alignment.json older than its `source`: its forest's manifest says
        manifest = Path(forest) / "manifest.json"
        return _mark(manifest) if manifest.is_file() else None
    return mark


@lru_cache(maxsize=64)
def _read_mark(name: str, mtime_ns: int, size: int) -> tuple[str | None, str | None]:
    """What one version of a file says (a large manifest is read once for many photos in it):
    (the held-out generator or None, the forest to ask instead or None)."""
    try:
        data = json.loads(Path(name).read_text())
    except (OSError, ValueError):
        return None, None
    if not isinstance(data, dict):
        return None, None
    source = data.get("source") if isinstance(data.get("source"), dict) else data
    if source.get("held_out"):
        return str(source.get("generator") or "held-out"), None
    if Path(name).name == "alignment.json" and isinstance(data.get("input"), str) and "source" not in data:
        return None, data["input"]
    return None, None


def held_out_generator(path: str | Path) -> str | None:
    """The name of the held-out generator that rendered the data at `path` (a forest, an aligned
    folder, a folder or photo inside one), or None when nothing says so."""
    here = Path(path).absolute()
    for folder in [here, *here.parents][:_LEVELS + 1]:
        for name in ("alignment.json", "manifest.json"):
            if (folder / name).is_file():
                mark = _mark(folder / name)
                if mark is not None:
                    return mark
    return None


def refuse_held_out(paths: list[Path], step: str, allowed: bool) -> None:
    """ValueError naming the first of `paths` rendered by a held-out generator, unless `allowed`."""
    if allowed:
        return
    for path in paths:
        name = held_out_generator(path)
        if name is not None:
            raise ValueError(f"{path} was rendered by the held-out generator {name!r}, which no {step} may see; "
                             "pass --allow-held-out to use it anyway")
