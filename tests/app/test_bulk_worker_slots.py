"""The bulk worker decodes a photo only inside a signature slot: with one slot, a request decoding
its photo in that slot and the worker's next photo never decode at the same time, so the slots
bound the decodes' memory as well as the signatures'. The real service objects (settings, store,
identifier, worker thread) on a copy of the prepared data directory; no HTTP."""

from __future__ import annotations

import io
import time

from starlette.datastructures import UploadFile

from app.jobs.staging import BulkUpload
from app.service import Service
from app.settings import Settings
from indexer.core.imageio import decode_image
from tests.app.conftest import NEVER_ENROLLED, photos_of


def wait_until(condition, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_with_one_slot_a_bulk_photo_is_never_decoded_while_a_request_decodes_in_the_slot(prepared, synth_crops):
    service = Service(Settings(data_dir=prepared.data_dir, signature_slots=1, signature_queue=0))
    service.open_store()
    identifier = service.try_identifier()
    assert identifier is not None, service.identifier_error
    slots = service.signature_slots
    photos = photos_of(synth_crops, NEVER_ENROLLED[0])[:2]
    uploads = [UploadFile(io.BytesIO(p.read_bytes()), filename=p.name) for p in photos]
    try:
        with slots.hold(), slots.decoding():  # a request decoding its heavy photo in the one slot
            decode_image(photos[0].read_bytes(), name=photos[0].name, grey=True)
            service.start_bulk_enrollment()
            job = service.bulk.submit(BulkUpload(photos=uploads, tree="SLOT-tree-1", surface="SLOT-tree-1_frame-1"),
                                      key_id=None, descriptor_model=identifier.descriptor_model)
            wait_until(lambda: slots.background_waiting == 1, "the worker to wait for the slot")
            assert slots.peak_decodes == 1  # the worker waits before it decodes, not after
        wait_until(lambda: service.bulk.summary(job.id).status not in ("queued", "running"), "the job")
        summary = service.bulk.summary(job.id)
        assert (summary.status, summary.done, summary.failed) == ("done", len(photos), 0), summary
        assert slots.peak_decodes == 1 and slots.decodes == 0
    finally:
        if service.bulk is not None:
            service.bulk.stop()
        service.close()
