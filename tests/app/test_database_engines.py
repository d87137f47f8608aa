"""Input one database stores and another refuses is refused by the API on both alike (a SQLite
file and PostgreSQL, `-k postgres`): NUL in a name or label is a 422 (PostgreSQL's text cannot
hold it), an id past 32 bits is a plain 404 (PostgreSQL's ids are BIGINT); nothing is written."""

from __future__ import annotations

import pytest

from tests.app.conftest import DATABASE_ENGINES, ENROLLED, assert_problem, database_snapshot, split

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")


def test_names_with_nul_are_refused_and_write_nothing(server, keys, synth_crops):
    photo = split(synth_crops, ENROLLED[0])[0][0]
    with server.client(keys.admin) as client:
        tree = client.post("/v1/trees", json={"external_ref": "NUL-tree-1"})
        assert tree.status_code == 201, tree.text
        before = database_snapshot(server.database)
        files = [("photos", (photo.name, photo.read_bytes(), "image/jpeg"))]
        answers = [
            client.post("/v1/trees", json={"external_ref": "a\u0000b"}),
            client.post("/v1/trees", json={"external_ref": "ok", "species": "el\u0000m"}),
            client.get("/v1/trees", params={"external_ref": "a\x00b"}),
            client.post(f"/v1/trees/{tree.json()['id']}/surfaces", files=files, data={"label": "l\x00b"}),
            client.post("/v1/enrollments", files=files, data={"tree": "t\x00", "surface": "s"}),
        ]
        for answer in answers:
            assert_problem(answer, 422, "pattern", type="validation-error")
        assert database_snapshot(server.database) == before


@pytest.mark.parametrize("row_id", [2**31, 2**63 - 1])
def test_ids_past_32_bits_are_not_found(server, keys, row_id):
    with server.client(keys.admin) as client:
        for path in (f"/v1/trees/{row_id}", f"/v1/surfaces/{row_id}", f"/v1/images/{row_id}",
                     f"/v1/enrollments/{row_id}"):
            assert_problem(client.get(path), 404)
        assert_problem(client.delete(f"/v1/trees/{row_id}"), 404)
