"""Files of the indexer: durable writes and content addresses.

`write_durable` and `fsync_dir` are the project's one durable-write helper (`models.files`, the
bottom layer, so that training and export share it); every file the service acknowledges or
derives goes through them.
"""

from __future__ import annotations

import hashlib

from models.files import fsync_dir, stray_temporaries, write_durable

__all__ = ["fsync_dir", "sha256_bytes", "stray_temporaries", "write_durable"]


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of `data` (photos are content-addressed by it)."""
    return hashlib.sha256(data).hexdigest()
