"""sift-chroma served by a real `barkid serve` (BARKID_DESCRIPTOR=sift-chroma, its vocabulary
trained on the never-enrolled surfaces): readiness names it, enrolled surfaces identify their tree
from held-out photos, and a grey photo gets the 422 photo-without-colour problem before any
work, on identify and on enroll, changing nothing; a bulk job fails such a photo with the reason."""

from __future__ import annotations

import io
import zipfile

import cv2
import numpy as np
import pytest

from indexer.core.channels import RED_CHROMATICITY
from indexer.core.signatures import make_backend, preset
from indexer.pipeline.enroll import train_vocabulary_from
from indexer.pipeline.photos import discover_photos
from indexer.serving.vocabularies import load_signature_conf, save_vocabulary
from indexer.store.database import Store, default_database_url
from tests.app.conftest import ENROLLED, NEVER_ENROLLED, VOCABULARY_K, Server, assert_problem, split
from tests.app.test_recovery import wait_for_job
from tests.app.test_tree_decision import enroll_each, identify
from tests.support.databases import database_snapshot, query_rows
from tests.support.forest import copy_prepared

DESCRIPTOR = "sift-chroma"


@pytest.fixture(scope="module")
def prepared(vocabulary_template, synth_crops, tmp_path_factory):
    """The template's data directory (its keys) with a sift-chroma vocabulary and conf beside SIFT's."""
    copy = copy_prepared(vocabulary_template, tmp_path_factory.mktemp("chroma") / "data")
    store = Store(default_database_url(copy.data_dir), copy.data_dir)
    backend, conf = make_backend(DESCRIPTOR), preset(DESCRIPTOR)
    items = [i for s in NEVER_ENROLLED for i in discover_photos(synth_crops / s, progress=False)]
    save_vocabulary(store, train_vocabulary_from(items, backend, conf, k=VOCABULARY_K, progress=False),
                    signature_conf=conf)
    assert load_signature_conf(store, backend.model_id).channel == RED_CHROMATICITY
    store.dispose()
    return copy


@pytest.fixture(scope="module")
def server(prepared):
    server = Server(prepared.data_dir, {"BARKID_DESCRIPTOR": DESCRIPTOR}).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def trees(server, keys, synth_crops) -> dict[str, int]:
    return enroll_each(server, keys.enroll, synth_crops)


def grey_jpeg(photo) -> bytes:
    """The photo as a one-channel grey JPEG."""
    grey = cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2GRAY)
    return cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()


def test_readiness_names_sift_chroma_and_its_model(server, trees):
    answer = server.client().get("/readyz")
    assert answer.status_code == 200, answer.text
    status = answer.json()["status"]
    assert status["descriptor"] == DESCRIPTOR and status["descriptor_model"].startswith("sift-chroma:opencv-")
    assert status["images"] > 0


def test_held_out_photos_name_their_tree(server, keys, trees, synth_crops):
    with server.client(keys.identify) as client:
        for label, tree_id in trees.items():
            body = identify(client, split(synth_crops, label)[1][0]).json()
            assert body["descriptor_model"].startswith("sift-chroma:"), body
            assert body["novel"] is False and body["candidates"][0]["tree_id"] == tree_id, body


def test_a_grey_photo_is_a_422_problem_on_identify_and_enroll_and_changes_nothing(server, keys, trees, synth_crops):
    photo = split(synth_crops, ENROLLED[0])[1][1]
    data = grey_jpeg(photo)
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED).ndim == 2
    before = database_snapshot(server.database)
    with server.client(keys.admin) as client:
        answer = client.post("/v1/identify", files={"photo": ("grey.jpg", data, "image/jpeg")})
        assert_problem(answer, 422, "grey.jpg", "no colour", type="photo-without-colour")
        (surface_id,), = query_rows(server.database, "SELECT id FROM surfaces WHERE label = :label", label=ENROLLED[0])
        answer = client.post(f"/v1/surfaces/{surface_id}/images",
                             files=[("photos", ("grey.jpg", data, "image/jpeg"))])
        assert_problem(answer, 422, "no colour", type="photo-without-colour")
    assert database_snapshot(server.database) == before


def test_a_bulk_job_fails_a_grey_photo_with_the_reason_and_enrolls_the_colour_one(server, keys, trees, synth_crops):
    label = ENROLLED[1]
    grey, colour = split(synth_crops, label)[1]
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr(f"{label}/grey.jpg", grey_jpeg(grey))
        archive.write(colour, f"{label}/{colour.name}")
    with server.client(keys.enroll) as client:
        accepted = client.post("/v1/enrollments", files={"archive": ("bulk.zip", buffer.getvalue(), "application/zip")})
        assert accepted.status_code == 202, accepted.text
        job = wait_for_job(client, accepted.json()["id"], lambda j: j["status"] not in ("queued", "running"))
    items = {item["file_name"].rsplit("/", 1)[-1]: item for item in job["items"]}
    assert (job["done"], job["failed"]) == (1, 1), job
    assert items["grey.jpg"]["status"] == "failed" and "no colour" in items["grey.jpg"]["error"], items
    assert items[colour.name]["status"] == "done" and items[colour.name]["image_id"] is not None, items
