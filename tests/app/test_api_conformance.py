"""The API against its own OpenAPI document: schemathesis (`st run`) drives a real `barkid serve` on a
throwaway copy of the prepared data directory, with an admin key, and must report no failure.

Checks: not_a_server_error, status_code_conformance, content_type_conformance,
response_schema_conformance, positive_data_acceptance, allow_header_conformance; phases: examples,
coverage, fuzzing and stateful (the OpenAPI links from created trees, surfaces, images and jobs).

Each request gets a fresh `Idempotency-Key` where it sends one (`schemathesis_hooks.py`): a key
names one request, and a generator reuses the example key for different bodies (422
idempotency-key-reused, as the contract says).

Two exclusions. An edit's If-Match must be the tree's current ETag, which a schema cannot know:
on updateTree positive_data_acceptance also accepts 412 (the stateful phase follows the link from
getTree with the real ETag). And one configured below and pinned by `test_photo_routes_refuse_schema_valid_bytes_that_are_no_photo`:
on the photo routes (identify, createSurface, addImages, createEnrollment) positive_data_acceptance
also accepts 400 (bad-photo, photo-too-small, bad-archive, bad-request) and 415
(unsupported-media-type). A photo field is `format: binary`: any bytes are schema-valid, and random
bytes are not a photo a signature can be made of (nor a zip); where a loose bulk photo goes is told
by the folder in its file name, which a schema cannot say. On the paged lists (listTrees,
listImages, listEnrollments, listEnrollmentItems, listTreeIdentifications) it also accepts 422: a cursor is opaque, any
string of its pattern is schema-valid, and only one the list handed out (for the same filters) is
accepted; `test_lists_refuse_a_schema_valid_cursor_they_did_not_hand_out` pins that. On
startModelUpgrade it accepts 400: the calibration folders must exist inside the data directory,
which a schema cannot say (`test_model_upgrade.py` pins the refusals). On createTree
and updateTree it also accepts 422: `metadata` is free JSON in the schema, and NUL in a key or
text at any depth (which PostgreSQL cannot store) or nesting past 32 levels is refused;
`tests/app/test_stored_text.py` pins each.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

from tests.app.conftest import REPO, Server, assert_problem

CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
          "response_schema_conformance", "positive_data_acceptance", "allow_header_conformance")
PHOTO_OPERATIONS = ("identify", "createSurface", "addImages", "createEnrollment")
# A model upgrade names folders of calibration photos inside the data directory: a schema cannot
# know which exist (400 bad-request otherwise; tests/app/test_model_upgrade.py pins it).
FOLDER_OPERATIONS = ("startModelUpgrade",)
# Paged lists: a cursor is opaque, so any string of its pattern is schema-valid, and only the ones a
# list handed out are accepted (422 invalid-cursor otherwise).
CURSOR_OPERATIONS = ("listTrees", "listImages", "listEnrollments", "listEnrollmentItems", "listTreeIdentifications")
# Test cases per operation and phase: one pass of every phase, about 1,400 requests in 40 s on two
# busy cores, so the module stays within 3 minutes (`--max-time` would repeat the fuzzing and
# stateful phases until it is spent: a floor, not a ceiling). RUN_TIMEOUT_S is the hard bound.
MAX_EXAMPLES = 60
RUN_TIMEOUT_S = 170
SEED = 20260101

CONFIG = f"""
[checks.positive_data_acceptance]
expected-statuses = ["2xx", "401", "403", "404", "409"]

[[operations]]
include-operation-id = {list(PHOTO_OPERATIONS)!r}
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "401", "403", "404", "409", "415"]

[[operations]]
include-operation-id = {list(FOLDER_OPERATIONS)!r}
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "401", "403", "404", "409"]
[[operations]]
include-operation-id = {list(CURSOR_OPERATIONS)!r}
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "409", "422"]

[[operations]]
include-operation-id = ["createTree"]
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "409", "422"]

[[operations]]
include-operation-id = ["updateTree"]
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "409", "412", "422"]
"""


@pytest.fixture(scope="module")
def server(prepared):
    """The served API; a recalibration the run asks for (startRecalibration) queries the fewest
    photos the setting allows, so that the run's time is the API's, not the background job's."""
    server = Server(prepared.data_dir, extra_env={"BARKID_RECALIBRATION_SAMPLE": "10"}).start()
    yield server
    server.stop()


def _failures(junit: Path) -> list[str]:
    """Every failed or errored test case of a schemathesis JUnit report, with its message."""
    root = ElementTree.parse(junit).getroot()
    out = []
    for case in root.iter("testcase"):
        for outcome in (*case.findall("failure"), *case.findall("error")):
            out.append(f"{case.get('name')}: {(outcome.get('message') or '')[:200]} {(outcome.text or '')[:1500]}")
    return out


def test_the_api_conforms_to_its_openapi_document(server, keys, tmp_path):
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG)
    junit = tmp_path / "junit.xml"
    st = Path(sys.executable).with_name("st")
    command = [
        str(st), "--config-file", str(config), "run", f"{server.url}/openapi.json",
        "--header", f"X-API-Key: {keys.admin}", "--checks", ",".join(CHECKS),
        "--phases", "examples,coverage,fuzzing,stateful", "--max-examples", str(MAX_EXAMPLES),
        "--seed", str(SEED), "--workers", "1", "--request-timeout", "60",
        "--no-shrink", "--report", "junit", "--report-junit-path", str(junit), "--output-truncate", "true",
    ]
    # A fresh Idempotency-Key per request, as a client sends (tests/app/schemathesis_hooks.py).
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.app.schemathesis_hooks",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    run = subprocess.run(command, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=tmp_path, env=env)
    assert junit.exists(), run.stdout[-4000:] + run.stderr[-4000:]
    failures = _failures(junit)
    assert not failures, "\n\n".join(failures)[:20000]
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    tested = {case.get("name") for case in ElementTree.parse(junit).getroot().iter("testcase")}
    assert len(tested) >= 15, tested  # every operation was exercised


@pytest.mark.parametrize("operation, status, kind", [
    ("identify", 400, "bad-photo"),
    ("createSurface", 400, "bad-photo"),
    ("createEnrollment", 400, "bad-request"),
])
def test_photo_routes_refuse_schema_valid_bytes_that_are_no_photo(server, keys, operation, status, kind):
    """Why positive_data_acceptance allows 400 on the photo routes: any bytes match `format: binary`,
    and where a loose bulk photo goes is told by its file name, which a schema cannot say."""
    junk = b"\x00\x01 schema-valid bytes, no photo"
    with server.client(keys.admin) as client:
        if operation == "identify":
            answer = client.post("/v1/identify", files={"photo": ("p.jpg", junk, "image/jpeg")})
        elif operation == "createSurface":
            tree = client.post("/v1/trees", json={"external_ref": "conformance-junk-photo"})
            assert tree.status_code == 201, tree.text
            answer = client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=[("photos", ("p.jpg", junk))])
        else:
            answer = client.post("/v1/enrollments", files=[("photos", ("p.jpg", junk))])
    assert_problem(answer, status, type=kind)


@pytest.mark.parametrize("path", ["/v1/trees", "/v1/enrollments", "/v1/trees/{tree}/identifications"])
def test_lists_refuse_a_schema_valid_cursor_they_did_not_hand_out(server, keys, path):
    """Why positive_data_acceptance allows 422 on the paged lists: `cursor=0` matches the cursor's
    pattern, but no list hands it out."""
    with server.client(keys.admin) as client:
        if "{tree}" in path:
            tree = client.post("/v1/trees", json={"external_ref": "conformance-cursor"})
            assert tree.status_code == 201, tree.text
            path = path.format(tree=tree.json()["id"])
        assert_problem(client.get(path, params={"cursor": "0"}), 422, type="invalid-cursor")
