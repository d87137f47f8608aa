"""`benchmarks/sightings.py --http` end to end on a small fill: a real `barkid serve` answers the
tree's pages over HTTP (from its data dir's SQLite file, or from a PostgreSQL database given by
URL), the figures are printed, the server is stopped on the way out, and a work folder that
already holds identifications is refused."""

from __future__ import annotations

import re
import subprocess
import sys

import httpx
import pytest

from tests.support.server import REPO

KINDS = ("newest", "deep", "own_key")


def _run(work, identifications: int, *flags: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "benchmarks/sightings.py", *flags, "--work", str(work),
               "--identifications", str(identifications), "--trees", "7"]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=240)


def _assert_figures(done: subprocess.CompletedProcess, identifications: int) -> None:
    """Every page kind's line in the function and over HTTP; last, the worst HTTP p95."""
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    for prefix in ("sightings", "sightings_http"):
        for kind in KINDS:
            pattern = rf"{prefix} identifications={identifications} kind={kind} p50_ms=\d+\.\d\d p95_ms=\d+\.\d\d"
            assert any(re.fullmatch(pattern, line) for line in lines), (pattern, lines)
    http_p95 = [float(re.search(r"p95_ms=(\S+)", line)[1]) for line in lines if line.startswith("sightings_http")]
    last = rf"sightings identifications={identifications} http_page_p95_ms=\d+\.\d\d"
    assert re.fullmatch(last, lines[-1]), lines[-1]
    assert float(lines[-1].rsplit("=", 1)[1]) == max(http_p95)


def _assert_stopped(work) -> None:
    """The one server the run started (its log names its port) no longer answers."""
    logs = list(work.glob("server-*-1.log"))
    assert len(logs) == 1, logs
    port = logs[0].name.split("-")[1]
    with pytest.raises(httpx.TransportError):
        httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2)


def test_http_mode_times_each_page_kind_from_a_real_server_and_stops_it(tmp_path):
    _assert_figures(_run(tmp_path, 400, "--http"), 400)
    assert (tmp_path / "data" / "barkid.sqlite").is_file()  # the service's own database in its data dir
    _assert_stopped(tmp_path)


def test_http_mode_serves_the_pages_from_a_postgresql_database(postgres, tmp_path):
    url = postgres.create_database()
    try:
        _assert_figures(_run(tmp_path, 400, "--http", "--url", url), 400)
        assert not (tmp_path / "data" / "barkid.sqlite").exists()
        _assert_stopped(tmp_path)
    finally:
        postgres.drop_database(url)


def test_a_work_folder_already_holding_identifications_is_refused(tmp_path):
    assert _run(tmp_path, 20).returncode == 0
    again = _run(tmp_path, 20)
    assert again.returncode != 0 and "already holds identifications" in again.stderr
    assert "kind=" not in again.stdout
