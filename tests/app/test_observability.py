"""Observability of the real service: CORS from `BARKID_CORS_ORIGINS` (preflights from an allowed
and a refused origin), a request id on every answer (taken from a sane `X-Request-ID`, else made),
in the problem body, the JSON access log and the identification log, and `/metrics` with request
counts and latency per route template plus the process collectors."""

from __future__ import annotations

import json
import re
import time

import pytest

from tests.app.conftest import assert_problem, photos_of, query_rows
from tests.support.server import Server

ALLOWED_ORIGIN = "https://field.example.org"
REFUSED_ORIGIN = "https://elsewhere.example.com"
GENERATED_ID = re.compile(r"[0-9a-f]{32}")


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir, extra_env={"BARKID_CORS_ORIGINS": f"{ALLOWED_ORIGIN}, https://second.example.org",
                                                  "BARKID_LOG_FORMAT": "json"},
                    extra_args=("--log-level", "info")).start()
    yield server
    server.stop()


def log_records(server: Server) -> list[dict]:
    """The JSON lines of the server's log (anything else there is not ours: none expected)."""
    lines = [line for line in server.log_path.read_text().splitlines() if line.strip()]
    return [json.loads(line) for line in lines]


def test_a_preflight_from_an_allowed_origin_lists_the_api_headers(server):
    answer = server.client().options("/v1/trees", headers={
        "Origin": ALLOWED_ORIGIN, "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "X-API-Key, Idempotency-Key, If-Match, Content-Type"})
    assert answer.status_code == 200, answer.text
    assert answer.headers["access-control-allow-origin"] == ALLOWED_ORIGIN
    allowed = {h.strip().lower() for h in answer.headers["access-control-allow-headers"].split(",")}
    assert {"x-api-key", "idempotency-key", "if-match"} <= allowed
    assert "POST" in answer.headers["access-control-allow-methods"]


def test_a_preflight_from_a_refused_origin_is_a_problem_without_cors_headers(server):
    answer = server.client().options("/v1/trees", headers={"Origin": REFUSED_ORIGIN,
                                                           "Access-Control-Request-Method": "GET"})
    body = assert_problem(answer, 400, "origin", type="cors-refused")
    assert "access-control-allow-origin" not in answer.headers
    assert body["request_id"] == answer.headers["x-request-id"]


def test_answers_to_an_allowed_origin_expose_the_api_headers(server, keys):
    answer = server.client(keys.identify).get("/v1/trees", headers={"Origin": ALLOWED_ORIGIN})
    assert answer.status_code == 200, answer.text
    assert answer.headers["access-control-allow-origin"] == ALLOWED_ORIGIN
    exposed = {h.strip().lower() for h in answer.headers["access-control-expose-headers"].split(",")}
    assert {"etag", "retry-after", "link", "x-request-id"} <= exposed
    refused = server.client(keys.identify).get("/v1/trees", headers={"Origin": REFUSED_ORIGIN})
    assert refused.status_code == 200 and "access-control-allow-origin" not in refused.headers


@pytest.mark.parametrize("sent", ["abc-123", "trace:9f/2+x=@~_.", "x" * 128])
def test_a_sane_request_id_is_returned_as_sent(server, keys, sent):
    answer = server.client(keys.identify).get("/v1/trees", headers={"X-Request-ID": sent})
    assert answer.status_code == 200 and answer.headers["x-request-id"] == sent


@pytest.mark.parametrize("sent", ["x" * 129, "has space", "semi;colon", "quote\"", "", "ünïcode"])
def test_an_insane_request_id_is_replaced_by_a_new_one(server, keys, sent):
    answer = server.client(keys.identify).get("/v1/trees", headers={"X-Request-ID": sent.encode("utf-8")})
    assert answer.status_code == 200
    assert GENERATED_ID.fullmatch(answer.headers["x-request-id"]), answer.headers["x-request-id"]


def test_every_answer_has_a_request_id_and_problems_carry_it(server, keys):
    anonymous, reader = server.client(), server.client(keys.identify)
    answers = {
        "401 before the body": anonymous.post("/v1/trees", json={"external_ref": "x"}),
        "404 unknown tree": reader.get("/v1/trees/987654321"),
        "404 unknown path": reader.get("/v1/no-such-route"),
        "405": reader.delete("/v1/trees"),
        "422": reader.get("/v1/trees/0"),
    }
    ids = set()
    for what, answer in answers.items():
        body = assert_problem(answer, answer.status_code)
        assert GENERATED_ID.fullmatch(answer.headers["x-request-id"]), what
        assert body["request_id"] == answer.headers["x-request-id"], what
        ids.add(body["request_id"])
    assert len(ids) == len(answers)  # one per request
    for path in ("/healthz", "/metrics"):
        assert GENERATED_ID.fullmatch(anonymous.get(path).headers["x-request-id"])
    sent = reader.get("/v1/images/987654321", headers={"X-Request-ID": "client-chosen-1"})
    assert assert_problem(sent, 404)["request_id"] == "client-chosen-1"


def test_the_access_log_is_json_with_the_request_id_and_the_route_template(server, keys):
    answer = server.client(keys.identify).get("/v1/trees/424242", headers={"X-Request-ID": "access-log-probe"})
    assert answer.status_code == 404
    deadline = time.monotonic() + 10
    while not (lines := [r for r in log_records(server) if r.get("request_id") == "access-log-probe"]):
        assert time.monotonic() < deadline, server.log()
        time.sleep(0.1)
    (line,) = lines
    assert line["logger"] == "barkid.access" and line["level"] == "INFO"
    assert (line["method"], line["path"], line["route"], line["status"]) == (
        "GET", "/v1/trees/424242", "/v1/trees/{tree_id}", 404)
    assert line["duration_ms"] >= 0 and "access-log-probe" in line["message"]


def test_an_identification_is_logged_with_its_request_id(server, keys, synth_crops):
    photo = photos_of(synth_crops, "EL-tree-1_frame-1")[-1]
    answer = server.client(keys.identify).post("/v1/identify", files={"photo": (photo.name, photo.read_bytes())},
                                               headers={"X-Request-ID": "identify-probe-7"})
    assert answer.status_code == 200, answer.text
    rows = query_rows(server.database, "SELECT result FROM identification_log ORDER BY id DESC LIMIT 1")
    logged = rows[0][0] if isinstance(rows[0][0], dict) else json.loads(rows[0][0])
    assert logged["request_id"] == "identify-probe-7"


def _samples(text: str, name: str) -> dict[str, float]:
    """`{labels: value}` of one metric in the text exposition format."""
    out = {}
    for line in text.splitlines():
        if line.startswith(name + "{"):
            labels, value = line[len(name):].rsplit(" ", 1)
            out[labels] = float(value)
    return out


def test_metrics_count_and_time_requests_per_route_template_with_process_collectors(server, keys):
    reader = server.client(keys.identify)
    for tree_id in (111111, 222222, 333333):
        assert reader.get(f"/v1/trees/{tree_id}").status_code == 404
    assert server.client().get("/v1/trees").status_code == 401  # answered by the key check
    text = server.client().get("/metrics").text
    counts = _samples(text, "barkid_http_requests_total")
    tree = '{method="GET",route="/v1/trees/{tree_id}",status_class="4xx"}'
    assert counts[tree] >= 3
    assert counts['{method="GET",route="/v1/trees",status_class="4xx"}'] >= 1
    assert not any("111111" in labels or "222222" in labels for labels in counts)  # never the raw path
    buckets = _samples(text, "barkid_http_request_seconds_bucket")
    tree_buckets = {k: v for k, v in buckets.items() if 'route="/v1/trees/{tree_id}"' in k and "4xx" in k}
    assert tree_buckets and max(tree_buckets.values()) == counts[tree]
    unknown = server.client().get("/definitely/not/a/route/9")
    assert unknown.status_code == 404
    text = server.client().get("/metrics").text
    assert "/definitely" not in text and 'route="unmatched"' in text
    for collector in ("process_cpu_seconds_total", "process_resident_memory_bytes", "python_info",
                      "python_gc_collections_total"):
        assert re.search(rf"^{collector}(\{{.*\}})? ", text, re.M), collector
