"""SignatureSlots: a bounded number of holders, a bounded queue, refusal beyond it."""

from __future__ import annotations

import threading

import pytest

from indexer.serving.admission import Busy, SignatureSlots


def test_a_full_queue_is_refused_and_a_waiter_gets_the_slot_once_it_is_released():
    slots = SignatureSlots(1, 1, retry_after_s=3)
    entered = threading.Event()
    slots.acquire()  # the one slot, held

    def waiter() -> None:
        with slots.hold():
            entered.set()

    thread = threading.Thread(target=waiter)
    thread.start()
    for _ in range(200):  # until the waiter is queued
        if slots.waiting == 1:
            break
        threading.Event().wait(0.01)
    assert slots.waiting == 1 and not entered.is_set()
    with pytest.raises(Busy) as refused:
        slots.acquire()  # slot taken, queue full
    assert refused.value.retry_after_s == 3
    slots.release()
    thread.join(5)
    assert entered.is_set() and slots.waiting == 0
    with slots.hold():  # free again
        assert slots.waiting == 0


def test_background_work_waits_for_a_slot_whatever_the_queue():
    slots = SignatureSlots(1, 0)
    slots.acquire()
    done = threading.Event()

    def background() -> None:
        with slots.hold_waiting():
            done.set()

    thread = threading.Thread(target=background)
    thread.start()
    assert not done.wait(0.2)  # waits, is not refused
    slots.release()
    thread.join(5)
    assert done.is_set()
