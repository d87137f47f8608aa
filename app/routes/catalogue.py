"""Trees, their surfaces and the surfaces' photos: create, read, delete.

A tree has surfaces (framed bark areas); a surface has photos (images), each enrolled with its
signature. Writes need an `enroll` key, deletes an `admin` key, reads any key. Every write is
answered 2xx only after its transaction committed; a request with one bad photo writes nothing.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, File, Form, HTTPException, Query, Response, UploadFile
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from app.deps import AdminKey, EnrollKey, IdentifierDep, IdentifyKey, MetricsDep, SessionDep, SettingsDep, StoreDep
from app.errors import ErrorResponse, not_found
from app.routes.common import (
    check_photos,
    enroll_all,
    image_out,
    surface_counts,
    surface_out,
    tree_counts,
    tree_out,
)
from app.schemas import (
    Deleted,
    ImageDetail,
    ImagesAdded,
    SurfaceCreated,
    SurfaceDetail,
    TreeCreate,
    TreeDetail,
    TreeList,
    TreeOut,
)
from indexer.serving.identifier import draw_matches, validate_location
from indexer.core.imageio import read_image
from indexer.core.matching import geometric_verification
from indexer.store.blobs import decode_descriptors, decode_keypoints
from indexer.store.schema import ImageRecord, SignatureRecord, Surface, Tree

router = APIRouter(prefix="/v1", tags=["catalogue"])

AUTH = {
    401: {"model": ErrorResponse, "description": "Missing or unknown API key"},
    403: {"model": ErrorResponse, "description": "The key's role is too low"},
}
NOT_FOUND = {404: {"model": ErrorResponse, "description": "Unknown id"}}
PHOTO_ERRORS = {
    400: {"model": ErrorResponse, "description": "Empty, truncated, non-image or repeated photo"},
    409: {"model": ErrorResponse, "description": "The photo or label already exists"},
    413: {"model": ErrorResponse, "description": "A photo over 20 MB or 40 megapixels, or too many photos"},
}
PHOTOS = File(description="One or more bark photos of this surface (JPEG or PNG, each ≤ 20 MB and 40 MP)")


# ---------------------------------------------------------------------------------------- trees


@router.post("/trees", status_code=201, response_model=TreeOut, responses={**AUTH, 409: {"model": ErrorResponse}})
def create_tree(body: TreeCreate, caller: EnrollKey, store: StoreDep) -> TreeOut:
    """Create a tree. `external_ref` must be new; give both latitude and longitude or neither."""
    validate_location(body.latitude, body.longitude)
    try:
        with store.session() as session:
            if session.scalars(select(Tree.id).where(Tree.external_ref == body.external_ref)).first() is not None:
                raise HTTPException(409, f"a tree with external_ref {body.external_ref!r} already exists")
            tree = Tree(
                external_ref=body.external_ref,
                species=body.species,
                latitude=body.latitude,
                longitude=body.longitude,
                metadata_=body.metadata,
            )
            session.add(tree)
            session.flush()
    except IntegrityError:  # created concurrently
        raise HTTPException(409, f"a tree with external_ref {body.external_ref!r} already exists") from None
    return tree_out(tree, (0, 0))


@router.get("/trees", response_model=TreeList, responses=AUTH)
def list_trees(
    caller: IdentifyKey,
    session: SessionDep,
    external_ref: Annotated[str | None, Query(description="Only the tree with this external_ref")] = None,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> TreeList:
    """List trees, oldest first, with their surface and photo counts."""
    query = select(Tree)
    if external_ref is not None:
        query = query.where(Tree.external_ref == external_ref)
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    trees = session.scalars(query.order_by(Tree.id).offset(offset).limit(limit)).all()
    counts = tree_counts(session, [t.id for t in trees])
    return TreeList(total=int(total), trees=[tree_out(t, counts[t.id]) for t in trees])


@router.get("/trees/{tree_id}", response_model=TreeDetail, responses={**AUTH, **NOT_FOUND})
def get_tree(tree_id: int, caller: IdentifyKey, session: SessionDep) -> TreeDetail:
    """One tree with its surfaces."""
    tree = session.get(Tree, tree_id)
    if tree is None:
        raise not_found("tree", tree_id)
    surfaces = session.scalars(select(Surface).where(Surface.tree_id == tree_id).order_by(Surface.id)).all()
    per_surface = surface_counts(session, [s.id for s in surfaces])
    base = tree_out(tree, (len(surfaces), sum(per_surface.values())))
    return TreeDetail(**base.model_dump(), surfaces=[surface_out(s, per_surface.get(s.id, 0)) for s in surfaces])


@router.delete("/trees/{tree_id}", response_model=Deleted, responses={**AUTH, **NOT_FOUND})
def delete_tree(tree_id: int, caller: AdminKey, identifier: IdentifierDep) -> Deleted:
    """Delete a tree with all its surfaces and photos (database and index). Needs an admin key."""
    removed = identifier.delete_tree(tree_id)
    return Deleted(deleted=f"tree {tree_id}", images_removed=removed)


# ---------------------------------------------------------------------------------------- surfaces


@router.post(
    "/trees/{tree_id}/surfaces",
    status_code=201,
    response_model=SurfaceCreated,
    responses={**AUTH, **NOT_FOUND, **PHOTO_ERRORS},
)
def create_surface(
    tree_id: int,
    photos: Annotated[list[UploadFile], PHOTOS],
    caller: EnrollKey,
    identifier: IdentifierDep,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    label: Annotated[
        str | None,
        Form(max_length=200, description="Name of the surface, e.g. EL-tree-5_frame-2 (default: next frame)"),
    ] = None,
) -> SurfaceCreated:
    """Add a surface to a tree, enrolled from one or more photos.

    All photos are checked first; if any is bad nothing is written. If enrolling one fails, the
    surface and the photos already enrolled are removed again.
    """
    with store.sessionmaker() as session:
        tree = session.get(Tree, tree_id)
        if tree is None:
            raise not_found("tree", tree_id)
        existing = set(session.scalars(select(Surface.label).where(Surface.tree_id == tree_id)).all())
    if label is not None and label in existing:
        raise HTTPException(409, f"tree {tree_id} already has a surface labelled {label!r}")
    checked = check_photos(photos, settings)
    if label is None:
        number = len(existing) + 1
        while f"{tree.external_ref}_frame-{number}" in existing:
            number += 1
        label = f"{tree.external_ref}_frame-{number}"
    with store.session() as session:
        surface = Surface(tree_id=tree_id, label=label)
        session.add(surface)
        session.flush()
    try:
        image_ids = enroll_all(identifier, surface.id, checked, metrics)
    except BaseException:
        identifier.delete_surface(surface.id)
        raise
    with store.sessionmaker() as session:
        images = session.scalars(select(ImageRecord).where(ImageRecord.id.in_(image_ids)).order_by(ImageRecord.id))
        image_rows = [image_out(i) for i in images]
    return SurfaceCreated(
        **surface_out(surface, len(image_rows)).model_dump(), external_ref=tree.external_ref, images=image_rows
    )


@router.get("/surfaces/{surface_id}", response_model=SurfaceDetail, responses={**AUTH, **NOT_FOUND})
def get_surface(surface_id: int, caller: IdentifyKey, session: SessionDep) -> SurfaceDetail:
    """One surface with its photos."""
    surface = session.get(Surface, surface_id)
    if surface is None:
        raise not_found("surface", surface_id)
    images = session.scalars(
        select(ImageRecord).where(ImageRecord.surface_id == surface_id).order_by(ImageRecord.id)
    ).all()
    return SurfaceDetail(
        **surface_out(surface, len(images)).model_dump(),
        external_ref=surface.tree.external_ref,
        images=[image_out(i) for i in images],
    )


@router.post(
    "/surfaces/{surface_id}/images",
    status_code=201,
    response_model=ImagesAdded,
    responses={**AUTH, **NOT_FOUND, **PHOTO_ERRORS},
)
def add_images(
    surface_id: int,
    photos: Annotated[list[UploadFile], PHOTOS],
    caller: EnrollKey,
    identifier: IdentifierDep,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
) -> ImagesAdded:
    """Add photos to a known surface (e.g. new photos as its bark ages). All or nothing."""
    with store.sessionmaker() as session:
        if session.get(Surface, surface_id) is None:
            raise not_found("surface", surface_id)
    checked = check_photos(photos, settings)
    image_ids = enroll_all(identifier, surface_id, checked, metrics)
    with store.sessionmaker() as session:
        images = session.scalars(select(ImageRecord).where(ImageRecord.id.in_(image_ids)).order_by(ImageRecord.id))
        return ImagesAdded(surface_id=surface_id, images=[image_out(i) for i in images])


@router.delete("/surfaces/{surface_id}", response_model=Deleted, responses={**AUTH, **NOT_FOUND})
def delete_surface(surface_id: int, caller: AdminKey, identifier: IdentifierDep) -> Deleted:
    """Delete a surface with its photos (database and index). Needs an admin key."""
    removed = identifier.delete_surface(surface_id)
    return Deleted(deleted=f"surface {surface_id}", images_removed=removed)


# ---------------------------------------------------------------------------------------- images


@router.get("/images/{image_id}", response_model=ImageDetail, responses={**AUTH, **NOT_FOUND})
def get_image(image_id: int, caller: IdentifyKey, session: SessionDep) -> ImageDetail:
    """One enrolled photo: size, hash, where it belongs and its signatures."""
    image = session.get(ImageRecord, image_id)
    if image is None:
        raise not_found("image", image_id)
    signatures = session.execute(
        select(SignatureRecord.descriptor_model, SignatureRecord.vocabulary_version, SignatureRecord.n).where(
            SignatureRecord.image_id == image_id
        )
    ).all()
    surface = image.surface
    return ImageDetail(
        **image_out(image).model_dump(),
        tree_id=surface.tree_id,
        external_ref=surface.tree.external_ref,
        surface_label=surface.label,
        signatures=[{"descriptor_model": m, "vocabulary_version": v, "keypoints": n} for m, v, n in signatures],
    )


@router.delete("/images/{image_id}", response_model=Deleted, responses={**AUTH, **NOT_FOUND})
def delete_image(image_id: int, caller: AdminKey, identifier: IdentifierDep, session: SessionDep) -> Deleted:
    """Delete one photo (database and index). Needs an admin key."""
    if session.get(ImageRecord, image_id) is None:
        raise not_found("image", image_id)
    session.rollback()  # end the read transaction before the write
    removed = identifier.delete_images([image_id])
    if removed == 0:
        raise not_found("image", image_id)
    return Deleted(deleted=f"image {image_id}", images_removed=removed)


@router.get(
    "/images/{image_id}/matches",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "The two photos side by side"}, **AUTH, **NOT_FOUND},
)
def image_matches(
    image_id: int,
    against: Annotated[int, Query(description="The other enrolled image")],
    caller: IdentifyKey,
    identifier: IdentifierDep,
    session: SessionDep,
) -> Response:
    """A PNG of the geometrically verified matches between two enrolled photos (lines between them).

    The number of matches is in the `X-Barkid-Matches` header.
    """
    records = {}
    for ident in (image_id, against):
        record = session.get(ImageRecord, ident)
        if record is None:
            raise not_found("image", ident)
        signature = session.scalars(
            select(SignatureRecord).where(
                SignatureRecord.image_id == ident, SignatureRecord.descriptor_model == identifier.descriptor_model
            )
        ).first()
        if signature is None or not record.path:
            raise HTTPException(409, f"image {ident} has no signature for {identifier.descriptor_model} or no photo")
        records[ident] = (record, signature)
    (rec_a, sig_a), (rec_b, sig_b) = records[image_id], records[against]
    # Thin adapter until the indexer offers matches between two enrolled images.
    kp_a, kp_b = decode_keypoints(sig_a.keypoints, sig_a.n), decode_keypoints(sig_b.keypoints, sig_b.n)
    desc_a = decode_descriptors(sig_a.descriptor_rows, sig_a.descriptor_cols, sig_a.descriptor_dtype, sig_a.descriptors)
    desc_b = decode_descriptors(sig_b.descriptor_rows, sig_b.descriptor_cols, sig_b.descriptor_dtype, sig_b.descriptors)
    found = geometric_verification(kp_a, desc_a, kp_b, desc_b, identifier.gv_alpha, identifier.gv_rho, True)
    pairs = found.pairs
    coords = np.concatenate([kp_a[pairs[:, 0], :2], kp_b[pairs[:, 1], :2]], axis=1) if len(pairs) else np.zeros((0, 4))
    photo_a = read_image(identifier.store.data_dir / rec_a.path)
    photo_b = read_image(identifier.store.data_dir / rec_b.path)
    png = draw_matches(photo_a, photo_b, coords)
    return Response(png, media_type="image/png", headers={"X-Barkid-Matches": str(len(pairs))})
