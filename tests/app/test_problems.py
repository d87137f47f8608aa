"""Every error answer of a real `barkid serve` is an RFC 9457 problem document, with a stable type per
error and its extension members; the OpenAPI document lists them and nothing FastAPI never sends."""

from __future__ import annotations

import asyncio
import json
import re
import socket

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI

from app.keys_cli import create_key
from app.problems import PROBLEMS, install_error_handlers, problem_of
from app.settings import Settings
from indexer.core.imageio import UnsupportedFormat
from indexer.serving.admission import Busy
from indexer.serving.errors import AlreadyExists, DuplicateImage, MissingSignature, NotReady, StorageFull
from tests.app.conftest import NEVER_ENROLLED, PROBLEM_BASE, Server, assert_problem, photos_of

TOO_BIG_ID = 2**63


def _png(side: int = 64) -> bytes:
    ok, png = cv2.imencode(".png", np.full((side, side, 3), 128, np.uint8))
    assert ok
    return png.tobytes()


def test_every_kind_of_error_answer_is_a_problem_document(server, keys):
    with server.client() as anonymous:
        assert_problem(anonymous.get("/v1/trees"), 401, "missing API key", type="unauthorized")
        assert_problem(anonymous.get("/no/such/route"), 404, type="not-found")
        problem = assert_problem(anonymous.request("PATCH", "/v1/trees"), 405, "PATCH", type="method-not-allowed")
        assert problem["allowed"] == ["GET", "POST"]
    with server.client(keys.identify) as field_app:
        assert_problem(field_app.post("/v1/trees", json={"external_ref": "x"}), 403, "enroll", type="forbidden")
    with server.client(keys.admin) as client:
        assert_problem(client.get("/v1/trees/999999"), 404, "tree 999999", type="not-found")
        problem = assert_problem(client.get(f"/v1/trees/{TOO_BIG_ID}"), 422, type="validation-error")
        assert problem["errors"][0]["loc"] == ["path", "tree_id"]
        assert_problem(client.post("/v1/trees", json={"external_ref": "problem-tree", "latitude": 1.0}), 422,
                       "latitude and longitude", type="validation-error")
        assert client.post("/v1/trees", json={"external_ref": "problem-tree"}).status_code == 201
        assert_problem(client.post("/v1/trees", json={"external_ref": "problem-tree"}), 409, "already exists",
                       type="already-exists")
        assert_problem(client.post("/v1/enrollments", files=[("photos", ("loose.jpg", _png()))]), 400,
                       "cannot tell which surface", type="bad-request")


def test_a_body_over_the_route_cap_is_answered_413_problem_by_the_middleware(server, keys):
    """The body cap answers before any route runs and before the body is read: a raw request."""
    head = (f"POST /v1/trees HTTP/1.1\r\nHost: x\r\nX-API-Key: {keys.enroll}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {2 * 1024 * 1024}\r\n\r\n")
    with socket.create_connection(("127.0.0.1", server.port), timeout=20) as sock:
        sock.sendall(head.encode())
        response = b""
        while chunk := sock.recv(65536):
            response += chunk
    header, _, body = response.partition(b"\r\n\r\n")
    lines = header.decode().split("\r\n")
    headers = {k.lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    assert lines[0].split(" ")[1] == "413", response
    assert headers["content-type"] == "application/problem+json"
    problem = json.loads(body)
    assert problem["type"] == PROBLEM_BASE + "request-too-large" and problem["status"] == 413
    assert problem["instance"] == "/v1/trees" and problem["max_bytes"] == 1024 * 1024


def test_the_key_check_before_the_body_answers_401_as_a_problem_document(server):
    with server.client() as anonymous:
        answer = anonymous.post("/v1/enrollments", files=[("photos", ("a.png", _png()))])
    assert_problem(answer, 401, "missing API key", type="unauthorized")
    assert answer.headers["WWW-Authenticate"] == "X-API-Key"


@pytest.mark.parametrize("suffix", [".tiff", ".bmp"])
def test_a_tiff_or_bmp_photo_is_415_unsupported_media_type(server, keys, suffix):
    ok, photo = cv2.imencode(suffix, np.full((64, 64, 3), 128, np.uint8))
    assert ok
    with server.client(keys.identify) as client:
        answer = client.post("/v1/identify", files={"photo": (f"bark{suffix}", photo.tobytes())})
    assert_problem(answer, 415, "not accepted", type="unsupported-media-type")


def test_a_duplicate_photo_names_the_existing_image_and_its_surface(server, keys, synth_crops):
    photo = photos_of(synth_crops, NEVER_ENROLLED[1])[0].read_bytes()
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "problem-duplicate"}).json()
        surface = client.post(f"/v1/trees/{tree['id']}/surfaces", files=[("photos", ("a.jpg", photo))])
        assert surface.status_code == 201, surface.text
        again = client.post(f"/v1/surfaces/{surface.json()['id']}/images", files=[("photos", ("b.jpg", photo))])
    problem = assert_problem(again, 409, "already enrolled", type="duplicate-image")
    assert problem["existing_image_id"] == surface.json()["images"][0]["id"]
    assert problem["surface_id"] == surface.json()["id"]


def test_without_a_vocabulary_identify_is_503_model_not_ready_with_retry_after(tmp_path):
    data_dir = tmp_path / "data"
    key = create_key(Settings(data_dir=data_dir), "identify", "not ready")
    server = Server(data_dir).start()
    try:
        with server.client(key) as client:
            answer = client.post("/v1/identify", files={"photo": ("p.png", _png())})
    finally:
        server.stop()
    problem = assert_problem(answer, 503, type="model-not-ready")
    assert answer.headers["Retry-After"] == str(problem["retry_after_s"])


def test_distinct_errors_have_distinct_types_and_their_statuses():
    """The one table: serving errors that all used to be a 409 conflict are told apart by `type`."""
    cases = {
        DuplicateImage(17, 3): (409, "duplicate-image", {"existing_image_id": 17, "surface_id": 3}),
        AlreadyExists("taken"): (409, "already-exists", {}),
        MissingSignature("no signature"): (409, "missing-signature", {}),
        UnsupportedFormat("x.tif: TIFF"): (415, "unsupported-media-type", {}),
        StorageFull("disk full"): (507, "insufficient-storage", {}),
        Busy(2, 2, 3): (503, "busy", {"retry_after_s": 3}),
        NotReady("no vocabulary"): (503, "model-not-ready", {"retry_after_s": 30}),
    }
    for error, (status, name, extensions) in cases.items():
        kind, detail, members = problem_of(error)
        assert (kind.status, kind.name, members) == (status, name, extensions), error
        assert kind.uri == PROBLEM_BASE + name and detail
    names = {kind.name for kind in PROBLEMS.values()}
    assert {"validation-error", "bad-photo", "photo-too-small", "photo-too-large", "photo-too-many-pixels",
            "unsupported-media-type", "unauthorized", "forbidden", "not-found", "duplicate-image",
            "already-exists", "missing-signature", "busy", "model-not-ready", "insufficient-storage",
            "internal-error"} <= names
    assert all(re.fullmatch(r"[a-z]+(-[a-z]+)*", name) for name in names)


def test_a_full_disk_is_507_and_a_crash_is_500_as_problem_documents():
    """Neither can be caused by a client of the real service; the handlers are the real ones."""
    app = FastAPI()

    @app.post("/v1/full")
    def full() -> None:
        raise StorageFull("the data directory's disk is full: the photo was not saved")

    @app.get("/v1/crash")
    def crash() -> None:
        raise RuntimeError("a bug")

    install_error_handlers(app, app.routes)

    async def call() -> tuple[httpx.Response, httpx.Response]:
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.post("/v1/full"), await client.get("/v1/crash")

    full_answer, crash_answer = asyncio.run(call())
    assert_problem(full_answer, 507, "disk is full", type="insufficient-storage")
    problem = assert_problem(crash_answer, 500, "RuntimeError", type="internal-error")
    assert "a bug" not in problem["detail"]  # internals stay in the server log


def test_the_openapi_lists_problems_per_route_and_no_fastapi_validation_schemas(server):
    with server.client() as client:
        spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert "HTTPValidationError" not in schemas and "ValidationError" not in schemas
    assert "HTTPValidationError" not in str(spec)
    operation_ids = []
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            operation_ids.append(operation["operationId"])
            assert re.fullmatch(r"[a-z]+([A-Z][a-z]+)*", operation["operationId"]), (method, path)
            for status, response in operation["responses"].items():
                if status[0] in "45" and path != "/readyz":
                    assert list(response["content"]) == ["application/problem+json"], (method, path, status)
                    assert response["content"]["application/problem+json"]["schema"] == {
                        "$ref": "#/components/schemas/Problem"}
            if path.startswith("/v1/"):
                assert {"401", "422"} <= set(operation["responses"]), (method, path)
    assert len(operation_ids) == len(set(operation_ids))
    assert {"identify", "listTrees", "createTree", "getTree", "createSurface", "addImages", "createEnrollment",
            "getEnrollment"} <= set(operation_ids)
    photo_routes = [("/v1/identify", "post"), ("/v1/trees/{tree_id}/surfaces", "post"),
                    ("/v1/surfaces/{surface_id}/images", "post")]
    for path, method in photo_routes:
        assert {"413", "415", "503"} <= set(spec["paths"][path][method]["responses"]), path
    assert "409" in spec["paths"]["/v1/trees"]["post"]["responses"]
    models = [name for name in schemas if not name.startswith("Body_")]
    assert [name for name in models if "examples" not in schemas[name]] == []
    assert spec["paths"]["/v1/trees"]["post"]["responses"]["201"]["links"]["getTree"]["operationId"] == "getTree"


def test_a_multipart_body_that_cannot_be_parsed_is_422_form_invalid(server, keys):
    broken = b'--zz\r\nContent-Disposition: form-data; name="photo"; filename="a.jpg"\r\nno end of the part headers'
    with server.client(keys.identify) as client:
        answer = client.post("/v1/identify", content=broken,
                             headers={"Content-Type": "multipart/form-data; boundary=zz"})
    problem = assert_problem(answer, 422, "not a readable form", type="validation-error")
    assert problem["errors"] == [{"loc": ["body"], "msg": "not a readable form (Invalid multipart data.)",
                                  "type": "form_invalid"}]
