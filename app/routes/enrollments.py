"""Bulk enrollment: POST many photos or a Bark-Id zip, get a job; poll the job for progress."""

from __future__ import annotations

import shutil
from pathlib import Path, PurePosixPath
from typing import Annotated

from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.responses import JSONResponse
from sqlalchemy.orm import Session

from app.deps import EnrollKey, IdentifierDep, ServiceDep, SessionDep
from app.errors import BadArchive, BadRequest, PhotoTooLarge, TooManyPhotos, not_found, problems
from app.jobs import StagedPhoto, new_staging_dir
from app.schemas import NO_NUL, EnrollmentItemOut, EnrollmentJobOut, RowId
from app.uploads import check_bark_id_zip, extract_member, human_bytes, safe_file_name
from indexer.core.files import write_durable
from indexer.core.imageio import ImageError
from indexer.core.naming import surface_to_tree_ref
from indexer.serving.catalogue_queries import find_surface
from indexer.serving.enrollment_jobs import find_job, job_counts, job_items
from indexer.store.schema import EnrollmentJob

router = APIRouter(prefix="/v1", tags=["bulk enrollment"])

CREATE_ERRORS = problems(400, 401, 403, 404, 413, 422, 503, 507, notes={
    400: "bad-request (no photos, no way to tell where a photo goes), bad-photo (empty) or bad-archive",
    404: "not-found: unknown surface_id",
    413: "request-too-large, photo-too-large or too-many-photos",
})
JOB_LINKS = {"getEnrollment": {"operationId": "getEnrollment", "parameters": {"job_id": "$response.body#/id"}}}


def job_out(session: Session, job: EnrollmentJob, with_items: bool) -> EnrollmentJobOut:
    """A job with its counts by status, progress and (with `with_items`) every file's outcome."""
    counts = job_counts(session, job.id)
    done, failed = counts.get("done", 0), counts.get("failed", 0)
    items = None
    if with_items:
        items = [EnrollmentItemOut(id=i.id, file_name=i.file_name, status=i.status, error=i.error,
                                   tree_ref=i.tree_ref, surface_label=i.surface_label, surface_id=i.surface_id,
                                   image_id=i.image_id) for i in job_items(session, job.id)]
    total = job.total or sum(counts.values())
    return EnrollmentJobOut(id=job.id, status=job.status, total=total, done=done, failed=failed,
                            pending=total - done - failed, progress=round((done + failed) / total, 4) if total else 1.0,
                            error=job.error, created=job.created, updated=job.updated, items=items)


def _target_of(file_name: str, surface_id: int | None, tree: str | None, surface: str | None
               ) -> tuple[str | None, str | None, int | None]:
    """(tree_ref, surface_label, surface_id) of one photo: the form fields, else its folder."""
    if surface_id is not None:
        return None, None, surface_id
    if surface is not None:
        return tree or surface_to_tree_ref(surface), surface, None
    parts = PurePosixPath(file_name.replace("\\", "/")).parts
    if len(parts) >= 2:
        label = parts[-2]
        return tree or surface_to_tree_ref(label), label, None
    raise BadRequest(f"{file_name}: cannot tell which surface it belongs to; send `surface_id`, or "
                     "`surface` (and `tree`), or file names <tree>_<frame>/<photo>, or a zip in that layout")


@router.post("/enrollments", status_code=202, response_model=EnrollmentJobOut, operation_id="createEnrollment",
             responses={202: {"links": JOB_LINKS}, **CREATE_ERRORS})
def create_enrollment(
    caller: EnrollKey,
    service: ServiceDep,
    identifier: IdentifierDep,
    photos: Annotated[list[UploadFile] | None, File(description="Photos to enroll")] = None,
    archive: Annotated[
        UploadFile | None, File(description="A zip in the Bark-Id layout <tree>_<frame>/<photo>.jpg")
    ] = None,
    surface_id: Annotated[RowId | None, Form(description="Enroll every photo on this existing surface", examples=[3])] = None,
    tree: Annotated[str | None, Form(max_length=200, pattern=NO_NUL, description="external_ref of the tree (created if new)",
                                                examples=["EL-tree-5"])] = None,
    surface: Annotated[str | None, Form(max_length=200, pattern=NO_NUL, description="Surface label (created if new)",
                                                   examples=["EL-tree-5_frame-2"])] = None,
) -> JSONResponse:
    """Queue a bulk enrollment and answer 202 with the job; poll `GET /v1/enrollments/{id}`.

    Send photos (`photos`, several files) and/or a zip (`archive`) in the Bark-Id layout: one
    folder per surface named `<tree>_<frame>` (e.g. `EL-tree-5_frame-1/`), the tree being the part
    before the last `_`. Loose photos go to `surface_id`, or to `surface` (and `tree`), or to the
    folder in their file name. Trees and surfaces are created as needed.

    Every photo is stored on disk and the job committed before the 202, so a restart never loses an
    accepted photo: the job is resumed (or failed with the reason). Photos that cannot be enrolled
    (not an image, truncated, duplicates) are reported per file in the job's items.
    """
    settings = service.settings
    uploads = [p for p in (photos or []) if p.filename or p.size]
    if not uploads and archive is None:
        raise BadRequest("no photos: send files in `photos` or a zip in `archive`")
    if surface_id is not None:
        with service.store.sessionmaker() as session:
            if find_surface(session, surface_id) is None:
                raise not_found("surface", surface_id)
    staging = new_staging_dir(settings.uploads_dir)
    try:
        staged: list[StagedPhoto] = []

        def next_path(name: str) -> Path:
            return staging / f"{len(staged):05d}_{safe_file_name(name)}"

        for upload in uploads:
            name = upload.filename or f"photo-{len(staged) + 1}.jpg"
            if upload.size is not None and upload.size > settings.max_upload_bytes:
                raise PhotoTooLarge(f"{name}: file is larger than the {human_bytes(settings.max_upload_bytes)} "
                                    "allowed per photo", max_bytes=settings.max_upload_bytes)
            if upload.size == 0:
                raise ImageError(f"{name}: empty file (0 bytes)")
            tree_ref, label, target_surface = _target_of(name, surface_id, tree, surface)
            path = next_path(name)
            upload.file.seek(0)
            write_durable(path, upload.file)
            staged.append(StagedPhoto(name, path, tree_ref, label, target_surface))
        if archive is not None:
            zip_path = staging / "upload.zip"
            archive.file.seek(0)
            write_durable(zip_path, archive.file)
            try:
                members = check_bark_id_zip(zip_path, max_members=settings.max_bulk_files - len(staged),
                                            max_member_bytes=settings.max_upload_bytes,
                                            max_total_bytes=settings.max_zip_bytes,
                                            max_entries=settings.max_zip_entries)
                for member in members:
                    tree_ref, label, target_surface = _target_of(member.name, surface_id, tree, None)
                    path = next_path(member.file_name)
                    extract_member(zip_path, member, path, settings.max_upload_bytes)
                    staged.append(StagedPhoto(member.name, path, tree_ref, label, target_surface))
            except ValueError as exc:
                raise BadArchive(f"{archive.filename or 'archive'}: {exc}") from None
            zip_path.unlink()
        if len(staged) > settings.max_bulk_files:
            raise TooManyPhotos(f"at most {settings.max_bulk_files} photos per bulk enrollment",
                                max_photos=settings.max_bulk_files)
        if not staged:
            raise BadRequest("no photos to enroll")
        params = {"descriptor_model": identifier.descriptor_model}
        job = service.stage_enrollment(staging, staged, key_id=caller.key_id, params=params)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    with service.store.sessionmaker() as session:
        body = job_out(session, find_job(session, job.id), with_items=False)
    return JSONResponse(body.model_dump(mode="json"), status_code=202,
                        headers={"Location": f"/v1/enrollments/{job.id}"})


@router.get("/enrollments/{job_id}", response_model=EnrollmentJobOut, operation_id="getEnrollment",
            responses=problems(401, 403, 404, 422, 503))
def get_enrollment(
    job_id: RowId,
    caller: EnrollKey,
    session: SessionDep,
    items: Annotated[bool, Query(description="Include every file's status and error")] = True,
) -> EnrollmentJobOut:
    """A bulk enrollment's status (queued, running, done, failed), progress and per-file errors."""
    job = find_job(session, job_id)
    if job is None:
        raise not_found("enrollment job", job_id)
    return job_out(session, job, with_items=items)
