"""Text is checked once at the edge, on a SQLite file and PostgreSQL alike (`-k postgres`): what
cannot be stored and sent back faithfully (a lone surrogate, NUL, a non-finite number, bytes that
are not UTF-8, JSON nested too deep) is a 422 naming the field and writes nothing; every text
field stores and answers back the nastiest valid Unicode unchanged."""

from __future__ import annotations

import json

import pytest

from tests.app.conftest import DATABASE_ENGINES, ENROLLED, assert_problem, database_snapshot, split

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")

# Astral (emoji with a skin tone, a Gothic letter), combining marks, right-to-left text with an
# RTL override, a zero-width joiner, a BOM and the last valid code point: all valid Unicode.
NASTY = "🌳🏽𐌰 e\u0301\u0327 עץ\u202eאלון\u202c \u200d\ufeff\U0010fffd"
JSON = {"Content-Type": "application/json"}
MERGE_PATCH = {"Content-Type": "application/merge-patch+json"}


@pytest.fixture(scope="module")
def tree(server, keys) -> dict:
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/trees", json={"external_ref": "stored-text-tree", "metadata": {"kept": 1}})
    assert answer.status_code == 201, answer.text
    return answer.json()


def _multipart(fields: list[tuple[bytes, bytes, bytes | None]]) -> tuple[bytes, dict[str, str]]:
    """A multipart body written byte by byte: (name, value, file name or None) per part."""
    parts = []
    for name, value, file_name in fields:
        disposition = b'form-data; name="' + name + b'"' + (b'; filename="' + file_name + b'"' if file_name else b"")
        kind = b"Content-Type: image/jpeg\r\n" if file_name else b""
        parts.append(b"--b0undary\r\nContent-Disposition: " + disposition + b"\r\n" + kind + b"\r\n" + value + b"\r\n")
    body = b"".join(parts) + b"--b0undary--\r\n"
    return body, {"Content-Type": "multipart/form-data; boundary=b0undary"}


@pytest.mark.parametrize("body, field", [
    (rb'{"external_ref": "p", "metadata": {"n": "\ud800"}}', "metadata.n"),
    (rb'{"external_ref": "p", "metadata": {"k\udfff": 1}}', "metadata"),
    (rb'{"external_ref": "p", "metadata": {"a": [1, {"b": "x\u0000"}]}}', "metadata.a[1].b"),
    (rb'{"external_ref": "p", "metadata": {"k\u0000": 1}}', "metadata"),
    (rb'{"external_ref": "p", "metadata": {"n": NaN}}', "metadata.n"),
    (rb'{"external_ref": "p", "metadata": {"n": 1e400}}', "metadata.n"),
    (rb'{"external_ref": "p", "metadata": {"n": -Infinity}}', "metadata.n"),
    (b'{"external_ref": "p", "metadata": {"d": ' + b"[" * 40 + b"]" * 40 + b"}}", "metadata.d"),
    (rb'{"external_ref": "\ud83c"}', "external_ref"),
    (rb'{"external_ref": "p", "species": "Ulmus \udc00"}', "species"),
    (rb'{"external_ref": "p", "\ud800": 1}', "unicode string"),
])
def test_a_new_tree_with_text_that_cannot_be_stored_is_422_naming_the_field(server, keys, body, field):
    before = database_snapshot(server.database)
    with server.client(keys.enroll) as client:
        answer = client.post("/v1/trees", content=body, headers=JSON)
        problem = assert_problem(answer, 422, field, type="validation-error")
        assert json.dumps(problem, ensure_ascii=False).encode("utf-8")  # the answer itself is sendable
        assert client.get("/v1/trees", params={"limit": 1000}).status_code == 200
    assert database_snapshot(server.database) == before


@pytest.mark.parametrize("body, field", [
    (rb'{"metadata": {"n": "\ud800"}}', "metadata.n"),
    (rb'{"metadata": {"\udbff": null}}', "metadata"),
    (rb'{"metadata": {"n": NaN}}', "metadata.n"),
    (rb'{"species": "\ud800"}', "species"),
])
def test_a_tree_edit_with_text_that_cannot_be_stored_is_422_and_changes_nothing(server, keys, tree, body, field):
    with server.client(keys.enroll) as client:
        before = client.get(f"/v1/trees/{tree['id']}")
        answer = client.patch(f"/v1/trees/{tree['id']}", content=body,
                              headers={**MERGE_PATCH, "If-Match": before.headers["ETag"]})
        assert_problem(answer, 422, field, type="validation-error")
        after = client.get(f"/v1/trees/{tree['id']}")
    assert after.status_code == 200 and after.json() == before.json()


@pytest.mark.parametrize("parts, field", [
    ([(b"label", b"bad-\xff-label", None)], "label"),
    ([(b"label", b"\xc3\x28", None)], "label"),
    ([(b"lab\xe9l", b"x", None)], "field name"),
    ([(b"allow_duplicate", b"tr\xffue", None)], "allow_duplicate"),
])
def test_form_text_that_is_not_utf8_is_422_and_writes_nothing(server, keys, tree, synth_crops, parts, field):
    photo = split(synth_crops, ENROLLED[0])[0][0]
    body, headers = _multipart([*parts, (b"photos", photo.read_bytes(), photo.name.encode())])
    before = database_snapshot(server.database)
    with server.client(keys.enroll) as client:
        answer = client.post(f"/v1/trees/{tree['id']}/surfaces", content=body, headers=headers)
    assert_problem(answer, 422, field, "UTF-8", type="validation-error")
    assert database_snapshot(server.database) == before


@pytest.mark.parametrize("file_name", [b"ba\xffd.jpg", b"nul\x00.jpg"])
def test_a_photo_file_name_that_cannot_be_stored_is_422_and_writes_nothing(server, keys, tree, synth_crops,
                                                                          file_name):
    photo = split(synth_crops, ENROLLED[0])[0][0]
    body, headers = _multipart([(b"photos", photo.read_bytes(), file_name)])
    before = database_snapshot(server.database)
    with server.client(keys.enroll) as client:
        answer = client.post(f"/v1/trees/{tree['id']}/surfaces", content=body, headers=headers)
    assert_problem(answer, 422, "file name", "photos", type="validation-error")
    assert database_snapshot(server.database) == before


def test_every_text_field_stores_and_answers_back_the_nastiest_valid_unicode(server, keys, synth_crops):
    photo = split(synth_crops, ENROLLED[0])[0][1]
    metadata = {NASTY: NASTY, "list": [NASTY, {NASTY: [NASTY]}], "n": 10**30}
    with server.client(keys.enroll) as client:
        created = client.post("/v1/trees", json={"external_ref": NASTY, "species": NASTY, "metadata": metadata})
        assert created.status_code == 201, created.text
        tree_id = created.json()["id"]
        patched = client.patch(f"/v1/trees/{tree_id}", json={"metadata": {NASTY + "2": NASTY}},
                               headers={"If-Match": created.headers["ETag"]})
        assert patched.status_code == 200, patched.text
        body, headers = _multipart([(b"label", NASTY.encode(), None),
                                    (b"photos", photo.read_bytes(), (NASTY + ".jpg").encode())])
        surface = client.post(f"/v1/trees/{tree_id}/surfaces", content=body, headers=headers)
        assert surface.status_code == 201, surface.text
        read = client.get(f"/v1/trees/{tree_id}").json()
        listed = client.get("/v1/trees", params={"external_ref": NASTY}).json()["trees"]
        read_surface = client.get(f"/v1/surfaces/{surface.json()['id']}").json()
    assert read["external_ref"] == NASTY and read["species"] == NASTY
    assert read["metadata"] == {**metadata, NASTY + "2": NASTY}
    assert [t["id"] for t in listed] == [tree_id] and listed[0]["metadata"] == read["metadata"]
    assert read_surface["label"] == NASTY
    assert read_surface["images"][0]["file_name"] == NASTY + ".jpg"
