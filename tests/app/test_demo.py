"""The `make run` path: `barkid serve --demo-if-empty` on an empty data directory enrolls a demo
forest and prints a curl command that identifies a held-out photo."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess

import httpx
import pytest

from tests.app.conftest import Server


@pytest.mark.slow
@pytest.mark.parametrize("environment", [{}, {"BARKID_SIMILARITY_TOLERANCE": "off"}], ids=["defaults", "check-off"])
def test_demo_if_empty_enrolls_a_forest_and_prints_a_working_curl(tmp_path, environment):
    """With the similarity check turned off as well: the demo calibrates as the service scores, so
    the service applies its threshold."""
    server = Server(tmp_path / "data", {"BARKID_DEMO_TREES": "1", **environment}, ("--demo-if-empty",))
    server.start(timeout=300)
    try:
        line = re.search(r"^\s+(curl .+/v1/identify)$", server.log(20000), re.M)
        assert line, server.log()
        command = shlex.split(line.group(1))
        assert command[0] == "curl" and command[-1] == f"{server.url}/v1/identify"
        expected = json.loads((server.data_dir / "demo" / "demo_key.json").read_text())["expected_tree"]
        if shutil.which("curl"):
            body = json.loads(subprocess.run(command, capture_output=True, check=True, timeout=60).stdout)
        else:  # same request without the curl binary
            key = command[command.index("-H") + 1].split(": ", 1)[1]
            photo = command[command.index("-F") + 1].split("@", 1)[1]
            with open(photo, "rb") as handle:
                body = httpx.post(command[-1], headers={"X-API-Key": key}, files={"photo": handle}, timeout=60).json()
        assert body["candidates"][0]["external_ref"] == expected
        assert body["novel"] is False and body["threshold_source"] == "calibrated"
        assert body["ambiguous"] is False and body["margin"] >= body["min_margin"]
    finally:
        server.stop()
