"""Slow clients against a real `barkid serve` on 127.0.0.1 (slowloris): how long a connection
that trickles its headers, or its body, one byte at a time is held, and what a normal client
gets meanwhile.

    .venv/bin/python benchmarks/slow_clients.py [--connections 200] [--trickle-s 0.5]
                                                [--header-timeout 10] [--body-timeout 30]

`--connections` sockets trickle a request head (one header byte per `--trickle-s` each) and as
many send a complete head of `POST /v1/trees` with an enroll key, then trickle its body. A
normal client asks `/healthz` every 0.2 s meanwhile. Prints, per kind: the answers the slow
connections got, the seconds each was held (p50 / max) against the timeout, the normal client's
latency p50 / p95 / max before and during the attack, and the CPU with its ISA flags.
"""

from __future__ import annotations

import argparse
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from identify import cpu_description  # noqa: E402

from tests.support.server import REPO, Server  # noqa: E402


def _latencies(url: str, stop: threading.Event, out: list[float], failures: list[str]) -> None:
    with httpx.Client(timeout=30) as client:
        while not stop.is_set():
            started = time.perf_counter()
            try:
                status = client.get(url + "/healthz").status_code
                if status != 200:
                    failures.append(str(status))
            except httpx.HTTPError as error:
                failures.append(type(error).__name__)
            out.append((time.perf_counter() - started) * 1000)
            stop.wait(0.2)


def _trickle(port: int, heads: list[bytes], trickle_s: float, limit_s: float) -> list[tuple[float, str]]:
    """Open one socket per head, send the head, then one byte per `trickle_s` on each; returns
    (seconds held, first answer line or 'closed') per socket."""
    selector = selectors.DefaultSelector()
    opened: dict[socket.socket, float] = {}
    for head in heads:
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(head)
        sock.setblocking(False)
        selector.register(sock, selectors.EVENT_READ)
        opened[sock] = time.monotonic()
    results: list[tuple[float, str]] = []
    deadline = time.monotonic() + limit_s
    while opened and time.monotonic() < deadline:
        for key, _ in selector.select(timeout=trickle_s):
            sock = key.fileobj
            try:
                data = sock.recv(65536)
            except OSError:
                data = b""
            results.append((time.monotonic() - opened.pop(sock), data.split(b"\r\n", 1)[0].decode() or "closed"))
            selector.unregister(sock)
            sock.close()
        for sock in list(opened):
            try:
                sock.send(b"a")
            except OSError:
                pass
    for sock, since in opened.items():
        results.append((time.monotonic() - since, "still open"))
        sock.close()
    return results


def _report(kind: str, results: list[tuple[float, str]], timeout: float) -> None:
    held = np.array([r[0] for r in results])
    answers: dict[str, int] = {}
    for _, answer in results:
        answers[answer] = answers.get(answer, 0) + 1
    print(f"{kind}: {len(results)} connections; held p50 {np.percentile(held, 50):.1f} s, max {held.max():.1f} s "
          f"(timeout {timeout:g} s, ratio max/timeout {held.max() / timeout:.2f}); answers {answers}")


def _percentiles(name: str, values: list[float]) -> None:
    if values:
        print(f"normal client {name}: {len(values)} requests, p50 {np.percentile(values, 50):.1f} ms, "
              f"p95 {np.percentile(values, 95):.1f} ms, max {max(values):.1f} ms")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connections", type=int, default=200)
    parser.add_argument("--trickle-s", type=float, default=0.5)
    parser.add_argument("--header-timeout", type=float, default=10.0)
    parser.add_argument("--body-timeout", type=float, default=30.0)
    args = parser.parse_args()
    cpu = cpu_description()
    print(f"CPU: {cpu['model']}; ISA: {' '.join(cpu['isa'])}")
    with tempfile.TemporaryDirectory() as work:
        data_dir = Path(work) / "data"
        server = Server(data_dir, extra_env={"BARKID_HEADER_TIMEOUT_S": str(args.header_timeout),
                                             "BARKID_BODY_TIMEOUT_S": str(args.body_timeout)}).start()
        try:
            key = subprocess.run([sys.executable, "-m", "app.cli", "keys", "create", "--role", "enroll",
                                  "--data-dir", str(data_dir)], cwd=REPO, check=True, capture_output=True,
                                 text=True).stdout.split()[-1]
            before: list[float] = []
            during: list[float] = []
            failures: list[str] = []
            stop = threading.Event()
            _latencies_for(server.url, 5.0, before, failures)
            normal = threading.Thread(target=_latencies, args=(server.url, stop, during, failures))
            normal.start()
            head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: "
            body = (b"POST /v1/trees HTTP/1.1\r\nHost: x\r\nX-API-Key: " + key.encode() + b"\r\nContent-Type: "
                    b"application/json\r\nContent-Length: 100000\r\n\r\n{\"external_ref\": \"")
            limit = 3 * max(args.header_timeout, args.body_timeout) + 10
            heads = _trickle(server.port, [head] * args.connections, args.trickle_s, limit)
            bodies = _trickle(server.port, [body] * args.connections, args.trickle_s, limit)
            stop.set()
            normal.join()
        finally:
            server.stop()
    _report("slow head", heads, args.header_timeout)
    _report("slow body", bodies, args.body_timeout)
    _percentiles("before", before)
    _percentiles("during", during)
    print(f"normal client failures during the attack: {len(failures)} {sorted(set(failures))}")
    return 0


def _latencies_for(url: str, seconds: float, out: list[float], failures: list[str]) -> None:
    stop = threading.Event()
    threading.Timer(seconds, stop.set).start()
    _latencies(url, stop, out, failures)


if __name__ == "__main__":
    raise SystemExit(main())
