"""A real `barkid serve` in a subprocess (uvicorn on a free 127.0.0.1 port), started, stopped
and SIGKILLed: the one process-management code of the service tests, the crash tests and the
fault benchmark (`benchmarks/faults.py`)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`barkid serve` in a subprocess (real uvicorn), with its log in <data_dir>/../server-N.log."""

    def __init__(self, data_dir: Path, extra_env: dict[str, str] | None = None,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.data_dir = data_dir
        self.extra_args = extra_args
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(extra_env or {})}
        self.process: subprocess.Popen | None = None
        self.starts = 0

    @property
    def database(self) -> Path | str:
        """The server's database: the URL it was given (BARKID_DATABASE_URL), else the SQLite
        file of its data dir."""
        return self.env.get("BARKID_DATABASE_URL") or self.data_dir / "barkid.sqlite"

    def start(self, timeout: float = 60.0) -> Server:
        self.starts += 1
        self.log_path = self.data_dir.parent / f"server-{self.port}-{self.starts}.log"
        log = open(self.log_path, "wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--data-dir", str(self.data_dir), "--log-level", "warning", *self.extra_args],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.kill()
        raise RuntimeError(f"server did not start in {timeout} s:\n{self.log()}")

    def log(self, tail: int = 4000) -> str:
        return self.log_path.read_text(errors="replace")[-tail:]

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (a crash)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(10)

    def stop(self) -> None:
        """SIGTERM: graceful shutdown (the worker stops, the index is saved)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()

    def client(self, key: str | None = None, timeout: float = 60.0) -> httpx.Client:
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)


PROBLEM_BASE = "https://barkid.dev/problems/"


def assert_problem(answer: httpx.Response, status: int, *words: str, type: str | None = None) -> dict:
    """The RFC 9457 problem document of an error answer: its status, content type and the five
    standard members; `words` must be in `detail`, `type` is the problem type's name."""
    assert answer.status_code == status, answer.text
    assert answer.headers["content-type"] == "application/problem+json", answer.headers
    body = answer.json()
    assert set(body) >= {"type", "title", "status", "detail", "instance"}, body
    assert body["status"] == status and body["instance"] == answer.request.url.path, body
    assert body["type"].startswith(PROBLEM_BASE), body
    if type is not None:
        assert body["type"] == PROBLEM_BASE + type, body
    for word in words:
        assert word in body["detail"], body["detail"]
    return body


def wait_until(condition, timeout: float, what: str):
    """Poll `condition` every 0.1 s until it returns something true (returned), or fail with `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        assert time.monotonic() < deadline, what
        time.sleep(0.1)


def wait_while_progressing(condition, progress, stall_s: float, cap_s: float, what: str):
    """Poll `condition` like `wait_until`, but fail with `what` only when `progress()` (any
    comparable snapshot of the work's state) has not changed for `stall_s`, or after `cap_s` in
    all: a slow machine's work that keeps moving is waited for, a stuck one is not."""
    start = last_change = time.monotonic()
    seen = progress()
    while True:
        value = condition()
        if value:
            return value
        now_state = progress()
        now = time.monotonic()
        if now_state != seen:
            seen, last_change = now_state, now
        assert now - last_change < stall_s, f"{what} (no progress for {stall_s:.0f} s; last state {seen!r})"
        assert now - start < cap_s, f"{what} (still moving after {cap_s:.0f} s; last state {seen!r})"
        time.sleep(0.1)
