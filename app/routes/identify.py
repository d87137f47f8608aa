"""POST /v1/identify: which enrolled tree is this bark photo of, or is it a novel surface?"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, File, Form, UploadFile

from app.deps import IdentifierDep, IdentifyKey, MetricsDep, SettingsDep
from app.problems import problems
from app.request_context import current_request_id
from app.routes.common import check_photos
from app.schemas import IdentifyResponse
from app.signature_slot import SignatureSlot
from indexer.core.imageio import ACCEPTED_FORMATS
from indexer.serving.query_photos import MAX_QUERY_PHOTOS, QueryPhoto

router = APIRouter(prefix="/v1", tags=["identify"])

# Every key may identify: no 403.
ERRORS = problems(400, 401, 413, 415, 422, 503, notes={
    400: "bad-photo (empty, truncated, not an image), photo-too-small, repeated-photo, or a photo that cannot be "
         "identified as taken — photo-blurred, photo-too-dark, photo-too-bright, photo-too-few-keypoints, "
         "photo-too-little-bark — with `advice` to retake it, `measured`, `limit` and `photo` (its place, 0-based)",
    413: "request-too-large, photo-too-large or photo-too-many-pixels",
    422: "validation-error (a parameter missing or out of range, more than 5 photos) or idempotency-key-reused",
    503: "busy (every signature slot taken) or model-not-ready; send it again after Retry-After",
})


def timings_summary(stages: dict[str, float]) -> dict[str, float]:
    """The indexer's fine stages folded into the API's four: signature, prefilter, rerank, total (ms)."""
    fold = {
        "signature": ("decode", "signature", "rescale"),  # rescale: a novel answer's second look
        "prefilter": ("geo_filter", "bow_search", "votes"),
        "rerank": ("load", "gv", "aggregate"),
    }
    out = {name: round(sum(stages.get(s, 0.0) for s in parts), 3) for name, parts in fold.items()}
    out["total"] = round(stages.get("total", sum(out.values())), 3)
    return out


@router.post("/identify", response_model=IdentifyResponse, operation_id="identify", responses=ERRORS)
def identify(
    photo: Annotated[list[UploadFile], File(
        min_length=1, max_length=MAX_QUERY_PHOTOS,
        description=f"The bark photo, or 1–{MAX_QUERY_PHOTOS} photos of the same surface in repeated `photo` "
                    f"fields ({ACCEPTED_FORMATS}; each at most 20 MB and 40 MP)")],
    caller: IdentifyKey,
    identifier: IdentifierDep,
    slot: SignatureSlot,
    settings: SettingsDep,
    metrics: MetricsDep,
    top_k: Annotated[int | None, Form(ge=1, le=100, description="How many trees to return", examples=[5])] = None,
    lat: Annotated[float | None, Form(ge=-90, le=90, description="Where the photo was taken (WGS84)",
                                       examples=[46.8])] = None,
    lon: Annotated[float | None, Form(ge=-180, le=180, description="Where the photo was taken (WGS84)",
                                       examples=[-71.22])] = None,
) -> IdentifyResponse:
    """Identify the tree in a bark photo, or in up to five photos of the same surface.

    Pipeline: signature (keypoints, descriptors, BoW) → FAISS BoW search for the best
    `candidates` (200) enrolled photos → geometric verification of each (and of the best
    surfaces' other photos) → per surface, the mean verified-match score of its best two photos,
    per tree its best surface (`score`) → the best tree against the novel-surface threshold.

    With `lat` and `lon`, only trees within `radius_km` (5 km) of that point, or without a
    location, are searched (the filter is applied inside the index search).

    Several photos (another angle, distance or light, when one is not enough) give one answer:
    each is verified against the enrolled photos, and a surface scores the mean of its best two
    (query photo, enrolled photo) pairs — the scale of one photo, so the threshold and its
    calibration hold; each candidate's `query_photo` says which photo its `matches` lie in.

    Before anything is searched, each photo is checked: one that cannot be identified as taken
    (too blurred, too dark or too bright, too few keypoints, too little bark) is answered 400 with
    its problem type, what was measured, the limit and the `advice` to retake it.

    `novel` is true when no enrolled tree reaches the threshold; `ambiguous` when one does but the
    second-best other tree is less than `min_margin` behind it (both are listed, neither is the
    answer); `threshold_source` says whether
    the threshold is a setting, calibrated (`barkid calibrate`) or the default. Every query is
    written to the identification log with the calling key. Needs a key of role identify or higher.
    """
    started = time.perf_counter()
    checked = check_photos(photo, settings, identifier.maker.conf.max_side, slots=slot, max_photos=MAX_QUERY_PHOTOS,
                           field="photo", channel=identifier.maker.conf.channel)
    decode_ms = (time.perf_counter() - started) * 1e3
    result = identifier.identify_photos(
        [QueryPhoto(p.data, p.image, None, p.name) for p in checked], top_k=top_k or settings.top_k, lat=lat,
        lon=lon, key_id=caller.key_id, request_id=current_request_id(),
        keep_photo_days=settings.identification_retention_days,
    )
    body = result.to_dict(include_matches=True)
    stages = body.pop("timings_ms")
    stages["decode"] = round(stages.get("decode", 0.0) + decode_ms, 3)  # decoded here, not in the indexer
    stages["total"] = round(stages.get("total", 0.0) + decode_ms, 3)
    for candidate in body["candidates"]:
        candidate["external_ref"] = candidate.pop("tree_ref")
    summary = timings_summary(stages)
    metrics.observe_identify(summary, result.novel)
    return IdentifyResponse(**body, timings_ms=summary, stages_ms=stages, identification_id=result.identification_id)
