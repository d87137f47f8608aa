"""`SignatureSlots`: how many signature computations run at once, and how many wait for one.

A signature of a large photo takes seconds and hundreds of megabytes; without a bound, a burst of
uploads takes every core and the memory with it. A request holds a slot while it computes; when
every slot is taken it waits in a short queue, and when the queue is full too it is refused at
once with `Busy` (the service answers 503 with Retry-After) instead of piling up. A photo is
decoded inside its slot too (`decoding` counts the decodes in progress, `peak_decoding` the most
at once), so the bound covers the decode's memory as well as the signature's.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager


class Busy(RuntimeError):
    """Every signature slot and every queue place is taken; try again after `retry_after_s`."""

    def __init__(self, slots: int, queue: int, retry_after_s: int) -> None:
        super().__init__(f"the service is busy: all {slots} signature slots are taken and {queue} requests "
                         f"wait for one; try again in {retry_after_s} s")
        self.retry_after_s = retry_after_s


class SignatureSlots:
    """At most `slots` holders at once and at most `queue` callers waiting for a slot."""

    def __init__(self, slots: int, queue: int, retry_after_s: int = 1) -> None:
        if slots < 1 or queue < 0 or retry_after_s < 1:
            raise ValueError(f"need slots >= 1, queue >= 0, retry_after_s >= 1; got {slots}, {queue}, {retry_after_s}")
        self.slots, self.queue, self.retry_after_s = int(slots), int(queue), int(retry_after_s)
        self._free = threading.Semaphore(self.slots)
        self._lock = threading.Lock()
        self._waiting = 0
        self._background_waiting = 0
        self.decodes = 0  # decodes in progress
        self.peak_decodes = 0  # the most decodes that ran at once

    @property
    def background_waiting(self) -> int:
        """Background holders (`hold_waiting`) waiting for a slot now."""
        return self._background_waiting

    @property
    def waiting(self) -> int:
        """Callers waiting for a slot now."""
        return self._waiting

    def acquire(self) -> None:
        """Take a slot, waiting in the queue when none is free; Busy when the queue is full too."""
        if self._free.acquire(blocking=False):
            return
        with self._lock:
            if self._waiting >= self.queue:
                raise Busy(self.slots, self._waiting, self.retry_after_s)
            self._waiting += 1
        try:
            self._free.acquire()
        finally:
            with self._lock:
                self._waiting -= 1

    def release(self) -> None:
        self._free.release()

    @contextmanager
    def hold(self) -> Iterator[None]:
        """A slot for the duration of the block (see `acquire`)."""
        self.acquire()
        try:
            yield
        finally:
            self.release()

    @contextmanager
    def hold_waiting(self) -> Iterator[None]:
        """A slot for the duration of the block, waiting however long it takes and outside the
        queue's bound: for background work (bulk enrollment), which has nobody to answer 503 to."""
        with self._lock:
            self._background_waiting += 1
        try:
            self._free.acquire()
        finally:
            with self._lock:
                self._background_waiting -= 1
        try:
            yield
        finally:
            self.release()

    @contextmanager
    def decoding(self) -> Iterator[None]:
        """A photo's decode, counted (`decodes`, `peak_decodes`); run it inside a held slot."""
        with self._lock:
            self.decodes += 1
            self.peak_decodes = max(self.peak_decodes, self.decodes)
        try:
            yield
        finally:
            with self._lock:
                self.decodes -= 1
