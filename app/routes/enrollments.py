"""Bulk enrollment: POST many photos or a Bark-Id zip, get a job; poll the job for progress."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, Form, Query, Request, UploadFile
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from app.deps import BulkEnrollmentDep, EnrollKey, IdentifierDep, SessionDep
from app.jobs.callbacks import CALLBACK_URL_PATTERN, MAX_CALLBACK_URL, checked_callback_url
from app.jobs.staging import BulkUpload
from app.jobs.summary import item_summary, job_summary
from app.problems import BadRequest, not_found, problems
from app.routes.common import AnswerWithWrite
from app.routes.pages import CURSOR, cursor_after, next_link, read_cursor
from app.schemas import NO_NUL, EnrollmentItemList, EnrollmentJobList, EnrollmentJobOut, RowId
from indexer.serving.enrollment_jobs import ITEM_STATUSES, JOB_STATUSES, find_job, list_items, list_jobs

router = APIRouter(prefix="/v1", tags=["bulk enrollment"])

CREATE_ERRORS = problems(400, 401, 403, 404, 413, 422, 503, 507, notes={
    400: "bad-request (no photos, no way to tell where a photo goes), bad-photo (empty) or bad-archive",
    404: "not-found: unknown surface_id",
    413: "request-too-large, photo-too-large or too-many-photos",
})
JOB_LINKS = {name: {"operationId": name, "parameters": {"job_id": "$response.body#/id"}}
             for name in ("getEnrollment", "listEnrollmentItems", "cancelEnrollment", "retryEnrollment")}
JOB_ERRORS = problems(401, 403, 404, 422, 503)
CANCEL_ERRORS = problems(401, 403, 404, 409, 422, 503, notes={409: "job-ended: the job has already ended"})
RETRY_ERRORS = problems(401, 403, 404, 409, 422, 503, 507, notes={
    409: "job-not-ended (still queued or running) or nothing-to-retry (no failed or cancelled item whose "
         "photo is still kept)"})
LIST_ERRORS = problems(401, 403, 404, 422, 503, notes={
    422: "validation-error, or invalid-cursor: a cursor this listing did not hand out (or for other filters)"})
PAGE_LIMIT = 50
MAX_PAGE_LIMIT = 200
LIMIT = Query(ge=1, le=MAX_PAGE_LIMIT, description="Most rows in the page")


def bulk_upload(
    photos: Annotated[list[UploadFile] | None, File(description="Photos to enroll")] = None,
    archive: Annotated[
        UploadFile | None, File(description="A zip in the Bark-Id layout <tree>_<frame>/<photo>.jpg")
    ] = None,
    surface_id: Annotated[RowId | None, Form(description="Enroll every photo on this existing surface",
                                             examples=[3])] = None,
    tree: Annotated[str | None, Form(max_length=200, pattern=NO_NUL, description="external_ref of the tree (created if new)",
                                     examples=["EL-tree-5"])] = None,
    surface: Annotated[str | None, Form(max_length=200, pattern=NO_NUL, description="Surface label (created if new)",
                                        examples=["EL-tree-5_frame-2"])] = None,
    callback_url: Annotated[str | None, Form(
        max_length=MAX_CALLBACK_URL, pattern=CALLBACK_URL_PATTERN,
        description="http(s) URL POSTed the job summary (JSON) once the job ends",
        examples=["https://ops.example.org/barkid-jobs"])] = None,
) -> BulkUpload:
    """The form of a bulk enrollment, checked before any photo is read: 400 for a callback URL that
    cannot be called or a request without photos."""
    callback_url = checked_callback_url(callback_url)
    uploads = [p for p in (photos or []) if p.filename or p.size]
    if not uploads and archive is None:
        raise BadRequest("no photos: send files in `photos` or a zip in `archive`")
    return BulkUpload(uploads, archive, surface_id=surface_id, tree=tree, surface=surface, callback_url=callback_url)


def _accepted(request: Request) -> AnswerWithWrite:
    """202 with the job and its `Location`, built and stored with the job's commit: a retry after
    any crash replays it or queues the job, never a second one."""
    return AnswerWithWrite(request, 202, lambda session, job: job_summary(session, job),
                           headers=lambda job: {"Location": f"/v1/enrollments/{job.id}"})


@router.post("/enrollments", status_code=202, response_model=EnrollmentJobOut, operation_id="createEnrollment",
             responses={202: {"links": JOB_LINKS}, **CREATE_ERRORS})
def create_enrollment(request: Request, caller: EnrollKey, bulk: BulkEnrollmentDep, identifier: IdentifierDep,
                      upload: Annotated[BulkUpload, Depends(bulk_upload)]) -> JSONResponse:
    """Queue a bulk enrollment and answer 202 with the job; poll `GET /v1/enrollments/{id}`.

    Send photos (`photos`, several files) and/or a zip (`archive`) in the Bark-Id layout: one
    folder per surface named `<tree>_<frame>` (e.g. `EL-tree-5_frame-1/`), the tree being the part
    before the last `_`. Loose photos go to `surface_id`, or to `surface` (and `tree`), or to the
    folder in their file name. Trees and surfaces are created as needed.

    Every photo is stored on disk and the job committed before the 202, so a restart never loses an
    accepted photo: the job is resumed (or failed with the reason). Photos that cannot be enrolled
    (not an image, truncated, duplicates) are reported per file in the job's items.

    With `callback_url` (http or https), the job's summary is POSTed there as JSON once it ends
    (done, failed or cancelled), retried with backoff; the job's `callback` records the delivery.
    """
    answer = _accepted(request)
    bulk.submit(upload, key_id=caller.key_id, descriptor_model=identifier.descriptor_model, on_commit=answer.record)
    return answer.response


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
    return job_summary(session, job, with_items=items)


JobStatus = Literal[JOB_STATUSES]  # type: ignore[valid-type]
ItemStatus = Literal[ITEM_STATUSES]  # type: ignore[valid-type]


def _page_answer(request: Request, body: BaseModel, next_cursor: str | None) -> JSONResponse:
    """The page as JSON, with `Link: <same query, next cursor>; rel="next"` when there is more."""
    headers = {}
    if next_cursor is not None:
        headers["Link"] = next_link(request, next_cursor)
    return JSONResponse(body.model_dump(mode="json"), headers=headers)


@router.get("/enrollments", response_model=EnrollmentJobList, operation_id="listEnrollments",
            responses={200: {"headers": {"Link": {"description": 'The next page: `<url>; rel="next"`',
                                                  "schema": {"type": "string"}}}}, **LIST_ERRORS})
def list_enrollments(
    request: Request,
    caller: EnrollKey,
    session: SessionDep,
    status: Annotated[JobStatus | None, Query(description="Only jobs in this status")] = None,
    cursor: Annotated[str | None, CURSOR] = None,
    limit: Annotated[int, LIMIT] = PAGE_LIMIT,
) -> JSONResponse:
    """Bulk enrollment jobs, newest first, without their items; page on with `next_cursor` (or the
    `Link` header) until it is null. A cursor is bound to its `status` filter."""
    scope = f"enrollments:{status or ''}"
    jobs = list_jobs(session, status=status, before_id=read_cursor(cursor, scope), limit=limit + 1)
    page = jobs[:limit]
    next_cursor = cursor_after(scope, page[-1].id) if len(jobs) > limit else None
    body = EnrollmentJobList(jobs=[job_summary(session, job) for job in page], next_cursor=next_cursor)
    return _page_answer(request, body, next_cursor)


@router.get("/enrollments/{job_id}/items", response_model=EnrollmentItemList, operation_id="listEnrollmentItems",
            responses={200: {"headers": {"Link": {"description": 'The next page: `<url>; rel="next"`',
                                                  "schema": {"type": "string"}}}}, **LIST_ERRORS})
def list_enrollment_items(
    job_id: RowId,
    request: Request,
    caller: EnrollKey,
    session: SessionDep,
    status: Annotated[ItemStatus | None, Query(description="Only items in this status, e.g. failed")] = None,
    cursor: Annotated[str | None, CURSOR] = None,
    limit: Annotated[int, LIMIT] = PAGE_LIMIT,
) -> JSONResponse:
    """A job's items (each photo's status, error and image) in upload order, one page at a time."""
    if find_job(session, job_id) is None:
        raise not_found("enrollment job", job_id)
    scope = f"enrollment-items:{job_id}:{status or ''}"
    items = list_items(session, job_id, status=status, after_id=read_cursor(cursor, scope), limit=limit + 1)
    page = items[:limit]
    next_cursor = cursor_after(scope, page[-1].id) if len(items) > limit else None
    body = EnrollmentItemList(job_id=job_id, items=[item_summary(i) for i in page], next_cursor=next_cursor)
    return _page_answer(request, body, next_cursor)


@router.post("/enrollments/{job_id}/cancel", response_model=EnrollmentJobOut, operation_id="cancelEnrollment",
             responses=CANCEL_ERRORS)
def cancel_enrollment(job_id: RowId, caller: EnrollKey, bulk: BulkEnrollmentDep) -> EnrollmentJobOut:
    """Cancel a queued or running bulk job: the photo being enrolled is finished, the others are
    marked `cancelled` (their photos are kept for a retry). The job stays cancelled across a restart;
    a job that has ended is 409 `job-ended`."""
    return bulk.cancel(job_id)


@router.post("/enrollments/{job_id}/retry", status_code=202, response_model=EnrollmentJobOut,
             operation_id="retryEnrollment", responses={202: {"links": JOB_LINKS}, **RETRY_ERRORS})
def retry_enrollment(request: Request, job_id: RowId, caller: EnrollKey, bulk: BulkEnrollmentDep) -> JSONResponse:
    """Enroll an ended job's failed and cancelled items again, as a new job (202, `retry_of` = this
    job, the same targets and callback). Their photos are kept `keep_failed_photos_hours` after the
    job ended, and move to the new job: each item is retried once. 409 `job-not-ended` while the job
    is queued or running, 409 `nothing-to-retry` without such an item."""
    answer = _accepted(request)
    bulk.retry(job_id, key_id=caller.key_id, on_commit=answer.record)
    return answer.response
