"""`SignatureSlot`: the route dependency that holds one of the service's signature slots.

Identify and enrollment routes declare it; while every slot is taken and the short queue is full,
the request is answered 503 with Retry-After before any photo is decoded
(`indexer.serving.admission.SignatureSlots`).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends

from app.deps import ServiceDep
from app.heap import give_back
from indexer.serving.admission import SignatureSlots


def signature_slot(service: ServiceDep) -> Iterator[SignatureSlots]:
    """Hold a signature slot while the route runs (its photos are decoded in it, counted by
    `SignatureSlots.decoding`); `Busy` (503 + Retry-After) when none can be had."""
    slots = service.signature_slots
    slots.acquire()  # Busy is answered 503 busy with Retry-After (app.problems)
    try:
        yield slots
    finally:
        slots.release()
        give_back()  # a photo's decode and pyramid are freed: hand the memory back (app.heap)


SignatureSlot = Annotated[SignatureSlots, Depends(signature_slot, scope="function")]
