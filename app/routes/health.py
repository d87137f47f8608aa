"""Liveness, readiness and Prometheus metrics (no API key: meant for the orchestrator and scraper)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse

from app.deps import ServiceDep
from app.schemas import Health, Readiness
from indexer.serving.backends import served_selection
from indexer.serving.model_switch import served_model, upgrade_record, upgrade_summary
from indexer.serving.status import check_database, fusion_cost_status, registry_status

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, operation_id="getHealth")
def healthz() -> Health:
    """Liveness: the process answers HTTP."""
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, operation_id="getReadiness",
            responses={503: {"model": Readiness, "description": "Not ready: `reasons` says why (not a problem document)"}})
def readyz(service: ServiceDep) -> JSONResponse:
    """Readiness: the database answers, the descriptor model and vocabulary are loaded, the BoW
    index matches the database (same generation and size), the enrollment worker runs. 503 otherwise.
    `status.index_generation` is the index's generation, `generation_lag` how many generations it
    was behind the database when asked (then caught up), `last_catch_up` the last catch-up with
    other processes' writes (generations, photos, ms).
    `status` names the served `descriptor` and, in `selection`, why it is served; `fusion_cost` what
    the selection record measured of a served fusion's identify time against SIFT's (`ratio`,
    `budget_ratio`, `within_budget`; null when none is served or measured); `registry` what it
    measured of the served descriptor at the largest registry gallery measured beside SIFT
    (`photos`, `right` and `sift_right`, `p50_ms` against `time_budget_ms`, `within_budget`,
    `target_size_measured`, `targets_met`, `says`; null when not measured); `model_upgrade`
    the last model upgrade's state (status, target, `done` of `photos`, threshold, error) or null.
    `votes` (with a vote pre-filter) says what gives the candidates, `serving`: `votes`,
    `previous-lists` (a file of an older rule's lists while its replacement is built) or `bow` (no
    usable file yet: the bag of words, under the same threshold), and `building`: null or the
    replacement's `reason`, `started`, `photos_done` of `photos_total`, the last failed attempt's
    `error`, `attempts` and `waiting` (another process builds it); the service is ready meanwhile."""
    checks = {"database": False, "model": False, "index": False, "worker": False}
    reasons: list[str] = []
    status = None
    try:
        check_database(service.store)
        checks["database"] = True
    except Exception as exc:
        reasons.append(f"database unreachable: {type(exc).__name__}: {exc}")
    identifier = service.try_identifier() if checks["database"] else None
    if identifier is not None:
        checks["model"] = True
        try:
            status = identifier.status()
            lag = status["database_generation"] - status["index_generation"]
            if lag:
                identifier.catch_up()  # another process enrolled or deleted: take its changes
                status = identifier.status()
            status["generation_lag"] = lag
            spec = service.served_spec()
            status["selection"] = (served_selection(service.settings.descriptor,
                                                    status["companion_model"] or status["descriptor_model"],
                                                    service.settings.weights_dir)
                                   if served_model(service.store) is None else
                                   f"{spec['descriptor']} switched to by a model upgrade")
            status["fusion_cost"] = fusion_cost_status(status["descriptor"], spec.get("weights_dir"))
            status["registry"] = registry_status(status["descriptor"], spec.get("weights_dir"))
            status["model_upgrade"] = upgrade_summary(upgrade_record(service.store))
            consistent = (status["index_generation"] == status["database_generation"]
                          and status["indexed_images"] == status["images"] - status["stale_images"])
            checks["index"] = consistent
            if not consistent:
                reasons.append(f"BoW index out of step with the database: {status}")
        except Exception as exc:
            reasons.append(f"index check failed: {type(exc).__name__}: {exc}")
    elif checks["database"]:
        reasons.append(f"model not loaded: {service.identifier_error}")
    checks["worker"] = service.bulk is not None and service.bulk.alive
    if not checks["worker"]:
        reasons.append("the enrollment worker is not running")
    ready = all(checks.values())
    body = Readiness(ready=ready, checks=checks, reasons=reasons, status=status)
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response, operation_id="getMetrics",
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
def metrics(service: ServiceDep) -> Response:
    """Prometheus text format: identify latency per stage, identifications by outcome, photos
    enrolled and failed, error answers by status, active bulk jobs, enrolled counts."""
    metrics = service.metrics
    identifier = service.try_identifier()
    if identifier is not None:
        status = identifier.status()
        metrics.set_catalogue(status)
    metrics.jobs_active.set(service.active_jobs())
    return Response(metrics.render(), media_type=metrics.content_type)
