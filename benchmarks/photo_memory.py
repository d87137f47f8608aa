"""Peak memory of a real `barkid serve` for one large photo: the server process's peak resident
set (VmHWM, reset before each request through /proc/<pid>/clear_refs) while it identifies or
enrolls a photo near the 40 MP cap, per format.

    .venv/bin/python benchmarks/photo_memory.py [--work-dir TMPDIR/barkid-photo-memory] [--side 6292]
        [--descriptor sift+deepbark]

Photos (all `--side`² pixels, 39.6 MP by default): a PNG of 8-bit RGB, a PNG of 16-bit RGBA, a
JPEG and a WebP of the same picture. Prints per photo and route: the answer's status, the
process's resident set before the request and its peak during it (MB), against the 600 MB
target, and the CPU with its ISA flags.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from faults import make_forest  # noqa: E402
from identify import cpu_description  # noqa: E402

from tests.support.server import Server  # noqa: E402

TARGET_MB = 600


def photos(side: int) -> dict[str, tuple[str, bytes]]:
    """(file name, bytes) per kind: blocks of noise (32 px), so that even the PNGs stay under the
    20 MB upload cap; memory goes with the pixels, not the content."""
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (side // 32 + 1, side // 32 + 1, 3), dtype=np.uint8)
    picture = np.ascontiguousarray(small.repeat(32, 0).repeat(32, 1)[:side, :side])
    deep = np.dstack([picture.astype(np.uint16) * 257, np.full((side, side), 65535, np.uint16)])
    return {
        "png-rgb8": ("big.png", cv2.imencode(".png", picture)[1].tobytes()),
        "png-rgba16": ("big16.png", cv2.imencode(".png", deep)[1].tobytes()),
        "jpeg": ("big.jpg", cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()),
        "webp": ("big.webp", cv2.imencode(".webp", picture, [cv2.IMWRITE_WEBP_QUALITY, 80])[1].tobytes()),
    }


def memory_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of `pid`, MB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "barkid-photo-memory")
    parser.add_argument("--side", type=int, default=6292)
    parser.add_argument("--descriptor", help="the served descriptor (BARKID_DESCRIPTOR; default: the service's)")
    args = parser.parse_args()
    cpu = cpu_description()
    print(f"CPU: {cpu['model']}; ISA: {' '.join(cpu['isa'])}")
    args.work_dir.mkdir(parents=True, exist_ok=True)
    prepared, _ = make_forest(args.work_dir)
    server = Server(prepared.data_dir, {"BARKID_DESCRIPTOR": args.descriptor} if args.descriptor else None).start()
    rows = []
    try:
        with httpx.Client(base_url=server.url, headers={"X-API-Key": prepared.keys.admin}, timeout=600) as client:
            for kind, (name, data) in photos(args.side).items():
                tree = client.post("/v1/trees", json={"external_ref": f"memory-{kind}"}).json()["id"]
                for route, call in (
                    ("identify", lambda: client.post("/v1/identify", files={"photo": (name, data)})),
                    ("createSurface", lambda: client.post(f"/v1/trees/{tree}/surfaces",
                                                          files=[("photos", (name, data))])),
                ):
                    Path(f"/proc/{server.process.pid}/clear_refs").write_text("5")  # resets VmHWM
                    before, _ = memory_mb(server.process.pid)
                    status = call().status_code
                    _, peak = memory_mb(server.process.pid)
                    rows.append((kind, len(data) / 2**20, route, status, before, peak))
    finally:
        server.stop()
    print(f"{args.side}×{args.side} = {args.side * args.side / 1e6:.1f} MP")
    print("| photo | MB | route | status | RSS before MB | peak MB | peak / 600 MB |")
    print("|---|---|---|---|---|---|---|")
    for kind, size, route, status, before, peak in rows:
        print(f"| {kind} | {size:.1f} | {route} | {status} | {before:.0f} | {peak:.0f} | {peak / TARGET_MB:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
