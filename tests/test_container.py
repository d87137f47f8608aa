"""The container's invariants, read from Dockerfile, .dockerignore and compose.yaml (no Docker
daemon needed): an empty database unless the demo is asked for, a health check with a start
period, a non-root user owning a 0700 data volume, the `postgres` extra, and a compose file whose
service waits for a healthy PostgreSQL."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import tomllib

import httpx
import pytest

from tests.support.server import REPO, Server

yaml = pytest.importorskip("yaml")


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments left out."""
    joined = re.sub(r"\\\n(\s*#.*\n)*", " ", (REPO / "Dockerfile").read_text())
    lines = [line.strip() for line in joined.splitlines()]
    return [(word.upper(), rest.strip()) for word, _, rest in
            (line.partition(" ") for line in lines if line and not line.startswith("#"))]


def last(name: str) -> str:
    found = [args for word, args in instructions() if word == name]
    assert found, f"no {name} in the Dockerfile"
    return found[-1]


def exec_form(args: str) -> list[str]:
    return json.loads(args) if args.startswith("[") else shlex.split(args)


def compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_the_image_serves_an_empty_database_unless_the_demo_is_asked_for():
    command = exec_form(last("CMD"))
    assert command[:2] == ["barkid", "serve"] and "0.0.0.0" in command
    assert not any("demo" in arg for arg in command), command
    env = " ".join(args for word, args in instructions() if word == "ENV")
    assert "DEMO" not in env.upper() and not any(word == "ENTRYPOINT" for word, _ in instructions())


def test_the_health_check_has_a_start_period_and_probes_a_health_route():
    check = last("HEALTHCHECK")
    options = dict(re.findall(r"--([a-z-]+)=(\S+)", check.split(" CMD ", 1)[0]))
    assert re.fullmatch(r"\d+[smh]", options.get("start-period", "")), check
    probe = " ".join(exec_form(check.split(" CMD ", 1)[1]))
    assert re.search(r"http://127\.0\.0\.1:8000/(healthz|readyz)", probe), probe


def test_the_service_runs_as_a_non_root_user_owning_a_0700_data_volume():
    user = last("USER").split(":")[0]
    assert user not in {"root", "0", ""}
    assert json.loads(last("VOLUME")) == ["/data"]
    setup = " ".join(args for word, args in instructions() if word == "RUN")
    assert re.search(r"install -d (?=.*-m 0700)(?=.*-o barkid)[^&]*/data", setup), setup
    assert "--uid 10001" in setup and user in {"10001", "barkid"}


def test_the_image_installs_the_postgres_extra_and_what_the_client_needs():
    setup = " ".join(args for word, args in instructions() if word == "RUN")
    assert "pip install --no-cache-dir '.[postgres]'" in setup
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert any(dependency.startswith("psycopg") for dependency in project["optional-dependencies"]["postgres"])
    assert any(dependency.startswith("httpx") for dependency in project["dependencies"])  # barkid client


def test_the_build_context_leaves_out_local_state_but_keeps_what_the_image_copies():
    ignored = {line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    assert {".git", ".venv", "data", "tests", "**/__pycache__", ".pytest_cache"} <= ignored
    copied = {source for word, args in instructions() if word == "COPY" for source in args.split()[:-1]}
    assert copied == {"pyproject.toml", "README.md", "app", "indexer", "models", "migrations"}
    assert not copied & ignored


def test_compose_runs_the_service_after_a_healthy_postgres():
    services = compose()["services"]
    postgres, barkid = services["postgres"], services["barkid"]
    assert postgres["image"].split(":")[0] == "postgres"
    assert "pg_isready" in " ".join(postgres["healthcheck"]["test"])
    assert barkid["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert barkid["build"] == "."
    url = barkid["environment"]["BARKID_DATABASE_URL"]
    assert "postgresql+psycopg://" in url and "@postgres:5432/" in url
    mounts = {volume.split(":")[1]: volume.split(":")[0] for volume in [*postgres["volumes"], *barkid["volumes"]]}
    assert set(mounts) == {"/var/lib/postgresql/data", "/data"}
    assert set(mounts.values()) <= set(compose()["volumes"])
    assert "DEMO" not in json.dumps(barkid.get("command", "")).upper()
    assert barkid["environment"]["BARKID_DEMO_IF_EMPTY"].endswith(":-false}")


def test_compose_runs_three_replicas_behind_one_proxy_port_on_one_shared_volume():
    services = compose()["services"]
    barkid, proxy = services["barkid"], services["proxy"]
    assert barkid["deploy"]["replicas"] == "${BARKID_REPLICAS:-3}"
    assert "ports" not in barkid  # reached through the proxy only
    assert proxy["image"].split(":")[0] == "caddy" and proxy["ports"] == ["${BARKID_PORT:-8000}:8000"]
    source, target = proxy["volumes"][0].split(":")[:2]
    assert target == "/etc/caddy/Caddyfile"
    caddyfile = (REPO / source).read_text()
    assert "dynamic a" in caddyfile and "name barkid" in caddyfile and "port 8000" in caddyfile
    assert [v.split(":")[1] for v in barkid["volumes"]] == ["/data"]  # one volume, shared by every replica


def test_the_documented_first_admin_key_command_names_the_compose_service():
    command = "docker compose exec barkid barkid keys create --role admin"
    assert "barkid" in compose()["services"]
    for doc in ("README.md", "docs/operations.md"):
        assert command in (REPO / doc).read_text(), doc


def test_a_fresh_empty_service_is_alive_not_ready_until_a_vocabulary_is_stored(tmp_path, synth_small):
    """What the image runs on a new volume: no demo, no key; alive (the probe passes) but not
    ready (no vocabulary), the data dir 0700; `barkid index vocab`, run beside it as the
    deployment docs say, makes it ready without a restart."""
    probe = exec_form(last("HEALTHCHECK").split(" CMD ", 1)[1])
    assert probe[0] == "python"
    server = Server(tmp_path / "data").start()
    try:
        command = [sys.executable, *(arg.replace("127.0.0.1:8000", f"127.0.0.1:{server.port}") for arg in probe[1:])]
        assert subprocess.run(command, timeout=30).returncode == 0
        ready = httpx.get(server.url + "/readyz", timeout=30)
        assert ready.status_code == 503 and any("model not loaded" in r for r in ready.json()["reasons"])
        assert not (server.data_dir / "demo").exists()
        keys = subprocess.run([sys.executable, "-m", "app.cli", "keys", "list", "--data-dir", str(server.data_dir)],
                              cwd=REPO, capture_output=True, text=True, timeout=60)
        assert keys.returncode == 0 and keys.stdout.split()[:2] == ["id", "role"] and len(keys.stdout.splitlines()) == 1
        vocab = subprocess.run([sys.executable, "-m", "app.cli", "index", "vocab", str(synth_small / "EL-tree-1_frame-1"),
                                "--k", "64", "--data-dir", str(server.data_dir)], cwd=REPO, capture_output=True, timeout=300)
        assert vocab.returncode == 0, vocab.stderr[-2000:]
        ready = httpx.get(server.url + "/readyz", timeout=60)
        assert ready.status_code == 200, ready.text
        assert (server.data_dir.stat().st_mode & 0o777) == 0o700
    finally:
        server.stop()
    assert subprocess.run(command, timeout=30, capture_output=True).returncode != 0
