"""`SignatureMaker`: what makes a photo's signature comparable with the enrolled ones."""

from __future__ import annotations

from dataclasses import dataclass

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

    def signature(self, image: np.ndarray, mask: np.ndarray | None = None) -> Signature:
        """The signature (with BoW) of a decoded photo (H, W, 3) uint8 BGR; mask (H, W) or None."""
        return compute_signature(image, mask, self.backend, self.conf, self.vocabulary)
