"""A second look at a query photo at another scale or through a tilted view, when the first finds
no tree.

A photo taken nearer or farther than the enrolled ones shows the bark at another scale: SIFT's
scale space follows part of that, but the pre-detection blur (σ in detection pixels) and the
keypoint budget do not, so a photo at twice or half the enrolled scale keeps few keypoints that
the enrolled photos also have (docs/eval/field_photos.md). When the first search answers novel,
`rescaled_search` detects the photos again at `factors` × the first pass's detection scale
(2: twice the pixels per centimetre of bark, for a far photo; 0.5: half, for a near one), the
keypoints of every factor in one signature, and searches that once: at most one extra pass, paid
only by novel answers. Its answer replaces the first only when it names a tree or is ambiguous;
the decision and its threshold are the same (docs/decisions/query-scale.md).

A photo taken at an angle shows the bark foreshortened along one axis (by cos θ for a turn θ):
SIFT is not affine-invariant, so its keypoints and descriptors of the oblique bark differ from the
square-on enrolled ones (ASIFT, Morel & Yu 2009, answers with simulated tilts). `tilts` adds
views of the photo stretched by √t along its width and shrunk by √t along its height (and the
other way round), so that bark turned by arccos(1/t) about the vertical (or horizontal) axis is
seen with its proportions back, at the first pass's pixel count; their keypoints go into the same
one signature, mapped back to the photo's frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from indexer.core import keypoints as detector
from indexer.core.imageio import decode_image, photo_size
from indexer.core.matching import spatial_neighbours
from indexer.core.signatures import Signature, SignatureConf, to_input_frame
from indexer.serving.defaults import DEFAULT_THRESHOLD
from indexer.serving.query_photos import QueryPhoto, QuerySignature
from indexer.serving.signature_maker import SignatureMaker

# The extra pass detects at most this many times the first pass's working size (long side), so
# that a finer look at a 12 MP photo stays bounded in time and memory.
MAX_RESCALE = 2.0
# The least score a second look's answer must reach, whatever the served threshold: its signature
# holds up to five photos' keypoints, so chance scores run higher than the first pass's, which is
# what a calibration measures; at the uncalibrated default threshold it kept every never-enrolled
# photo novel, below it (9.5, fitted to the gallery) it named 38 of 56 (docs/decisions/query-scale.md).
SECOND_LOOK_MIN_SCORE = DEFAULT_THRESHOLD
# A tilt view undoes at most this foreshortening (t = 1/cos θ: 2 is a turn of 60°).
MAX_TILT = 2.0


def parse_factors(spec: str | Sequence[float] | None) -> tuple[float, ...]:
    """"2", "0.5,2", (2.0,), "off", "" or None -> the factors, each in [1/4, MAX_RESCALE] and ≠ 1."""
    if spec is None or (isinstance(spec, str) and spec.strip().lower() in ("", "off", "none")):
        return ()
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    factors = tuple(float(item) for item in items)
    for factor in factors:
        if not (0.25 <= factor <= MAX_RESCALE) or factor == 1.0:
            raise ValueError(f"a query rescale factor must lie in [0.25, {MAX_RESCALE:g}] and differ from 1, got {factor}")
    return factors


def parse_tilts(spec: str | Sequence[float] | None) -> tuple[float, ...]:
    """"1.3", "1.22,1.56", "off", "" or None -> the tilts t, each in (1, MAX_TILT]."""
    if spec is None or (isinstance(spec, str) and spec.strip().lower() in ("", "off", "none")):
        return ()
    tilts = tuple(float(item) for item in (spec.split(",") if isinstance(spec, str) else list(spec)))
    for tilt in tilts:
        if not (1.0 < tilt <= MAX_TILT):
            raise ValueError(f"a query tilt must lie in (1, {MAX_TILT:g}], got {tilt}")
    return tilts


def views(factors: Sequence[float], tilts: Sequence[float]) -> list[tuple[float, float]]:
    """The second look's views, each (fx, fy): the multiples of the first pass's detection scale
    along the photo's width and height; a rescale factor f is (f, f), a tilt t both (√t, 1/√t)
    and (1/√t, √t)."""
    out = [(float(f), float(f)) for f in factors]
    for tilt in tilts:
        root = float(np.sqrt(tilt))
        out += [(root, 1.0 / root), (1.0 / root, root)]
    return out


def rescaled_image(image: np.ndarray, conf: SignatureConf, factor: float | tuple[float, float]
                   ) -> tuple[np.ndarray, SignatureConf]:
    """The photo (H, W, 3) uint8 resized so that `conf`'s φ alone (no working size) detects it at
    `factor` × the scale the first pass detected it at (a (fx, fy) pair: along width and height),
    and that conf."""
    width, height = photo_size(image)
    first = detector.working_factor(width, height, conf.phi, conf.max_side)
    fx, fy = (factor, factor) if np.isscalar(factor) else factor
    size = (max(1, int(round(width * conf.phi * fx / first))), max(1, int(round(height * conf.phi * fy / first))))
    grey_or_colour = np.asarray(image)
    interpolation = cv2.INTER_AREA if size[0] < grey_or_colour.shape[1] else cv2.INTER_LINEAR
    resized = cv2.resize(grey_or_colour, size, interpolation=interpolation)
    return resized, replace(conf, max_side=None)


def _in_photo_frame(signature: Signature, scale: tuple[float, float]) -> Signature:
    return Signature(to_input_frame(signature.keypoints, scale), signature.descriptors, None,
                     signature.descriptor_model)


def _merged(parts: list[Signature]) -> Signature:
    return Signature(np.concatenate([p.keypoints for p in parts]).astype(np.float32),
                     np.concatenate([p.descriptors for p in parts]).astype(np.float32), None,
                     parts[0].descriptor_model)


def rescaled_query(maker: SignatureMaker, photo: QueryPhoto, image: np.ndarray, conf: SignatureConf,
                   factors: Sequence[float | tuple[float, float]], gv_alpha: int, first: QuerySignature
                   ) -> QuerySignature:
    """One query photo's signature of the keypoints detected at each of `factors` (or (fx, fy)
    views: `views`; keypoints (N, 4) in the photo's frame, N ≤ len(factors) × the keypoint budget;
    BoW of them all), with the first pass's size and measures. A finer look at a photo decoded
    reduced decodes it again."""
    if max(np.max(f) for f in factors) > 1 and photo.image is None and image.shape[1] < photo_size(image)[0]:
        image = decode_image(bytes(photo.image_bytes), name=photo.name, max_side=None)
    width, height = photo_size(image)
    backend_parts, companion_parts = [], []
    for factor in factors:
        resized, plain = rescaled_image(image, conf, factor)
        mask = None if photo.mask is None else cv2.resize(photo.mask, resized.shape[1::-1],
                                                          interpolation=cv2.INTER_NEAREST)
        signature, companion = maker.signatures(resized, mask, conf=plain)
        scale = (width / resized.shape[1], height / resized.shape[0])
        backend_parts.append(_in_photo_frame(signature, scale))
        if companion is not None:
            companion_parts.append(_in_photo_frame(companion, scale))
    signature = _merged(backend_parts)
    signature.bow = maker.vocabulary.bow(signature.descriptors, descriptor_model=maker.descriptor_model)
    companion = _merged(companion_parts) if companion_parts else None
    return QuerySignature(signature, companion, spatial_neighbours(signature.keypoints, gv_alpha), first.size,
                          first.measures)


def second_look(identifier: Any, photos: Sequence[QueryPhoto], images: Sequence[np.ndarray],
                queries: Sequence[QuerySignature], first: Any, timer: Any, **search: Any) -> Any:
    """`first` (an `IdentifyResult`) unless it is novel and `identifier.query_rescale` names
    factors or `identifier.query_tilts` tilts: then the answer of one more search of every photo
    in those views (`views`, `rescaled_query`) when that one names a tree (or two, ambiguous) with
    a score of at least the served threshold and SECOND_LOOK_MIN_SCORE, else `first` with the
    extra pass's timings (stage "rescale")."""
    factors = views(identifier.query_rescale, identifier.query_tilts)
    if not first.novel or not factors:
        return first
    conf = identifier.query_conf
    again = [rescaled_query(identifier.maker, photo, image, conf, factors, identifier.gv_alpha, query)
             for photo, image, query in zip(photos, images, queries)]
    timer.lap("rescale")
    second = identifier.search_signatures(again, timer, **search)
    if second.novel or second.candidates[0].score < max(second.threshold, SECOND_LOOK_MIN_SCORE):
        return replace(first, timings_ms=second.timings_ms)
    return second
