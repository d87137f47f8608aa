"""Trees, their surfaces and the surfaces' photos: create, read, delete.

A tree has surfaces (framed bark areas); a surface has photos (images), each enrolled with its
signature. Writes need an `enroll` key, deletes an `admin` key, reads any key. Every write is
answered 2xx only after its transaction committed; a request with one bad photo writes nothing.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, Form, Query, Response, UploadFile

from app.admission import SignatureSlot
from app.deps import AdminKey, EnrollKey, IdentifierDep, LookupKey, MetricsDep, SessionDep, SettingsDep, StoreDep
from app.errors import not_found, problems
from app.routes.common import check_photos, enroll_all, image_out, surface_out, tree_out
from app.schemas import (
    MAX_ROW_ID,
    NO_NUL,
    Deleted,
    ImageDetail,
    ImagesAdded,
    RowId,
    SurfaceCreated,
    SurfaceDetail,
    TreeCreate,
    TreeDetail,
    TreeList,
    TreeOut,
)
from indexer.core.imageio import ACCEPTED_FORMATS
from indexer.serving.catalogue import create_tree as create_tree_row
from indexer.serving.catalogue import new_surface_label
from indexer.serving.enrollment import NewSurface
from indexer.serving.catalogue_queries import (
    find_image,
    find_surface,
    find_tree,
    image_signatures,
    images_by_id,
    images_of,
    list_trees as list_tree_rows,
    surface_counts,
    surface_labels,
    surfaces_of,
    tree_counts,
)

router = APIRouter(prefix="/v1", tags=["catalogue"])

READ_ERRORS = problems(401, 404, 422, 503)  # every key may read: no 403
DELETE_ERRORS = problems(401, 403, 404, 422, 503)
PHOTO_ERRORS = problems(400, 401, 403, 404, 409, 413, 415, 422, 503, 507, notes={
    409: "duplicate-image (with `existing_image_id`) or already-exists (the label)",
})
# OpenAPI links: where the id of a created resource can be used next (stateful clients and tests).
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
PHOTOS = File(description=f"One or more bark photos of this surface ({ACCEPTED_FORMATS}; each ≤ 20 MB and 40 MP)")


# ---------------------------------------------------------------------------------------- trees


@router.post("/trees", status_code=201, response_model=TreeOut, operation_id="createTree",
             responses={201: {"links": TREE_LINKS}, **problems(400, 401, 403, 409, 413, 422, 503, notes={
                 400: "bad-request: only one of latitude and longitude", 409: "already-exists: the external_ref"})})
def create_tree(body: TreeCreate, caller: EnrollKey, store: StoreDep) -> TreeOut:
    """Create a tree. `external_ref` must be new; give both latitude and longitude or neither."""
    tree = create_tree_row(store, body.external_ref, species=body.species, latitude=body.latitude,
                           longitude=body.longitude, metadata=body.metadata)
    return tree_out(tree, (0, 0))


@router.get("/trees", response_model=TreeList, operation_id="listTrees", responses=problems(401, 422, 503))
def list_trees(
    caller: LookupKey,
    session: SessionDep,
    external_ref: Annotated[str | None, Query(pattern=NO_NUL, description="Only the tree with this external_ref")] = None,
    offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> TreeList:
    """List trees, oldest first, with their surface and photo counts."""
    total, trees = list_tree_rows(session, external_ref=external_ref, offset=offset, limit=limit)
    counts = tree_counts(session, [t.id for t in trees])
    return TreeList(total=total, trees=[tree_out(t, counts[t.id]) for t in trees])


@router.get("/trees/{tree_id}", response_model=TreeDetail, operation_id="getTree", responses=READ_ERRORS)
def get_tree(tree_id: RowId, caller: LookupKey, session: SessionDep) -> TreeDetail:
    """One tree with its surfaces."""
    tree = find_tree(session, tree_id)
    if tree is None:
        raise not_found("tree", tree_id)
    surfaces = surfaces_of(session, tree_id)
    per_surface = surface_counts(session, [s.id for s in surfaces])
    base = tree_out(tree, (len(surfaces), sum(per_surface.values())))
    return TreeDetail(**base.model_dump(), surfaces=[surface_out(s, per_surface.get(s.id, 0)) for s in surfaces])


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
) -> SurfaceCreated:
    """Add a surface to a tree, enrolled from one or more photos.

    All photos are checked first; if any is bad nothing is written. If enrolling one fails, the
    surface and the photos already enrolled are removed again.
    """
    with store.sessionmaker() as session:
        tree = find_tree(session, tree_id)
        if tree is None:
            raise not_found("tree", tree_id)
        label = new_surface_label(tree, label, surface_labels(session, tree_id))
    checked = check_photos(photos, settings, identifier.maker.conf.max_side)
    # The surface is committed with its first photo: no crash leaves it without photos.
    image_ids = enroll_all(identifier, NewSurface(label, tree_id=tree_id), checked, metrics)
    with store.sessionmaker() as session:
        image_rows = [image_out(i) for i in images_by_id(session, image_ids)]
        surface = find_surface(session, image_rows[0].surface_id)
    return SurfaceCreated(
        **surface_out(surface, len(image_rows)).model_dump(), external_ref=tree.external_ref, images=image_rows
    )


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
    photos: Annotated[list[UploadFile], PHOTOS],
    caller: EnrollKey,
    identifier: IdentifierDep,
    slot: SignatureSlot,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> ImagesAdded:
    """Add photos to a known surface (e.g. new photos as its bark ages). All or nothing."""
    with store.sessionmaker() as session:
        if find_surface(session, surface_id) is None:
            raise not_found("surface", surface_id)
    checked = check_photos(photos, settings, identifier.maker.conf.max_side)
    image_ids = enroll_all(identifier, surface_id, checked, metrics)
    with store.sessionmaker() as session:
        return ImagesAdded(surface_id=surface_id, images=[image_out(i) for i in images_by_id(session, image_ids)])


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
