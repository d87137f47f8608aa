"""Kept identifications: GET /v1/identifications/{id} (the answer as it was given) and
GET /v1/identifications/{id}/matches/{image_id}.png (the query photo beside a candidate's enrolled
photo, the verified matches drawn) while the query photo is kept (`identification_retention_days`),
and GET /v1/trees/{id}/identifications (the identifications in which a tree reached the threshold).

A key sees the identifications it asked for; an admin key sees all (another key's is 404, so ids
tell nothing)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field

from app.deps import IdentifyKey, LookupKey, SessionDep, StoreDep
from app.problems import UnknownResource, not_found, problems
from app.routes.pages import CURSOR, LINK_HEADER, cursor_scope, next_page, read_cursor
from app.schemas import RowId, TreeSighting, TreeSightingList, UtcDateTime
from app.security import Caller, Role
from indexer.serving.catalogue_queries import find_tree
from indexer.serving.errors import MissingSignature
from indexer.serving.kept_identifications import identification_matches_png, sightings_of
from indexer.store.schema import IdentificationLog, ImageRecord

router = APIRouter(prefix="/v1", tags=["identify"])


class IdentificationOut(BaseModel):
    """One identification as it was answered (candidates without their match lists)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": 12, "time": "2026-12-16T20:31:00Z", "key_id": 2, "novel": False, "photo_kept": True,
        "photo_expires_at": "2027-01-15T20:31:00Z",
        "result": {"novel": False, "ambiguous": False, "threshold": 35, "candidates": [
            {"rank": 1, "tree_id": 1, "tree_ref": "EL-tree-1", "surface_id": 1, "image_id": 7, "score": 120}]}}]})

    id: int
    time: UtcDateTime
    key_id: int | None = Field(description="The key that asked")
    novel: bool
    photo_kept: bool = Field(description="The query photo is kept: the match drawings can be fetched")
    photo_expires_at: UtcDateTime | None = Field(description="When the query photo is removed")
    result: dict[str, Any] = Field(description="The answer: verdict, threshold and candidates (as identify "
                                   "answered them; `tree_ref` is the external_ref)")


def _visible(session, identification_id: int, caller: Caller) -> IdentificationLog:
    row = session.get(IdentificationLog, identification_id)
    if row is None or (caller.role < Role.admin and row.key_id != caller.key_id):
        raise UnknownResource(f"identification {identification_id} does not exist")
    return row


@router.get("/identifications/{identification_id}", response_model=IdentificationOut,
            operation_id="getIdentification", responses=problems(401, 403, 404, 422))
def get_identification(identification_id: RowId, caller: IdentifyKey, session: SessionDep) -> IdentificationOut:
    """An identification this key asked for (any, with an admin key)."""
    row = _visible(session, identification_id, caller)
    result = dict(row.result)
    result["candidates"] = [{k: v for k, v in c.items() if k != "matches"} for c in result.get("candidates", [])]
    kept = row.photo_path is not None
    return IdentificationOut(id=row.id, time=row.time, key_id=row.key_id, novel=row.novel, photo_kept=kept,
                             photo_expires_at=row.photo_expires_at if kept else None, result=result)


@router.get(
    "/identifications/{identification_id}/matches/{image_id}.png",
    response_class=Response,
    operation_id="getIdentificationMatches",
    responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": "The query photo (left) beside the enrolled photo (right)"},
               **problems(401, 403, 404, 409, 422, notes={
                   404: "not-found: no such identification for this key, or the image is not one of its candidates",
                   409: "missing-signature: the query photo is no longer kept, or the enrolled photo was removed"})},
)
def identification_matches(identification_id: RowId, image_id: RowId, caller: IdentifyKey, session: SessionDep,
                           store: StoreDep) -> Response:
    """The verified matches of one candidate, drawn: a line per match between the query photo and
    the candidate's enrolled photo. Their number is in the `X-Barkid-Matches` header."""
    row = _visible(session, identification_id, caller)
    candidate = next((c for c in row.result.get("candidates", []) if c.get("image_id") == image_id), None)
    if candidate is None:
        raise UnknownResource(f"image {image_id} is not a candidate of identification {identification_id}")
    image = session.get(ImageRecord, image_id)
    if image is None or not image.path:
        raise MissingSignature(f"image {image_id} was removed since, or has no stored photo")
    png = identification_matches_png(store, row, image_id, store.data_dir / image.path)
    count = len(candidate.get("matches", []))
    return Response(png, media_type="image/png", headers={"X-Barkid-Matches": str(count)})


@router.get("/trees/{tree_id}/identifications", response_model=TreeSightingList,
            operation_id="listTreeIdentifications",
            responses={200: {"headers": LINK_HEADER}, **problems(401, 404, 422, 503)})
def list_tree_identifications(
    tree_id: RowId, caller: LookupKey, session: SessionDep, request: Request, response: Response,
    cursor: Annotated[str | None, CURSOR] = None,
    limit: Annotated[int, Query(ge=1, le=200, description="Sightings per page")] = 50,
) -> TreeSightingList:
    """The tree's sightings, newest first: kept identifications in which it reached the threshold,
    whether each named it, and whether it was ambiguous. A key sees the identifications it asked
    for; an admin key sees all."""
    if find_tree(session, tree_id) is None:
        raise not_found("tree", tree_id)
    scope = cursor_scope("tree-identifications", tree_id)
    before = read_cursor(cursor, scope)
    key_id = None if caller.role >= Role.admin else caller.key_id
    found, more_before = sightings_of(session, tree_id, key_id, before, limit)
    next_cursor = next_page(request, response, scope, more_before) if more_before is not None else None
    return TreeSightingList(tree_id=tree_id, next_cursor=next_cursor, sightings=[
        TreeSighting(identification_id=s.identification_id, time=s.time, score=s.score, answer=s.answer,
                     ambiguous=s.ambiguous, image_id=s.image_id, photo_kept=s.photo_kept) for s in found])
