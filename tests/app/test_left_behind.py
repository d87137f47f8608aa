"""Nothing left behind by the real service: deletes remove photo files no row references any
more (a file shared by two surfaces stays while one references it), and a restart sweeps orphan
files, stray temporary files and a surface without photos (its label is free again) and makes
the data dir and the database and index files private."""

from __future__ import annotations

import os
import sqlite3
import stat
import subprocess
import sys
import time

import pytest

from models.files import pid_namespace
from tests.app.conftest import files_under, split
from tests.support.server import Server


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir).start()
    yield server
    server.stop()


def upload(client, path: str, *photos):
    return client.post(path, files=[("photos", (p.name, p.read_bytes(), "image/jpeg")) for p in photos],
                       params={"allow_duplicate": "true"})


def stored_files(server: Server) -> set[str]:
    return files_under(server.data_dir / "images")


def image_path(server: Server, image_id: int) -> str:
    with sqlite3.connect(f"file:{server.database}?mode=ro", uri=True) as db:
        (path,) = db.execute("SELECT path FROM images WHERE id = ?", (image_id,)).fetchone()
    return path.removeprefix("images/")


def test_deletes_remove_photo_files_but_keep_one_another_surface_still_uses(server, keys, synth_crops):
    shared, own = split(synth_crops, "EL-tree-1_frame-1")[0][:2]
    with server.client(keys.enroll) as client:
        first = client.post("/v1/trees", json={"external_ref": "FILES-tree-1"}).json()["id"]
        second = client.post("/v1/trees", json={"external_ref": "FILES-tree-2"}).json()["id"]
        a = upload(client, f"/v1/trees/{first}/surfaces", shared, own)
        b = upload(client, f"/v1/trees/{second}/surfaces", shared)
    assert a.status_code == 201 and b.status_code == 201, (a.text, b.text)
    shared_id, own_id = (i["id"] for i in a.json()["images"])
    shared_file, own_file = image_path(server, shared_id), image_path(server, own_id)
    assert shared_file == image_path(server, b.json()["images"][0]["id"])  # one content-addressed file
    assert {shared_file, own_file} <= stored_files(server)

    with server.client(keys.admin) as admin:
        assert admin.delete(f"/v1/images/{own_id}").status_code == 200
        assert own_file not in stored_files(server)
        assert admin.delete(f"/v1/trees/{first}").status_code == 200
        assert shared_file in stored_files(server)  # the second tree's photo still uses it
        assert admin.delete(f"/v1/surfaces/{b.json()['id']}").status_code == 200
        assert shared_file not in stored_files(server)


def test_a_restart_sweeps_what_a_crash_left_and_makes_the_files_private(server, keys, synth_crops):
    photo = split(synth_crops, "RP-tree-1_frame-1")[0][0]
    with server.client(keys.enroll) as client:
        tree = client.post("/v1/trees", json={"external_ref": "SWEEP-tree-1"}).json()["id"]
        assert upload(client, f"/v1/trees/{tree}/surfaces", photo).status_code == 201  # SWEEP-tree-1_frame-1
    server.kill()
    data_dir = server.data_dir
    # What a crash can leave: an empty surface (its label would be the next frame), an orphan
    # photo file, a half-written temporary file of a process that is gone; and an older
    # version's world-readable files.
    with sqlite3.connect(server.database) as db:
        db.execute("INSERT INTO surfaces (tree_id, label, created) VALUES (?, 'SWEEP-tree-1_frame-2', "
                   "'2026-01-01 00:00:00')", (tree,))
    orphan = data_dir / "images" / "ee" / ("ee" * 32 + ".jpg")
    orphan.parent.mkdir(parents=True, exist_ok=True)
    orphan.write_bytes(b"\xff\xd8\xff left by a crash")
    two_hours_ago = time.time() - 7200  # older than the grace age: no process is still writing it
    os.utime(orphan, (two_hours_ago, two_hours_ago))
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    temporary = data_dir / f".barkid.bow.faiss.{gone.pid}-{pid_namespace()}-0123abcd.tmp"
    temporary.write_bytes(b"half an index")
    # A young temporary file of a writer in another container (its own pids): not this start's to judge.
    elsewhere = "0" * 8 if pid_namespace() != "0" * 8 else "f" * 8
    foreign = data_dir / "images" / "ee" / f".{'ef' * 32}.jpg.{gone.pid}-{elsewhere}-0123abcd.tmp"
    foreign.write_bytes(b"half a photo of another replica")
    for path in (data_dir / "barkid.sqlite", data_dir / "barkid.bow.faiss", *data_dir.glob("images/*/*")):
        os.chmod(path, 0o644)
    for path in (data_dir, *data_dir.glob("images/*")):
        os.chmod(path, 0o755)

    server.start()
    assert not orphan.exists() and not temporary.exists()
    assert foreign.exists()
    foreign.unlink()
    with server.client(keys.enroll) as client:
        answer = client.get(f"/v1/trees/{tree}")
        assert answer.status_code == 200, answer.text
        surfaces = answer.json()["surfaces"]
        assert [s["label"] for s in surfaces] == ["SWEEP-tree-1_frame-1"]
        second = upload(client, f"/v1/trees/{tree}/surfaces", split(synth_crops, "RP-tree-1_frame-1")[0][1])
    assert second.status_code == 201 and second.json()["label"] == "SWEEP-tree-1_frame-2", second.text
    assert stat.S_IMODE(data_dir.stat().st_mode) == 0o700
    for name in ("barkid.sqlite", "barkid.sqlite-wal", "barkid.sqlite-shm", "barkid.bow.faiss",
                 "barkid.bow.faiss.json", "barkid.votes.faiss", "barkid.votes.faiss.json",
                 "barkid.votes.faiss.photos.npz"):
        assert stat.S_IMODE((data_dir / name).stat().st_mode) == 0o600, name
    new_photo = data_dir / "images" / image_path(server, second.json()["images"][0]["id"])
    assert stat.S_IMODE(new_photo.stat().st_mode) == 0o600
    for path in data_dir.rglob("*"):  # photos, uploads, every folder: the owner alone
        assert stat.S_IMODE(path.stat().st_mode) == (0o700 if path.is_dir() else 0o600), path
