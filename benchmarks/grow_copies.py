"""A service data dir grown to N photos with copies of its enrolled photos' signature rows: a
gallery for cost figures (index sizes, catch-up, search time), **never for accuracy**.

Every copy is a new tree, surface and image holding the rows of one enrolled photo (its
signature of every model, the companion's too, and its BoW row), so the indexes hold real
descriptors in real proportions; but each descriptor then has exact twins in the other copies,
which breaks LNBNN's neighbour statistics (the K + 1-th neighbour is a twin), so no right-tree or
recall figure may be read from such a gallery.

    grow(store, target, chunk=1000) -> photos
    build_indexes(store, descriptor_model, vocabulary_version, k) -> timings

Then both indexes are built once from the database and saved beside it as the service builds
them (`bow_index.rebuild_from_database`, `vote_index.rebuild_from_database`), so that a process
loads files; an index already saved at the database's generation is kept.

Rows are copied inside the database by ``INSERT … SELECT`` (SQLAlchemy Core `insert().from_select`
on the ORM's tables; no blob passes through Python), `chunk` source photos a transaction, each
committed with its generation bump logging the photos it added, as enrollment commits. Copy c of
a source photo s gets ids shifted by a fixed offset per copy (image, tree and surface ids from
s's image id, signature ids from its signature ids), so a rerun finds which chunks are committed
and continues with the next: the plan is kept in `<data>/grow-copies.json`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from sqlalchemy import String, cast, func, insert, literal, select
from tqdm import tqdm

from indexer.core.files import write_durable
from indexer.store import bow_index, vote_index
from indexer.store.database import Store
from indexer.store.schema import ImageRecord, SignatureBow, SignatureRecord, Surface, Tree

PLAN = "grow-copies.json"
PREFIX = "COPY"  # trees `COPY-<copy>-<source image id>`, their one surface `<tree>_frame-1`


def _max_id(session, column) -> int:
    return int(session.scalar(select(func.max(column))) or 0)


def plan(store: Store, path: Path) -> dict:
    """The source photos and the id offsets, fixed at the first run and read back afterwards."""
    if path.exists():
        return json.loads(path.read_text())
    with store.sessionmaker() as session:
        sources = [int(i) for i in session.scalars(select(ImageRecord.id).order_by(ImageRecord.id))]
        found = {"images": _max_id(session, ImageRecord.id), "trees": _max_id(session, Tree.id),
                 "surfaces": _max_id(session, Surface.id), "signatures": _max_id(session, SignatureRecord.id)}
    result = {"format": "barkid-grow-copies/1", "purpose": "cost figures only, never accuracy",
              "sources": sources, "max_ids": found}
    write_durable(path, json.dumps(result).encode())
    return result


def _copy_chunk(session, copy: int, first: int, last: int, offsets: dict[str, int]) -> list[int]:
    """Copy `copy` of the source photos with image ids first..last (one transaction); the new ids."""
    image, surface, tree, signature, bow = (ImageRecord.__table__, Surface.__table__, Tree.__table__,
                                            SignatureRecord.__table__, SignatureBow.__table__)
    in_range = image.c.id.between(first, last)
    ref = literal(f"{PREFIX}-{copy}-") + cast(image.c.id, String)
    tree_id, surface_id = image.c.id + offsets["trees"], image.c.id + offsets["surfaces"]

    def copy_rows(table, source, joined, where, overrides):
        names = [c.name for c in table.c]
        exprs = [overrides[n].label(n) if n in overrides else source.c[n] for n in names]
        session.execute(insert(table).from_select(names, select(*exprs).select_from(joined).where(where)))

    copy_rows(tree, tree, image.join(surface, surface.c.id == image.c.surface_id).join(
        tree, tree.c.id == surface.c.tree_id), in_range, {"id": tree_id, "external_ref": ref})
    copy_rows(surface, surface, image.join(surface, surface.c.id == image.c.surface_id), in_range,
              {"id": surface_id, "tree_id": tree_id, "label": ref + literal("_frame-1")})
    copy_rows(image, image, image, in_range, {"id": image.c.id + offsets["images"], "surface_id": surface_id})
    signed = signature.c.image_id.between(first, last)
    copy_rows(signature, signature, signature, signed, {"id": signature.c.id + offsets["signatures"],
                                                        "image_id": signature.c.image_id + offsets["images"]})
    copy_rows(bow, bow, bow.join(signature, signature.c.id == bow.c.signature_id), signed,
              {"signature_id": bow.c.signature_id + offsets["signatures"]})
    return [int(i) + offsets["images"] for i in session.scalars(select(image.c.id).where(in_range))]


def chunks(grown: dict, target: int, chunk: int) -> list[tuple[int, list[int]]]:
    """(copy number, source image ids) of every transaction that brings the gallery to `target`."""
    sources = grown["sources"]
    out, photos, copy = [], len(sources), 0
    while photos < target:
        copy += 1
        take = sources[:min(len(sources), target - photos)]
        out += [(copy, take[i:i + chunk]) for i in range(0, len(take), chunk)]
        photos += len(take)
    return out


def offsets_of(grown: dict, copy: int) -> dict[str, int]:
    """Id shifts of copy `copy` (1-based): past every id the source held, one span per copy."""
    top, span = grown["max_ids"], grown["max_ids"]["images"]
    return {"images": top["images"] + (copy - 1) * span, "trees": top["trees"] + (copy - 1) * span,
            "surfaces": top["surfaces"] + (copy - 1) * span,
            "signatures": top["signatures"] * copy}


def grow(store: Store, target: int, chunk: int = 1000) -> int:
    """Grow the store's gallery to `target` photos with copies (resumable); returns the photos."""
    grown = plan(store, store.data_dir / PLAN)
    todo = chunks(grown, target, chunk)
    bar = tqdm(total=sum(len(ids) for _, ids in todo), desc="grow with copies", unit="photo")
    for copy, ids in todo:
        offsets = offsets_of(grown, copy)
        with store.sessionmaker() as session:  # chunks commit in order: the copies present are a prefix
            present = int(session.scalar(select(func.count()).select_from(ImageRecord).where(
                ImageRecord.id.between(ids[0] + offsets["images"], ids[-1] + offsets["images"]))))
        if present < len(ids):
            with store.session() as session:
                store.index_generation(session)
                added = _copy_chunk(session, copy, ids[present], ids[-1], offsets)
                store.bump_index_generation(session, added=added)
        bar.update(len(ids))
    bar.close()
    with store.sessionmaker() as session:
        return int(session.scalar(select(func.count()).select_from(ImageRecord)))


def _saved_generation(path: Path) -> int | None:
    sidecar = path.with_name(path.name + ".json")
    return json.loads(sidecar.read_text()).get("generation") if sidecar.exists() else None


def build_indexes(store: Store, descriptor_model: str, vocabulary_version: str, k: int) -> dict:
    """Build and save the BoW index and the vote index of the model from the database, unless
    saved at its generation already; wall and CPU seconds of each build (None: kept)."""
    generation, timings = store.index_generation(), {}
    for name, path in (("bow", store.index_path), ("votes", store.votes_path)):
        if _saved_generation(path) == generation:
            timings[name] = None
            continue
        wall, cpu = time.perf_counter(), time.process_time()
        if name == "bow":
            bow_index.rebuild_from_database(store, k, path, descriptor_model=descriptor_model,
                                            vocabulary_version=vocabulary_version)
        else:
            index = vote_index.rebuild_from_database(vote_index.VoteIndex(128, path), store, descriptor_model)
            index.save(path)
        timings[name] = {"wall_s": round(time.perf_counter() - wall, 1), "cpu_s": round(time.process_time() - cpu, 1)}
        print(json.dumps({"built": name, "generation": generation, **timings[name]}), flush=True)
    return timings
