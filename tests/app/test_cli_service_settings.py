"""`barkid calibrate` and `barkid index` score as the service of the same settings does: a real
`barkid calibrate` process under a fusion reads the companion plan from the service's settings
object (BARKID_COMPANION_*), so its calibration record applies to that service."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.app.conftest import NEVER_ENROLLED
from tests.support.server import REPO


def calibrate(data_dir, synth_crops, env: dict[str, str]) -> dict:
    run = subprocess.run(
        [sys.executable, "-m", "app.cli", "calibrate", "--data-dir", str(data_dir), "--descriptor", "sift+deepbark",
         "--positives", str(synth_crops / NEVER_ENROLLED[0]), "--negatives", str(synth_crops / NEVER_ENROLLED[1]),
         "--dry-run", "--json", "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(REPO), **env})
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout)


@pytest.mark.parametrize("keypoints, shortlist, recorded", [
    ("123", "7", {"keypoints": 123, "shortlist": 7}),
    ("off", "off", None),  # the full companion, as the service then runs it
])
def test_a_command_line_calibration_records_the_companion_plan_of_the_service_settings(
        prepared, synth_crops, keypoints, shortlist, recorded):
    record = calibrate(prepared.data_dir, synth_crops, {"BARKID_COMPANION_KEYPOINTS": keypoints,
                                                        "BARKID_COMPANION_SHORTLIST": shortlist})
    assert "+deepbark" in record["descriptor_model"]
    assert record["companion"] == recorded


def test_a_bad_service_setting_stops_calibrate_with_the_variable_named(prepared, synth_crops):
    run = subprocess.run([sys.executable, "-m", "app.cli", "calibrate", "--data-dir", str(prepared.data_dir),
                          "--positives", str(synth_crops), "--negatives", str(synth_crops)],
                         cwd=REPO, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(REPO), "BARKID_COMPANION_KEYPOINTS": "0"})
    assert run.returncode == 2, run.stderr[-2000:]
    assert "BARKID_COMPANION_KEYPOINTS" in run.stderr
