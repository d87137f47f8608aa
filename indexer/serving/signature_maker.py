"""`SignatureMaker`: what makes a photo's signature comparable with the enrolled ones."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from indexer.core.signatures import DescriptorBackend, Signature, SignatureConf, compute_signature
from indexer.core.vocabulary import Vocabulary


@dataclass(frozen=True)
class SignatureMaker:
    """The descriptor backend, the signature conf and the active vocabulary of one identifier:
    enrollments and queries both go through it, so their signatures agree."""

    backend: DescriptorBackend
    conf: SignatureConf
    vocabulary: Vocabulary

    def __post_init__(self) -> None:
        if self.vocabulary.descriptor_model != self.backend.model_id:
            raise ValueError(f"vocabulary {self.vocabulary.version} is for {self.vocabulary.descriptor_model!r}, "
                             f"not for the backend's {self.backend.model_id!r}")

    @property
    def descriptor_model(self) -> str:
        return str(self.backend.model_id)

    @property
    def vocabulary_version(self) -> str:
        return str(self.vocabulary.version)

    def query_conf(self, max_side: int | None) -> SignatureConf:
        """The conf a query is detected with: this conf at a working size of at most `max_side`
        pixels (None: the conf's own). Enrolled photos keep the conf's working size; a smaller
        query shows the same bark at a smaller scale, which SIFT's scale space absorbs."""
        if max_side is None or (self.conf.max_side is not None and self.conf.max_side <= max_side):
            return self.conf
        return replace(self.conf, max_side=int(max_side))

    def signature(self, image: np.ndarray, mask: np.ndarray | None = None, *,
                  conf: SignatureConf | None = None) -> Signature:
        """The signature (with BoW) of a decoded photo (H, W, 3) uint8 BGR; mask (H, W) or None;
        at `conf` (one of `query_conf`; default: this maker's conf)."""
        return compute_signature(image, mask, self.backend, conf or self.conf, self.vocabulary)
