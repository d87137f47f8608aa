"""Trees, their surfaces and the surfaces' photos: create, read, edit, delete.

A tree has surfaces (framed bark areas); a surface has photos (images), each enrolled with its
signature. Writes need an `enroll` key, deletes an `admin` key, reads any key. Every write is
answered 2xx only after its transaction committed; a request with one bad photo writes nothing.
A tree's answers carry its `ETag`; an edit (PATCH, a JSON merge patch) needs it in `If-Match`.
Lists are paged by an opaque cursor (`next_cursor`, and a `Link: rel="next"` header).
"""

from __future__ import annotations

import mimetypes
from datetime import UTC, datetime
from typing import Annotated

import cv2
import numpy as np
from fastapi import APIRouter, Body, File, Form, Header, Query, Request, Response, UploadFile
from fastapi.responses import FileResponse, JSONResponse

from app.deps import AdminKey, EnrollKey, IdentifierDep, LookupKey, MetricsDep, SessionDep, SettingsDep, StoreDep
from app.problems import PreconditionRequired, not_found, problems
from app.routes.common import AnswerWithWrite, check_photos, enroll_all, image_out, surface_out, tree_out
from app.routes.pages import CURSOR, LINK_HEADER, cursor_scope, next_page, read_cursor
from app.schemas import (
    MAX_ROW_ID,
    NO_NUL,
    Deleted,
    ImageDetail,
    ImageList,
    ImagesAdded,
    IsoDateTime,
    RowId,
    SurfaceCreated,
    SurfaceDetail,
    TreeCreate,
    TreeDetail,
    TreeList,
    TreeOut,
    TreePatch,
)
from app.signature_slot import SignatureSlot
from indexer.core.imageio import ACCEPTED_FORMATS, ImageError, decode_image, encode_jpeg
from indexer.serving.catalogue_edits import create_tree as create_tree_row
from indexer.serving.catalogue_edits import update_tree as update_tree_row
from indexer.serving.catalogue_queries import (
    TreeFilter,
    find_image,
    find_surface,
    find_tree,
    image_signatures,
    images_by_id,
    images_of,
    images_page,
    surface_counts,
    surfaces_of,
    tree_counts,
)
from indexer.serving.catalogue_queries import list_trees as list_tree_rows
from indexer.serving.enrollment import NewSurface
from indexer.serving.errors import AlreadyExists
from indexer.store.schema import Tree

router = APIRouter(prefix="/v1", tags=["catalogue"])

READ_ERRORS = problems(401, 404, 422, 503)  # every key may read: no 403
DELETE_ERRORS = problems(401, 403, 404, 422, 503)
PHOTO_ERRORS = problems(400, 401, 403, 404, 409, 413, 415, 422, 503, 507, notes={
    409: "duplicate-image (with `existing_image_id` and `surface_id`: the photo is enrolled on this surface, or on "
         "another one without allow_duplicate), already-exists (the label) or idempotency-key-in-flight",
})
ETAG_HEADER = {"ETag": {"description": "The tree's version, for If-Match", "schema": {"type": "string"}}}
# OpenAPI links: where the id of a created resource can be used next (stateful clients and tests).
TREE_EDIT_LINKS = {
    "updateTree": {"operationId": "updateTree", "parameters": {"tree_id": "$response.body#/id",
                                                               "header.If-Match": "$response.header.ETag"}},
}
TREE_LINKS = {
    "getTree": {"operationId": "getTree", "parameters": {"tree_id": "$response.body#/id"}},
    "createSurface": {"operationId": "createSurface", "parameters": {"tree_id": "$response.body#/id"}},
    "deleteTree": {"operationId": "deleteTree", "parameters": {"tree_id": "$response.body#/id"}},
}
SURFACE_LINKS = {
    "getSurface": {"operationId": "getSurface", "parameters": {"surface_id": "$response.body#/id"}},
    "addImages": {"operationId": "addImages", "parameters": {"surface_id": "$response.body#/id"}},
    "deleteSurface": {"operationId": "deleteSurface", "parameters": {"surface_id": "$response.body#/id"}},
}
IMAGE_LINKS = {
    "getImage": {"operationId": "getImage", "parameters": {"image_id": "$response.body#/images/0/id"}},
    "deleteImage": {"operationId": "deleteImage", "parameters": {"image_id": "$response.body#/images/0/id"}},
}
# `near`: latitude (-90 .. 90), longitude (-180 .. 180) and a radius in km, comma-separated.
_LATITUDE = r"-?(90(\.0+)?|[1-8]?[0-9](\.[0-9]+)?)"
_LONGITUDE = r"-?(180(\.0+)?|(1[0-7][0-9]|[1-9]?[0-9])(\.[0-9]+)?)"
NEAR_PATTERN = rf"^{_LATITUDE},{_LONGITUDE},[0-9]{{1,5}}(\.[0-9]+)?$"
MAX_PAGE = 1000
PHOTO_TYPES = ("image/jpeg", "image/png", "image/webp", "image/heic", "image/heif")
LIMIT = Query(ge=1, le=MAX_PAGE, description="Items per page")
ALLOW_DUPLICATE = ("Accept photos whose bytes are already enrolled on another surface (else 409 duplicate-image); "
                   "as a form field or a query parameter")
PHOTOS = File(description=f"One or more bark photos of this surface ({ACCEPTED_FORMATS}; each ≤ 20 MB and 40 MP)")


# ---------------------------------------------------------------------------------------- trees


@router.post("/trees", status_code=201, response_model=TreeOut, operation_id="createTree",
             responses={201: {"links": TREE_LINKS}, **problems(400, 401, 403, 409, 413, 422, 503, notes={
                 400: "bad-request: only one of latitude and longitude", 409: "already-exists: the external_ref"})})
def create_tree(body: TreeCreate, caller: EnrollKey, store: StoreDep, request: Request) -> JSONResponse:
    """Create a tree. `external_ref` must be new; give both latitude and longitude or neither."""
    # The answer commits with the tree: a retry after any crash replays it or creates the tree.
    answer = AnswerWithWrite(request, 201, lambda session, tree: tree_out(tree, (0, 0)),
                             headers=lambda tree: {"ETag": etag_of(tree), "Location": f"/v1/trees/{tree.id}"})
    create_tree_row(store, body.external_ref, species=body.species, latitude=body.latitude,
                    longitude=body.longitude, metadata=body.metadata, on_commit=answer.record)
    return answer.response


@router.get("/trees", response_model=TreeList, operation_id="listTrees",
            responses={200: {"headers": LINK_HEADER}, **problems(401, 422, 503, notes={
                422: "validation-error (a malformed filter) or invalid-cursor"})})
def list_trees(
    caller: LookupKey,
    session: SessionDep,
    request: Request,
    response: Response,
    external_ref: Annotated[str | None, Query(pattern=NO_NUL, description="Only the tree with this external_ref")] = None,
    species: Annotated[str | None, Query(max_length=200, pattern=NO_NUL, description="Only trees of this species "
                                         "(exact)")] = None,
    near: Annotated[str | None, Query(pattern=NEAR_PATTERN, description="`lat,lon,km`: only located trees within "
                                      "km of (lat, lon), WGS84 degrees", examples=["46.8,-71.22,5"])] = None,
    updated_since: Annotated[IsoDateTime | None, Query(description="ISO 8601; only trees whose fields changed at or "
                                                    "after it (UTC when it has no offset)")] = None,
    cursor: Annotated[str | None, CURSOR] = None,
    limit: Annotated[int, LIMIT] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID, deprecated=True,
                                 description="Deprecated: page with `cursor`. Trees skipped (after the cursor)")] = 0,
) -> TreeList:
    """List trees, oldest first, with their surface and photo counts, a page at a time."""
    filters = TreeFilter(external_ref=external_ref, species=species, near=_near(near),
                         updated_since=None if updated_since is None else _as_utc(updated_since))
    scope = cursor_scope("trees", external_ref, species, near, updated_since and _as_utc(updated_since).isoformat())
    after = read_cursor(cursor, scope) or 0
    total, trees, more = list_tree_rows(session, filters, after_id=after, offset=offset, limit=limit)
    counts = tree_counts(session, [t.id for t in trees])
    next_cursor = next_page(request, response, scope, trees[-1].id) if more else None
    return TreeList(total=total, trees=[tree_out(t, counts[t.id]) for t in trees], next_cursor=next_cursor)


@router.get("/trees/{tree_id}", response_model=TreeDetail, operation_id="getTree",
            responses={200: {"headers": ETAG_HEADER, "links": TREE_EDIT_LINKS}, **READ_ERRORS})
def get_tree(tree_id: RowId, caller: LookupKey, session: SessionDep, response: Response) -> TreeDetail:
    """One tree with its surfaces; its `ETag` names the version of the tree's own fields."""
    tree = find_tree(session, tree_id)
    if tree is None:
        raise not_found("tree", tree_id)
    response.headers["ETag"] = etag_of(tree)
    surfaces = surfaces_of(session, tree_id)
    per_surface = surface_counts(session, [s.id for s in surfaces])
    base = tree_out(tree, (len(surfaces), sum(per_surface.values())))
    return TreeDetail(**base.model_dump(), surfaces=[surface_out(s, per_surface.get(s.id, 0)) for s in surfaces])


@router.patch(
    "/trees/{tree_id}", response_model=TreeOut, operation_id="updateTree",
    responses={200: {"headers": ETAG_HEADER}, **problems(400, 401, 403, 404, 409, 412, 413, 422, 428, 503, notes={
        400: "bad-request: a field that cannot be changed", 409: "already-exists: the external_ref",
        412: "precondition-failed: If-Match is not the tree's current ETag (read the tree again)",
        428: "precondition-required: no If-Match"})},
    openapi_extra={"parameters": [{
        "name": "If-Match", "in": "header", "required": True, "schema": {"type": "string", "maxLength": 200},
        "description": "The tree's ETag (from GET, POST or a previous PATCH), or `*`", "example": '"tree-5-v1-ldt5g1x0a8"'}]},
)
def update_tree(
    tree_id: RowId,
    body: Annotated[TreePatch, Body(media_type="application/merge-patch+json")],
    caller: EnrollKey,
    store: StoreDep,
    response: Response,
    if_match: Annotated[str | None, Header(alias="If-Match", max_length=200, include_in_schema=False)] = None,
) -> TreeOut:
    """Edit a tree's fields with a JSON merge patch (RFC 7396; `application/merge-patch+json` or
    `application/json`), only if it is still the version the client read: `If-Match` with its
    ETag (412 when it changed since, 428 without If-Match). The answer carries the new ETag."""
    if if_match is None:
        raise PreconditionRequired("send If-Match with the tree's ETag (GET /v1/trees/{id} answers it)")
    tags = [t.strip() for t in if_match.split(",")]
    tree = update_tree_row(store, tree_id, body.merge_patch(),
                           if_version=lambda row: "*" in tags or etag_of(row) in tags)
    with store.sessionmaker() as session:
        surfaces = surfaces_of(session, tree_id)
        counts = (len(surfaces), sum(surface_counts(session, [s.id for s in surfaces]).values()))
    response.headers["ETag"] = etag_of(tree)
    return tree_out(tree, counts)


@router.delete("/trees/{tree_id}", response_model=Deleted, operation_id="deleteTree", responses=DELETE_ERRORS)
def delete_tree(tree_id: RowId, caller: AdminKey, identifier: IdentifierDep) -> Deleted:
    """Delete a tree with all its surfaces and photos (database and index). Needs an admin key."""
    removed = identifier.delete_tree(tree_id)
    return Deleted(deleted=f"tree {tree_id}", images_removed=removed)


# ---------------------------------------------------------------------------------------- surfaces


@router.post(
    "/trees/{tree_id}/surfaces",
    status_code=201,
    response_model=SurfaceCreated,
    operation_id="createSurface",
    responses={201: {"links": SURFACE_LINKS}, **PHOTO_ERRORS},
)
def create_surface(
    tree_id: RowId,
    request: Request,
    photos: Annotated[list[UploadFile], PHOTOS],
    caller: EnrollKey,
    identifier: IdentifierDep,
    slot: SignatureSlot,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    label: Annotated[
        str | None,
        Form(max_length=200, pattern=NO_NUL, description="Name of the surface (default: the next frame)",
             examples=["EL-tree-5_frame-2"]),
    ] = None,
    allow_duplicate: Annotated[bool, Form(description=ALLOW_DUPLICATE)] = False,
    allow_duplicate_query: Annotated[bool, Query(alias="allow_duplicate", description=ALLOW_DUPLICATE)] = False,
) -> JSONResponse:
    """Add a surface to a tree, enrolled from one or more photos.

    All photos are checked first; if any is bad nothing is written. If enrolling one fails, the
    surface and the photos already enrolled are removed again. Without `label` the surface is
    named `<external_ref>_frame-<n>`, the next free n, chosen in the transaction that creates it.
    """
    with store.sessionmaker() as session:
        tree = find_tree(session, tree_id)
        if tree is None:
            raise not_found("tree", tree_id)
        if label is not None and label in {s.label for s in surfaces_of(session, tree_id)}:
            raise AlreadyExists(f"tree {tree_id} already has a surface labelled {label!r}")
    checked = check_photos(photos, settings, identifier.maker.conf.max_side, slots=slot,
                           channel=identifier.maker.conf.channel)

    def created(session, image_ids: list[int]) -> SurfaceCreated:
        image_rows = [image_out(i) for i in images_by_id(session, image_ids)]
        surface = find_surface(session, image_rows[0].surface_id)
        return SurfaceCreated(**surface_out(surface, len(image_rows)).model_dump(), external_ref=tree.external_ref,
                              images=image_rows)

    # The surface is committed with its first photo (no crash leaves it without photos), and the
    # answer with them (a retry after any crash replays it or creates the surface whole).
    answer = AnswerWithWrite(request, 201, created)
    enroll_all(identifier, NewSurface(label, tree_id=tree_id), checked, metrics,
               allow_duplicate=allow_duplicate or allow_duplicate_query, answer=answer)
    return answer.response


@router.get("/surfaces/{surface_id}", response_model=SurfaceDetail, operation_id="getSurface",
            responses=READ_ERRORS)
def get_surface(surface_id: RowId, caller: LookupKey, session: SessionDep) -> SurfaceDetail:
    """One surface with its photos."""
    surface = find_surface(session, surface_id)
    if surface is None:
        raise not_found("surface", surface_id)
    images = images_of(session, surface_id)
    return SurfaceDetail(
        **surface_out(surface, len(images)).model_dump(),
        external_ref=surface.tree.external_ref,
        images=[image_out(i) for i in images],
    )


@router.post(
    "/surfaces/{surface_id}/images",
    status_code=201,
    response_model=ImagesAdded,
    operation_id="addImages",
    responses={201: {"links": IMAGE_LINKS}, **PHOTO_ERRORS},
)
def add_images(
    surface_id: RowId,
    request: Request,
    photos: Annotated[list[UploadFile], PHOTOS],
    caller: EnrollKey,
    identifier: IdentifierDep,
    slot: SignatureSlot,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    allow_duplicate: Annotated[bool, Form(description=ALLOW_DUPLICATE)] = False,
    allow_duplicate_query: Annotated[bool, Query(alias="allow_duplicate", description=ALLOW_DUPLICATE)] = False,
) -> JSONResponse:
    """Add photos to a known surface (e.g. new photos as its bark ages). All or nothing."""
    with store.sessionmaker() as session:
        if find_surface(session, surface_id) is None:
            raise not_found("surface", surface_id)
    checked = check_photos(photos, settings, identifier.maker.conf.max_side, slots=slot,
                           channel=identifier.maker.conf.channel)
    answer = AnswerWithWrite(request, 201, lambda session, image_ids: ImagesAdded(
        surface_id=surface_id, images=[image_out(i) for i in images_by_id(session, image_ids)]))
    enroll_all(identifier, surface_id, checked, metrics, allow_duplicate=allow_duplicate or allow_duplicate_query,
               answer=answer)
    return answer.response


@router.get("/surfaces/{surface_id}/images", response_model=ImageList, operation_id="listImages",
            responses={200: {"headers": LINK_HEADER}, **problems(401, 404, 422, 503, notes={
                422: "validation-error or invalid-cursor"})})
def list_images(
    surface_id: RowId,
    caller: LookupKey,
    session: SessionDep,
    request: Request,
    response: Response,
    cursor: Annotated[str | None, CURSOR] = None,
    limit: Annotated[int, LIMIT] = 100,
) -> ImageList:
    """A surface's photos, oldest first, a page at a time."""
    if find_surface(session, surface_id) is None:
        raise not_found("surface", surface_id)
    scope = cursor_scope("images", surface_id)
    images, more = images_page(session, surface_id, after_id=read_cursor(cursor, scope) or 0, limit=limit)
    next_cursor = next_page(request, response, scope, images[-1].id) if more else None
    return ImageList(surface_id=surface_id, images=[image_out(i) for i in images], next_cursor=next_cursor)


@router.delete("/surfaces/{surface_id}", response_model=Deleted, operation_id="deleteSurface",
               responses=DELETE_ERRORS)
def delete_surface(surface_id: RowId, caller: AdminKey, identifier: IdentifierDep) -> Deleted:
    """Delete a surface with its photos (database and index). Needs an admin key."""
    removed = identifier.delete_surface(surface_id)
    return Deleted(deleted=f"surface {surface_id}", images_removed=removed)


# ---------------------------------------------------------------------------------------- images


@router.get("/images/{image_id}", response_model=ImageDetail, operation_id="getImage", responses=READ_ERRORS)
def get_image(image_id: RowId, caller: LookupKey, session: SessionDep) -> ImageDetail:
    """One enrolled photo: size, hash, where it belongs and its signatures."""
    image = find_image(session, image_id)
    if image is None:
        raise not_found("image", image_id)
    surface = image.surface
    return ImageDetail(
        **image_out(image).model_dump(),
        tree_id=surface.tree_id,
        external_ref=surface.tree.external_ref,
        surface_label=surface.label,
        signatures=[{"descriptor_model": m, "vocabulary_version": v, "keypoints": n}
                    for m, v, n in image_signatures(session, image_id)],
    )


THUMBNAIL_SIDES = (32, 2048)
THUMBNAIL_MAX_AGE = 86400  # s; a photo's bytes never change under its id (content-addressed)


@router.get(
    "/images/{image_id}/photo", response_class=FileResponse, operation_id="getImagePhoto",
    responses={200: {"content": {t: {"schema": {"type": "string", "format": "binary"}} for t in PHOTO_TYPES},
                     "description": "The enrolled photo's bytes as uploaded; with `max_side` a JPEG whose "
                                    "long side is at most that",
                     "headers": {"ETag": {"description": "The photo's sha256 (with the size when reduced)",
                                          "schema": {"type": "string"}},
                                 "Cache-Control": {"description": "private, max-age", "schema": {"type": "string"}}}},
               304: {"description": "Not modified: If-None-Match names the current ETag"},
               **problems(401, 404, 422, 503, notes={404: "not-found: unknown image, or its stored photo is gone",
                                                     422: "validation-error: `max_side` out of range"})},
)
def get_image_photo(
    image_id: RowId, caller: LookupKey, session: SessionDep, store: StoreDep,
    max_side: Annotated[int | None, Query(ge=THUMBNAIL_SIDES[0], le=THUMBNAIL_SIDES[1],
                                          description="Answer a JPEG thumbnail whose long side is at most "
                                                      "this (pixels); without it the stored bytes")] = None,
    if_none_match: Annotated[str | None, Header(max_length=200, include_in_schema=False)] = None,
) -> Response:
    """The stored bytes of an enrolled photo, with their content type, or a reduced JPEG of it
    (`max_side`) for lists and previews: a reduced decode keeps a thumbnail of a large photo cheap."""
    image = find_image(session, image_id)
    if image is None:
        raise not_found("image", image_id)
    path = store.data_dir / image.path if image.path else None
    if path is None or not path.is_file():
        raise not_found("stored photo of image", image_id)
    etag = f'"{image.sha256}"' if max_side is None else f'"{image.sha256}-{max_side}"'
    headers = {"ETag": etag, "Cache-Control": f"private, max-age={THUMBNAIL_MAX_AGE}"}
    if if_none_match is not None and etag in {tag.strip() for tag in if_none_match.split(",")}:
        return Response(status_code=304, headers=headers)
    if max_side is None:
        return FileResponse(path, media_type=_photo_type(path.name), headers=headers)
    try:
        thumbnail = encode_jpeg(fit_long_side(decode_image(path.read_bytes(), name=path.name, max_side=max_side),
                                              max_side), quality=85)
    except ImageError:
        raise not_found("decodable stored photo of image", image_id) from None
    return Response(thumbnail, media_type="image/jpeg", headers=headers)


def fit_long_side(image: np.ndarray, max_side: int) -> np.ndarray:
    """(H, W, 3) -> the same picture scaled down so that max(H, W) <= max_side (never up)."""
    height, width = image.shape[:2]
    scale = max_side / max(height, width)
    if scale >= 1:
        return np.asarray(image)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(np.asarray(image), size, interpolation=cv2.INTER_AREA)


@router.delete("/images/{image_id}", response_model=Deleted, operation_id="deleteImage", responses=DELETE_ERRORS)
def delete_image(image_id: RowId, caller: AdminKey, identifier: IdentifierDep) -> Deleted:
    """Delete one photo (database and index). Needs an admin key."""
    removed = identifier.delete_images([image_id])
    if removed == 0:
        raise not_found("image", image_id)
    return Deleted(deleted=f"image {image_id}", images_removed=removed)


@router.get(
    "/images/{image_id}/matches",
    response_class=Response,
    operation_id="getImageMatches",
    responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": "The two photos side by side"},
               **problems(401, 404, 409, 422, 503, notes={409: "missing-signature: no signature or no stored photo"})},
)
def image_matches(
    image_id: RowId,
    against: Annotated[RowId, Query(description="The other enrolled image")],
    caller: LookupKey,
    identifier: IdentifierDep,
) -> Response:
    """A PNG of the geometrically verified matches between two enrolled photos (lines between them).

    The number of matches is in the `X-Barkid-Matches` header.
    """
    matches = identifier.image_matches(image_id, against)
    return Response(matches.png, media_type="image/png", headers={"X-Barkid-Matches": str(matches.count)})


# ---------------------------------------------------------------------------------------- helpers


def _photo_type(name: str) -> str:
    """The content type of a stored photo by its extension (the store names files by their format)."""
    suffix = name.rsplit(".", 1)[-1].lower()
    if suffix in ("heic", "heif"):
        return f"image/{suffix}"
    return mimetypes.guess_type(name)[0] or "application/octet-stream"


def etag_of(tree: Tree) -> str:
    """The strong ETag of a tree's fields: its id, version and creation instant (microseconds
    since 1970, base 36), so that no tree created later ever answers to a deleted tree's ETag, even
    where an id was given again (a database restored from before migration 0007)."""
    created = int(_as_utc(tree.created).timestamp() * 1_000_000) if tree.created is not None else 0
    return f'"tree-{tree.id}-v{tree.version or 1}-{_base36(created)}"'


def _base36(number: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    out = ""
    while True:
        number, digit = divmod(number, 36)
        out = digits[digit] + out
        if number == 0:
            return out


def _as_utc(moment: datetime) -> datetime:
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)


def _near(near: str | None) -> tuple[float, float, float] | None:
    if near is None:
        return None
    lat, lon, km = (float(part) for part in near.split(","))
    return lat, lon, km
