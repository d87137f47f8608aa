"""`benchmarks/sightings.py --http` end to end on a small fill: a real `barkid serve` answers the
tree's pages over HTTP, the figures are printed, the server is stopped on the way out, and a work
folder that already holds identifications is refused."""

from __future__ import annotations

import re
import subprocess
import sys

import httpx
import pytest

from tests.support.server import REPO

KINDS = ("newest", "deep", "own_key")


def _run(work, identifications: int, http: bool = True) -> subprocess.CompletedProcess:
    command = [sys.executable, "benchmarks/sightings.py", *(["--http"] if http else []), "--work", str(work),
               "--identifications", str(identifications), "--trees", "7"]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=240)


def test_http_mode_times_each_page_kind_from_a_real_server_and_stops_it(tmp_path):
    done = _run(tmp_path, 400)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    for prefix in ("sightings", "sightings_http"):
        for kind in KINDS:
            pattern = rf"{prefix} identifications=400 kind={kind} p50_ms=\d+\.\d\d p95_ms=\d+\.\d\d"
            assert any(re.fullmatch(pattern, line) for line in lines), (pattern, lines)
    http_p95 = [float(re.search(r"p95_ms=(\S+)", line)[1]) for line in lines if line.startswith("sightings_http")]
    assert re.fullmatch(r"sightings identifications=400 http_page_p95_ms=\d+\.\d\d", lines[-1]), lines[-1]
    assert float(lines[-1].rsplit("=", 1)[1]) == max(http_p95)
    logs = list(tmp_path.glob("server-*-1.log"))
    assert len(logs) == 1, logs
    port = logs[0].name.split("-")[1]
    with pytest.raises(httpx.TransportError):  # stopped: nothing listens on its port any more
        httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2)


def test_a_work_folder_already_holding_identifications_is_refused(tmp_path):
    assert _run(tmp_path, 20, http=False).returncode == 0
    again = _run(tmp_path, 20, http=False)
    assert again.returncode != 0 and "already holds identifications" in again.stderr
    assert "kind=" not in again.stdout
