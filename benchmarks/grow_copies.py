"""A service data dir grown to N photos with copies of its enrolled photos' signature rows: a
gallery for cost figures (index sizes, catch-up, search time), **never for accuracy**.

Every copy is a new tree, surface and image holding the rows of one enrolled photo (its
signature of every model, the companion's too, and its BoW row), so the indexes hold real
descriptors in real proportions; but each descriptor then has exact twins in the other copies,
which breaks LNBNN's neighbour statistics (the K + 1-th neighbour is a twin), so no right-tree or
recall figure may be read from such a gallery.

    grow(store, target, chunk=1000) -> photos
    build_indexes(store, descriptor_model, vocabulary_version, k) -> timings

Then both indexes are built once from the database and saved beside it, so that a process loads
files: the BoW index by the service's `bow_index.rebuild_from_database`, the vote index by
`build_votes`, which makes what `vote_index.rebuild_from_database` makes but assigns each source
photo's descriptors to the IVF lists once for all its copies; an index already saved at the
database's generation is kept.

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

import faiss
import numpy as np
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


def _copies(store: Store) -> list[tuple[int, int, int]]:
    """(image id, copy number, source image id) of every copy, read from its tree's name."""
    with store.sessionmaker() as session:
        named = session.execute(select(ImageRecord.id, Tree.external_ref)
                                .join(Surface, Surface.id == ImageRecord.surface_id)
                                .join(Tree, Tree.id == Surface.tree_id)
                                .where(Tree.external_ref.like(f"{PREFIX}-%"))).all()
    out = []
    for image_id, ref in named:
        _, copy, source = ref.split("-", 2)
        out.append((int(image_id), int(copy), int(source)))
    return sorted(out, key=lambda row: (row[1], row[2]))


def build_votes(store: Store, descriptor_model: str, seed: int = 0, nlist: int | None = None,
                **settings) -> vote_index.VoteIndex:
    """The vote index of a gallery grown by `grow`, as `vote_index.rebuild_from_database` makes it
    (kind, lists, training recipe, ids, generation), but each source photo's descriptors (n, 128)
    are read and assigned to their IVF lists once, then encoded into the lists once per copy
    (FAISS `add_core` with the lists given): a copy's descriptors are its source's, so its lists
    and PQ codes are too. The service's rebuild assigns 10⁵ photos one by one, 4·10⁷
    descriptors against the lists: about 1.5 h of this shared 2-core machine. Photos enrolled
    since the gallery grew are read and added one by one. `settings`: the
    `VoteIndex`'s (pq_m, flat_max, train_vectors …); `nlist` instead of the rule's lists."""
    grown = plan(store, store.data_dir / PLAN)
    generation = store.index_generation()
    rows = dict(vote_index._rows(store, descriptor_model))  # image id -> descriptors
    sources = [i for i in grown["sources"] if i in rows]
    copies: dict[int, list[int]] = {i: [] for i in sources}
    for image_id, copy, source in _copies(store):
        if image_id in rows and source in copies:
            copies[source].append(image_id)
    others = sorted(set(rows) - set(sources) - {j for c in copies.values() for j in c})  # enrolled since
    index = vote_index.VoteIndex(128, **settings)
    rng = np.random.default_rng(seed)
    per_photo = max(1, sum(rows.values()) // len(rows))
    drawn = rng.choice(sources, size=min(len(sources), index.train_vectors_for(sum(rows.values())) // per_photo + 1),
                       replace=False)
    training = np.concatenate(list(vote_index.database_descriptors(store, descriptor_model, drawn.tolist()).values()))
    lists = nlist or index.nlist_for(sum(rows.values()))
    index.reset(min(lists, max(1, len(training) // vote_index.TRAIN_PER_LIST)), training)
    print(json.dumps({"trained": index.nlist, "on": len(training), "quantizer": index.quantizer}), flush=True)
    if index.kind != "ivfpq":
        raise ValueError(f"{sum(rows.values())} descriptors make a {index.kind} index: rebuild it from the database")
    ivf = faiss.extract_index_ivf(index._index)
    for start in tqdm(range(0, len(sources), vote_index.READ_CHUNK), desc="vote index from sources", unit="chunk"):
        chunk = sources[start:start + vote_index.READ_CHUNK]
        found = vote_index.database_descriptors(store, descriptor_model, chunk)
        vectors = index.mapped(np.concatenate([found[i] for i in chunk]))  # in the index's vote space
        lists = np.ascontiguousarray(ivf.quantizer.assign(vectors, 1).ravel(), np.int64)
        counts = np.array([len(found[i]) for i in chunk])
        for copy in range(1 + max(len(copies[i]) for i in chunk)):
            take = [k for k, i in enumerate(chunk) if copy == 0 or len(copies[i]) >= copy]
            ids = [i if copy == 0 else copies[i][copy - 1] for i in (chunk[k] for k in take)]
            keep = np.repeat(np.isin(np.arange(len(chunk)), take), counts)
            vote_ids = vote_index._descriptor_ids(np.array(ids, np.int64), counts[take])
            x, assigned = np.ascontiguousarray(vectors[keep]), np.ascontiguousarray(lists[keep])
            ivf.add_core(len(x), faiss.swig_ptr(x), faiss.swig_ptr(vote_ids), faiss.swig_ptr(assigned))
            index._counts.update(zip(ids, counts[take].tolist()))
    vote_index._add_from_database(index, store, descriptor_model, others)
    index.generation, index.tag = generation, descriptor_model
    return index


def build_indexes(store: Store, descriptor_model: str, vocabulary_version: str, k: int) -> dict:
    """Build and save the BoW index (`bow_index.rebuild_from_database`) and the vote index
    (`build_votes`) of the model from the database, unless saved at its generation already;
    wall and CPU seconds of each build (None: kept)."""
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
            build_votes(store, descriptor_model).save(path)
        timings[name] = {"wall_s": round(time.perf_counter() - wall, 1), "cpu_s": round(time.process_time() - cpu, 1)}
        print(json.dumps({"built": name, "generation": generation, **timings[name]}), flush=True)
    return timings
