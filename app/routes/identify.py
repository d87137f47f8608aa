"""POST /v1/identify: which enrolled tree is this bark photo of, or is it a novel surface?"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, File, Form, UploadFile

from app.deps import IdentifierDep, IdentifyKey, MetricsDep, SettingsDep
from app.problems import problems
from app.request_context import current_request_id
from app.schemas import IdentifyResponse
from app.signature_slot import SignatureSlot
from app.uploads import decode_photo, read_photo_bytes
from indexer.core.imageio import ACCEPTED_FORMATS

router = APIRouter(prefix="/v1", tags=["identify"])

# Every key may identify: no 403.
ERRORS = problems(400, 401, 413, 415, 422, 503, notes={
    400: "bad-photo (empty, truncated, not an image) or photo-too-small",
    413: "request-too-large, photo-too-large or photo-too-many-pixels",
    503: "busy (every signature slot taken) or model-not-ready; send it again after Retry-After",
})


def timings_summary(stages: dict[str, float]) -> dict[str, float]:
    """The indexer's fine stages folded into the API's four: signature, prefilter, rerank, total (ms)."""
    fold = {
        "signature": ("decode", "signature"),
        "prefilter": ("geo_filter", "bow_search", "votes"),
        "rerank": ("load", "gv", "aggregate"),
    }
    out = {name: round(sum(stages.get(s, 0.0) for s in parts), 3) for name, parts in fold.items()}
    out["total"] = round(stages.get("total", sum(out.values())), 3)
    return out


@router.post("/identify", response_model=IdentifyResponse, operation_id="identify", responses=ERRORS)
def identify(
    photo: Annotated[UploadFile, File(description=f"The bark photo ({ACCEPTED_FORMATS}; at most 20 MB and 40 MP)")],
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
    """Identify the tree in a bark photo.

    Pipeline: signature (keypoints, descriptors, BoW) → FAISS BoW search for the best
    `candidates` (200) enrolled photos → geometric verification of each (and of the best
    surfaces' other photos) → per surface, the mean verified-match score of its best two photos,
    per tree its best surface (`score`) → the best tree against the novel-surface threshold.

    With `lat` and `lon`, only trees within `radius_km` (5 km) of that point, or without a
    location, are searched (the filter is applied inside the index search).

    `novel` is true when no enrolled tree reaches the threshold; `ambiguous` when one does but the
    second-best other tree is less than `min_margin` behind it (both are listed, neither is the
    answer); `threshold_source` says whether
    the threshold is a setting, calibrated (`barkid calibrate`) or the default. Every query is
    written to the identification log with the calling key. Needs a key of role identify or higher.
    """
    name = photo.filename or "photo"
    data = read_photo_bytes(photo, settings.max_upload_bytes)
    started = time.perf_counter()
    image = decode_photo(data, name, settings.max_pixels, identifier.maker.conf.max_side)
    decode_ms = (time.perf_counter() - started) * 1e3
    result = identifier.identify(
        data, image=image, top_k=top_k or settings.top_k, lat=lat, lon=lon, key_id=caller.key_id, name=name,
        request_id=current_request_id(), keep_photo_days=settings.identification_retention_days,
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
