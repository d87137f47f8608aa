"""Re-indexing: every image's signatures brought up to the identifier's model (and companion),
vocabulary and GV α."""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import select
from tqdm import tqdm

from indexer.core.channels import needs_colour
from indexer.core.imageio import read_image, read_mask
from indexer.serving.index_sync import IndexSync
from indexer.serving.signature_maker import SignatureMaker
from indexer.serving.signature_rows import refresh_bow, refresh_neighbours, signature_records
from indexer.store.schema import ImageRecord, SignatureRecord


def _is_current(row: SignatureRecord | None, maker: SignatureMaker, gv_alpha: int) -> bool:
    return (row is not None and row.vocabulary_version == maker.vocabulary_version
            and row.neighbours_alpha == gv_alpha and row.bow is not None)


def _same_keypoints(row: SignatureRecord, other: SignatureRecord) -> bool:
    return row.n == other.n and row.keypoints == other.keypoints


def reindex(sync: IndexSync, maker: SignatureMaker, *, gv_alpha: int, progress: bool = True, beside: bool = False,
            on_progress: Callable[[int, int, dict[str, int]], None] | None = None) -> dict[str, int]:
    """Recompute every image's signature for `maker`'s backend and vocabulary, then rebuild the index.

    Same descriptor model: only the BoW (and the GV neighbours) is recomputed from the stored
    descriptors (fast). Another model, or a companion (`SignatureMaker.companion`) whose row is
    missing or was cut at other keypoints: the stored photo (and mask) is read again and the
    signatures recomputed; images whose photo is missing are counted as ``missing`` and keep
    their old signatures. Returns counts {"current": ..., "bow": ..., "recomputed": ..., "missing": ...}.

    `beside`: the rows of other models stay (a model upgrade computes the new model's while the
    old one is served; a photo already done for `maker` is skipped, so a second run resumes).
    `on_progress(done, total, counts)` is called after each photo.
    """
    store = sync.store
    counts = {"current": 0, "bow": 0, "recomputed": 0, "missing": 0}
    with store.sessionmaker() as session:
        image_ids = [int(i) for i in session.scalars(select(ImageRecord.id).order_by(ImageRecord.id))]
    with sync.lock:
        for done, image_id in enumerate(tqdm(image_ids, desc="reindex", unit="photo", disable=not progress), 1):
            if on_progress is not None and done > 1:
                on_progress(done - 1, len(image_ids), counts)
            with store.session() as session:
                record = session.get(ImageRecord, image_id)
                if record is None:
                    continue
                rows = {s.descriptor_model: s for s in record.signatures}
                current = rows.get(maker.descriptor_model)
                companion = rows.get(maker.companion_model) if maker.companion_model is not None else None
                companion_ok = maker.companion_model is None or (
                    current is not None and companion is not None and _same_keypoints(companion, current))
                if _is_current(current, maker, gv_alpha) and companion_ok:
                    if companion is not None and companion.neighbours_alpha != gv_alpha:
                        refresh_neighbours(companion, gv_alpha)
                        counts["bow"] += 1
                    else:
                        counts["current"] += 1
                    continue
                if current is not None and companion_ok:
                    refresh_bow(current, maker, gv_alpha)
                    if companion is not None:
                        refresh_neighbours(companion, gv_alpha)
                    counts["bow"] += 1
                    continue
                photo = store.data_dir / record.path if record.path else None
                if photo is None or not photo.exists():
                    counts["missing"] += 1
                    continue
                mask = read_mask(store.data_dir / record.mask_path) if record.mask_path else None
                image = read_image(photo, max_side=maker.conf.max_side, grey=not needs_colour(maker.conf.channel))
                signature, companion_signature = maker.signatures(image, mask)
                ours = (maker.descriptor_model, maker.companion_model)
                for old in record.signatures:
                    if not beside or old.descriptor_model in ours:
                        session.delete(old)
                session.flush()
                session.add_all(signature_records(signature, companion_signature, maker, gv_alpha, image_id))
                counts["recomputed"] += 1
        with store.session() as session:
            store.bump_index_generation(session)
        sync.rebuild()
    if on_progress is not None:
        on_progress(len(image_ids), len(image_ids), counts)
    return counts
