"""The vocabularies table and the signature conf kept with the active vocabulary of each model.

Enrollments and queries of a descriptor model must use the vocabulary and the `SignatureConf`
that the enrolled signatures were computed with; both live in the database so that every
process serving it agrees.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import asdict
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from indexer.core.channels import GREY
from indexer.core.signatures import DETECT_MAX_PIXELS, SignatureConf
from indexer.core.vocabulary import Vocabulary
from indexer.serving.errors import NotReady
from indexer.store.database import SETTING_VOCABULARY, Store
from indexer.store.schema import VocabularyRecord

VOCABULARY_FILE = "vocabulary.npz"


def vocabulary_setting_key(descriptor_model: str) -> str:
    """Settings key of the active vocabulary version of `descriptor_model`."""
    return f"{SETTING_VOCABULARY}:{descriptor_model}"


def signature_conf_key(descriptor_model: str) -> str:
    """Settings key of the SignatureConf of `descriptor_model`'s enrollments and queries."""
    return f"signature_conf:{descriptor_model}"


def save_signature_conf(store: Store, descriptor_model: str, conf: SignatureConf,
                        session: Session | None = None) -> None:
    """Remember the conf the enrolled signatures of `descriptor_model` were computed with, so
    that queries use the same one (settings table, JSON)."""
    store.set_setting(signature_conf_key(descriptor_model), json.dumps(asdict(conf), sort_keys=True), session)


def load_signature_conf(store: Store, descriptor_model: str) -> SignatureConf | None:
    """The stored SignatureConf of `descriptor_model`, or None. A conf stored before detection had
    a pixel budget gets today's (`DETECT_MAX_PIXELS`): it bounds the memory of an enrollment and
    leaves its retrieval as it was (docs/decisions/working-pixels.md); one that names its own
    budget, or none (null), keeps it. A conf stored before signatures had a channel read grey."""
    text = store.get_setting(signature_conf_key(descriptor_model))
    if text is None:
        return None
    fields = json.loads(text)
    fields.setdefault("detect_max_pixels", DETECT_MAX_PIXELS)
    fields.setdefault("channel", GREY)
    return SignatureConf(**fields)


def save_vocabulary(store: Store, vocabulary: Vocabulary, *, activate: bool = True,
                    path: Path | None = None, signature_conf: SignatureConf | None = None) -> VocabularyRecord:
    """Store `vocabulary` in the vocabularies table.

    The blob is the bytes of its `save` file; with `activate` it becomes the active vocabulary of
    its descriptor model, and `signature_conf` (the conf its training signatures used) becomes
    the conf of that model's enrollments and queries. Re-storing the same version replaces the row.
    """
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / VOCABULARY_FILE
        vocabulary.save(file)
        written = file if file.exists() else next(Path(tmp).iterdir())
        blob = written.read_bytes()
    with store.session() as session:
        row = session.scalars(select(VocabularyRecord).where(
            VocabularyRecord.version == vocabulary.version)).first()
        if row is None:
            row = VocabularyRecord(version=vocabulary.version)
            session.add(row)
        row.descriptor_model = vocabulary.descriptor_model
        row.k = int(vocabulary.centroids.shape[0])
        row.blob = blob
        row.path = str(path) if path is not None else None
        session.flush()
        if activate:
            store.set_setting(vocabulary_setting_key(vocabulary.descriptor_model), vocabulary.version, session)
            if signature_conf is not None:
                save_signature_conf(store, vocabulary.descriptor_model, signature_conf, session)
    return row


def load_vocabulary(store: Store, descriptor_model: str, version: str | None = None) -> Vocabulary:
    """The active (or given) vocabulary of `descriptor_model`; raises NotReady when there is none."""
    with store.sessionmaker() as session:
        version = version or store.get_setting(vocabulary_setting_key(descriptor_model), None, session)
        query = select(VocabularyRecord)
        if version is not None:
            query = query.where(VocabularyRecord.version == version)
        else:
            query = query.where(VocabularyRecord.descriptor_model == descriptor_model).order_by(
                VocabularyRecord.id.desc())
        row = session.scalars(query).first()
    if row is None or row.blob is None:
        raise NotReady(f"no vocabulary for descriptor model {descriptor_model!r}; "
                       "run `barkid index vocab TRAIN_DIR` first")
    with tempfile.TemporaryDirectory() as tmp:
        file = Path(tmp) / VOCABULARY_FILE
        file.write_bytes(row.blob)
        return Vocabulary.load(file)
