"""`SignatureMaker`: what makes a photo's signature comparable with the enrolled ones."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, replace

import numpy as np

from indexer.core.signatures import (
    DescriptorBackend,
    Signature,
    SignatureConf,
    compute_signature,
    compute_signature_pair,
)
from indexer.core.vocabulary import Vocabulary


@dataclass(frozen=True)
class SignatureMaker:
    """The descriptor backend, the signature conf and the active vocabulary of one identifier:
    enrollments and queries both go through it, so their signatures agree.

    `companion` (None: none): a second descriptor of the same keypoints (a learned model beside
    SIFT). The backend's signature carries the BoW and feeds the index; the companion's is stored
    beside it and verified on the same candidates, and the query's score is the sum of both
    verified-match counts (docs/decisions/served-fusion.md)."""

    backend: DescriptorBackend
    conf: SignatureConf
    vocabulary: Vocabulary
    companion: DescriptorBackend | None = None

    def __post_init__(self) -> None:
        if self.vocabulary.descriptor_model != self.backend.model_id:
            raise ValueError(f"vocabulary {self.vocabulary.version} is for {self.vocabulary.descriptor_model!r}, "
                             f"not for the backend's {self.backend.model_id!r}")
        if self.companion is not None and self.companion.model_id == self.backend.model_id:
            raise ValueError(f"the companion {self.companion.model_id!r} is the backend itself")

    @property
    def descriptor_model(self) -> str:
        """The backend's model id: the BoW, the vocabulary and the index are its."""
        return str(self.backend.model_id)

    @property
    def companion_model(self) -> str | None:
        return None if self.companion is None else str(self.companion.model_id)

    @property
    def descriptor_name(self) -> str:
        """What the identifier serves: the backend's name, or "backend+companion"."""
        return self.backend.name if self.companion is None else f"{self.backend.name}+{self.companion.name}"

    @property
    def scoring_model(self) -> str:
        """The model id a GV score is a count of (what a calibration is made for): the backend's,
        or "backend id+companion id" when the score sums both."""
        return self.descriptor_model if self.companion is None else f"{self.descriptor_model}+{self.companion_model}"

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

    def signatures(self, image: np.ndarray, mask: np.ndarray | None = None, *,
                   conf: SignatureConf | None = None, companion_keypoints: int | None = None,
                   submit: Callable[[Callable[[], Signature]], Future] | None = None
                   ) -> tuple[Signature, Signature | Future | None]:
        """The backend's signature (with BoW) and the companion's of the same keypoints (None
        without a companion), detected once; the companion of the strongest `companion_keypoints`
        only (None: all), described on `submit` when given (then a Future of it)."""
        if self.companion is None:
            return self.signature(image, mask, conf=conf), None
        return compute_signature_pair(image, mask, self.backend, self.companion, conf or self.conf, self.vocabulary,
                                      companion_keypoints=companion_keypoints, submit=submit)
