"""Small contract edges, pinned on a real `barkid serve`: an id is ASCII digits alone, a date is
ISO 8601 (not a number of seconds), an over-long If-Match is a 422 like any malformed header; and
settings that cannot work stop `barkid serve` at start-up with the variable named."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pydantic import ValidationError

from app.settings import Settings
from tests.app.conftest import REPO, assert_problem, free_port


@pytest.mark.parametrize("raw_id", ["%201", "1%20", "+1", "1_0", "%EF%BC%91", "0x1", "1.0"])
def test_an_id_with_anything_but_ascii_digits_is_422(server, keys, raw_id):
    with server.client(keys.admin) as client:
        for path in (f"/v1/trees/{raw_id}", f"/v1/surfaces/{raw_id}", f"/v1/images/{raw_id}"):
            assert_problem(client.get(path), 422, type="validation-error")


@pytest.mark.parametrize("value", ["0.5", "1700000000", "tomorrow", "2026-13"])
def test_updated_since_that_is_not_an_iso_date_is_422(server, keys, value):
    with server.client(keys.identify) as client:
        assert_problem(client.get("/v1/trees", params={"updated_since": value}), 422, "updated_since",
                       type="validation-error")


@pytest.mark.parametrize("value", ["2026-05-04", "2026-05-04T09:30:00Z", "2026-05-04T09:30:00.5+02:00"])
def test_updated_since_takes_iso_dates_and_times(server, keys, value):
    with server.client(keys.identify) as client:
        assert client.get("/v1/trees", params={"updated_since": value}).status_code == 200


def test_an_over_long_if_match_is_422_not_412(server, keys):
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "long-if-match"})
        assert tree.status_code == 201, tree.text
        answer = client.patch(f"/v1/trees/{tree.json()['id']}", json={"species": "elm"},
                              headers={"If-Match": '"' + "x" * 300 + '"'})
        assert_problem(answer, 422, "If-Match", type="validation-error")
        assert client.get(f"/v1/trees/{tree.json()['id']}").json()["species"] is None


@pytest.mark.parametrize("variable, value, words", [
    ("BARKID_CORS_ORIGINS", '["https://field.example.org"]', "not an origin"),
    ("BARKID_CORS_ORIGINS", "https://field.example.org/app", "not an origin"),
    ("BARKID_DATABASE_URL", "mysql://db/barkid", "SQLite or PostgreSQL"),
    ("BARKID_DATABASE_URL", "not a url", "not a database URL"),
    ("BARKID_MAX_UPLOAD_BYTES", str(10**12), "larger than max_bulk_bytes"),
    ("BARKID_MAX_PHOTOS_PER_REQUEST", "5000", "files one form may hold"),
])
def test_a_setting_that_cannot_work_stops_serve_at_start_with_a_clear_message(tmp_path, variable, value, words):
    run = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(free_port()),
                          "--data-dir", str(tmp_path / "data")], cwd=REPO, capture_output=True, text=True,
                         timeout=60, env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), variable: value})
    assert run.returncode == 2, run.stderr[-2000:]
    assert "bad settings, not started" in run.stderr and words in run.stderr, run.stderr[-2000:]
    assert variable in run.stderr or "settings:" in run.stderr
    assert not (tmp_path / "data").exists()  # nothing was created


@pytest.mark.parametrize("origins", ["", "*", "https://field.example.org", "https://a.org, http://127.0.0.1:8080",
                                     "http://[::1]:8000"])
def test_origins_and_star_are_accepted(origins):
    assert Settings(cors_origins=origins).cors_origins == origins


def test_a_json_list_of_origins_is_refused_by_the_settings_object():
    with pytest.raises(ValidationError, match="not an origin"):
        Settings(cors_origins='["https://field.example.org"]')
