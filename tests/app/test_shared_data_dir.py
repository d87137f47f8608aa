"""Two service processes on one data dir and one database (SQLite file and PostgreSQL): a process
that starts while another is writing an upload folder and a photo file it has not committed yet
leaves both alone, and still sweeps the upload folder and the photo file that a crash left hours
ago. The writer is a real second process appending to its files while the new process starts."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.app.conftest import DATABASE_ENGINES, ENROLLED, Server, database_env, split

pytestmark = pytest.mark.parametrize("database_engine", DATABASE_ENGINES, indirect=True, scope="module")

HOURS_AGO = 2 * 3600  # older than the default grace age (1 h)

# Appends a chunk to each file every 50 ms until the stop file appears: a write in progress.
WRITER = """
import sys, time
from pathlib import Path
stop, files = Path(sys.argv[1]), [open(p, "ab") for p in sys.argv[2:]]
Path(str(stop) + ".started").write_text("")
while not stop.exists():
    for f in files:
        f.write(b"\\0" * 4096)
        f.flush()
    time.sleep(0.05)
"""


def left_hours_ago(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    old = time.time() - HOURS_AGO
    os.utime(path, (old, old))
    os.utime(path.parent, (old, old))
    return path


def test_a_starting_process_keeps_another_processs_uploads_and_photos_in_progress_and_sweeps_old_orphans(
        server, keys, synth_crops, service_database_url, tmp_path):
    data_dir = server.data_dir
    with server.client(keys.enroll) as client:  # the running process has rows of its own
        photo = split(synth_crops, ENROLLED[0])[0][0]
        tree = client.post("/v1/trees", json={"external_ref": "SHARED-tree-1"}).json()["id"]
        answer = client.post(f"/v1/trees/{tree}/surfaces", files=[("photos", (photo.name, photo.read_bytes(),
                                                                               "image/jpeg"))])
        assert answer.status_code == 201, answer.text
    # Being written now (by another process): a bulk upload not yet committed as a job, and a
    # photo file whose row is not committed yet.
    uploading = data_dir / "uploads" / "job-0123456789abcdef" / "00000_EL-tree-1_frame-1_front_0.jpg"
    uploading.parent.mkdir(parents=True, exist_ok=True)
    uploading.write_bytes(photo.read_bytes())
    writing = data_dir / "images" / "cd" / ("cd" * 32 + ".jpg")
    writing.parent.mkdir(parents=True, exist_ok=True)
    writing.write_bytes(b"\xff\xd8\xff")
    # Left by a crash two hours ago: an upload that never got its 202, a photo whose row never committed.
    stale_upload = left_hours_ago(data_dir / "uploads" / "job-fedcba9876543210" / "00000_x.jpg", photo.read_bytes())
    stale_photo = left_hours_ago(data_dir / "images" / "ef" / ("ef" * 32 + ".jpg"), b"\xff\xd8\xff crashed")

    stop = tmp_path / "stop"
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(stop), str(uploading), str(writing)])
    second = Server(data_dir, extra_env=database_env(service_database_url))
    try:
        deadline = time.monotonic() + 30
        while not Path(str(stop) + ".started").exists():
            assert writer.poll() is None and time.monotonic() < deadline, "the writer did not start"
            time.sleep(0.05)
        second.start(timeout=150)  # recovery and the start-up sweep run before it answers
        with second.client(keys.enroll) as client:
            assert client.get(f"/v1/trees/{tree}").status_code == 200
    finally:
        stop.write_text("")
        writer.wait(30)
        second.stop()
    assert writer.returncode == 0
    assert uploading.is_file() and uploading.stat().st_size > len(photo.read_bytes())  # written on, never removed
    assert writing.is_file() and writing.stat().st_size > 3
    assert not stale_upload.parent.exists()
    assert not stale_photo.exists()
    with server.client(keys.enroll) as client:  # the first process serves on
        assert client.get(f"/v1/trees/{tree}").json()["surfaces"][0]["image_count"] == 1
