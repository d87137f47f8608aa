"""Operations on the served model (admin key): a model upgrade as a job, its progress, rollback;
the threshold recalibrated from the gallery as a job, and its state."""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Annotated, Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from app.deps import AdminKey, BulkEnrollmentDep, ServiceDep
from app.problems import BadRequest, ServiceStarting, UnknownResource, problems
from app.schemas import NO_NUL
from app.settings import Descriptor, Precision
from indexer.serving.model_switch import model_spec
from indexer.serving.recalibration_jobs import latest_recalibration

router = APIRouter(prefix="/v1/admin", tags=["operations"])

ServerPath = Annotated[str, Field(min_length=1, max_length=1000, pattern=NO_NUL)]

class ReindexRequest(BaseModel):
    """The model to upgrade to, and the photos that calibrate it (`barkid calibrate`'s sets)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "descriptor": "sift+deepbark", "positives": ["calibration/positives"],
        "negatives": ["calibration/negatives"], "target_far": 0.01}]})

    descriptor: Descriptor = Field(description="The new model, as the `descriptor` setting names it",
                                   examples=["sift+deepbark"])
    precision: Precision = Field("int8", description="Precision of its ONNX model")
    weights_dir: ServerPath | None = Field(None, description="Folder of its ONNX weights (what "
                                    "`barkid export` / `barkid adopt` wrote); default: the shipped ones")
    positives: list[ServerPath] = Field(min_length=1, max_length=20, description="Held-out photos of enrolled "
                                        "surfaces: folders or files inside the data directory (relative paths)",
                                        examples=[["calibration/positives"]])
    negatives: list[ServerPath] = Field(min_length=1, max_length=20, description="Photos of surfaces never "
                                        "enrolled: folders or files inside the data directory (relative paths)",
                                        examples=[["calibration/negatives"]])
    target_far: float = Field(0.01, ge=0, le=1, description="Largest share of negatives called known")


class ModelUpgrade(BaseModel):
    """The model upgrade's record: `status` reindexing | calibrating | calibrated | switched |
    rolled_back | failed; `done` of `photos` reindexed; `calibration` of the new model; `error`."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "status": "reindexing", "target": {"descriptor": "sift+deepbark", "precision": "int8", "weights_dir": None},
        "target_model": "sift:opencv-5.1.0+deepbark-int8:7176c71359a6", "done": 1200, "photos": 5000,
        "calibration": None, "error": None}]})

    status: str
    target: dict[str, Any]
    done: int = 0
    photos: int | None = None


UPGRADE_ERRORS = problems(400, 401, 403, 409, 422, 503, notes={
    400: "bad-request: a calibration folder outside the data directory or without photos, or the weights "
         "folder missing",
    409: "model-upgrade-conflict: an upgrade is running, or the model named is the one served"})


def _in_data_dir(service_data_dir: Path, value: str) -> Path:
    """`value` as a path inside the data directory; 400 for an absolute path, `.` or `..`."""
    path = PurePosixPath(value)
    if path.is_absolute() or not path.parts or any(part in (".", "..") for part in path.parts):
        raise BadRequest(f"{value!r}: calibration photos are named by a path inside the data directory "
                         "(relative, without '..')")
    return service_data_dir / path


def _is_folder(path: Path) -> bool:
    try:
        return path.is_dir()
    except OSError:  # a name too long, say: not a folder of ours
        return False


def _public(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k != "previous"}


@router.post("/reindex", status_code=202, response_model=ModelUpgrade, operation_id="startModelUpgrade",
             responses=UPGRADE_ERRORS)
def start_reindex(body: ReindexRequest, caller: AdminKey, service: ServiceDep) -> JSONResponse:
    """Upgrade the served model with no downtime: the new model's signatures are computed beside the
    old ones (every enrolled photo read again, resumed after a restart), the new model is calibrated
    on `positives` and `negatives` (folders inside the data directory), then one settings write switches every process to it. Identify
    keeps serving the old model meanwhile; `GET /v1/admin/reindex` and `/readyz` show the progress,
    `POST /v1/admin/reindex/rollback` goes back. Needs an admin key."""
    if body.weights_dir is not None and not _is_folder(Path(body.weights_dir)):
        raise BadRequest(f"weights_dir {body.weights_dir!r} is not a folder")
    target = model_spec(body.descriptor, body.precision, body.weights_dir)
    try:
        data_dir = service.settings.data_dir
        record = service.upgrades.start(target, positives=[_in_data_dir(data_dir, p) for p in body.positives],
                                        negatives=[_in_data_dir(data_dir, p) for p in body.negatives],
                                        target_far=body.target_far)
    except ValueError as error:
        if type(error) is not ValueError:
            raise
        raise BadRequest(str(error)) from None
    return JSONResponse(_public(record), status_code=202)


@router.get("/reindex", response_model=ModelUpgrade, operation_id="getModelUpgrade",
            responses=problems(401, 403, 404, 422, 503))
def get_reindex(caller: AdminKey, service: ServiceDep) -> dict[str, Any]:
    """The last model upgrade's record: its status, progress, calibration and error. Needs an admin key."""
    record = service.upgrades.record()
    if record is None:
        raise UnknownResource("no model upgrade has been asked for")
    return _public(record)


@router.post("/reindex/rollback", response_model=ModelUpgrade, operation_id="rollbackModelUpgrade",
             responses=problems(401, 403, 409, 422, 503, notes={409: "model-upgrade-conflict: no switch to roll "
                                                           "back, or an upgrade is running"}))
def rollback_reindex(caller: AdminKey, service: ServiceDep) -> dict[str, Any]:
    """Serve again the model served before the last switch, and its calibration (one settings
    write every process sees). Needs an admin key."""
    return _public(service.upgrades.rollback())


class Recalibration(BaseModel):
    """A recalibration of the threshold from the gallery's impostor scores: `status` queued |
    running | done | failed; `done` of `sample` photos queried; `result` the calibration record it
    wrote (threshold, tree margin, the gallery's own fit, the validation-set base, sample and
    gallery size, pre-filter, scoring model); `error` why it failed."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "id": 3, "status": "running", "trigger": "enrollment job 41", "sample": 200, "done": 57, "result": None,
        "error": None, "created": "2026-05-04T09:30:00+00:00", "started": "2026-05-04T09:30:01+00:00",
        "finished": None}]})

    id: int
    status: str
    trigger: str
    sample: int
    done: int = 0
    result: dict[str, Any] | None = None
    error: str | None = None
    created: str | None = None
    started: str | None = None
    finished: str | None = None


@router.post("/recalibrate", status_code=202, response_model=Recalibration, operation_id="startRecalibration",
             responses=problems(401, 403, 409, 422, 503, notes={409: "recalibration-running: one is already queued "
                                                           "or running"}))
def start_recalibration(caller: AdminKey, bulk: BulkEnrollmentDep) -> JSONResponse:
    """Recalibrate the novel-surface threshold from the gallery itself, as a job: a sample of
    enrolled photos (one per tree, `recalibration_sample`) is queried against the gallery with
    its own tree left out, and the threshold set above their scores for the calibration's
    false-accept target; under the `recalibration` setting `raise` (the default) it only moves up
    from the `barkid calibrate` threshold. One runs at a time per database (409 while one is
    queued or running); `GET /v1/admin/recalibrate` and `/readyz` show its state. Needs an admin key."""
    return JSONResponse(bulk.recalibration.request(f"admin key {caller.key_id}"), status_code=202)


@router.get("/recalibrate", response_model=Recalibration, operation_id="getRecalibration",
            responses=problems(401, 403, 404, 422, 503))
def get_recalibration(caller: AdminKey, service: ServiceDep) -> dict[str, Any]:
    """The last recalibration: its status, progress (`done` of `sample`), the record it wrote and
    its error. Needs an admin key."""
    if service.store is None:
        raise ServiceStarting("the service is starting")
    record = latest_recalibration(service.store)
    if record is None:
        raise UnknownResource("no recalibration has been asked for")
    return record
