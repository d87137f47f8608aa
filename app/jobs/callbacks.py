"""End-of-job callbacks: the job summary POSTed to the job's `callback_url` once it ends, from a
thread of its own (the worker never waits on a client's server), retried with backoff, and a
delivery record kept on the job (`callback`) so that a restart sends the unsettled ones again."""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import httpx

from app.jobs.summary import job_summary
from app.problems import BadRequest
from app.settings import Settings
from indexer.serving.enrollment_jobs import ENDED, find_job
from indexer.store.database import Store
from indexer.store.schema import utcnow

log = logging.getLogger("barkid.jobs")

# A callback URL: http or https, no spaces or control characters (the rest is checked by `checked_callback_url`).
# No control character and no white space of either regex engine: Python's `\s` and JSON
# Schema's (ECMA) differ (U+0085, U+FEFF), so the class is spelled out for both to agree.
CALLBACK_URL_PATTERN = (r"^[hH][tT][tT][pP][sS]?://"
                        r"[^\x00-\x20\x7f-\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]+$")
MAX_CALLBACK_URL = 2000


def checked_callback_url(url: str | None) -> str | None:
    """`url` when it is an absolute http(s) URL with a host that httpx can send to; 400 otherwise
    (checked before any photo is read)."""
    if url is None:
        return None
    try:
        parsed = httpx.URL(url)
        ok = (parsed.scheme in ("http", "https") and bool(parsed.host) and len(url) <= MAX_CALLBACK_URL
              and (parsed.port is None or 1 <= parsed.port <= 65535))
    except Exception:  # httpx.InvalidURL and the errors of odd ports or hosts
        ok = False
    if not ok:
        raise BadRequest(f"callback_url {url[:200]!r} is not an absolute http:// or https:// URL with a host")
    return url


def new_delivery() -> dict[str, Any]:
    """The delivery record of a callback not tried yet."""
    return {"state": "pending", "attempts": 0, "last_status": None, "last_error": None, "delivered_at": None}


class CallbackSender:
    """One thread that POSTs the summary of each ended job to its `callback_url`.

    Deliveries are tried `callback_attempts` times, waiting `callback_backoff_s`, then twice as long
    before each further try; a 2xx answer settles it. Every try is written to the job's delivery
    record, so a restart sends the unsettled ones again (`EnrollmentWorker.recover`). `busy(job_id)`
    says the worker is still on that job (its summary would not be final yet).
    """

    def __init__(self, store: Store, settings: Settings, busy: Callable[[int], bool]) -> None:
        self.store = store
        self.settings = settings
        self.busy = busy
        self._due: list[tuple[float, int]] = []  # (time.monotonic() when due, job id), a heap
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="barkid-callbacks", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def notify(self, job_id: int, delay_s: float = 0.0) -> None:
        """Deliver the callback of `job_id` (if it has one and has ended) after `delay_s`."""
        with self._lock:
            heapq.heappush(self._due, (time.monotonic() + delay_s, job_id))
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                ready = self._due[0][1] if self._due and self._due[0][0] <= now else None
                if ready is not None:
                    heapq.heappop(self._due)
                wait = None if ready is not None else (self._due[0][0] - now if self._due else 60.0)
            if ready is None:
                self._wake.wait(wait)
                self._wake.clear()
                continue
            try:
                again = self._deliver(ready)
            except Exception:  # a database hiccup: try again later, never end the thread
                log.exception("callback of enrollment job %s", ready)
                again = self.settings.callback_backoff_s
            if again is not None:
                self.notify(ready, again)

    def _deliver(self, job_id: int) -> float | None:
        """One try; the delay before the next one, or None when settled (or nothing to send)."""
        if self.busy(job_id):
            return 0.2
        with self.store.sessionmaker() as session:
            job = find_job(session, job_id)
            if job is None or job.callback_url is None or job.status not in ENDED:
                return None
            record = dict(job.callback) if isinstance(job.callback, dict) else new_delivery()
            if record.get("state") != "pending":
                return None
            url = job.callback_url
            body = job_summary(session, job).model_dump(mode="json")
        status: int | None = None
        error: str | None = None
        try:
            with httpx.Client(timeout=self.settings.callback_timeout_s, follow_redirects=False,
                              trust_env=False) as client:
                answer = client.post(url, json=body, headers={"User-Agent": "barkid"})
            status = answer.status_code
            if not 200 <= status < 300:
                error = f"answered {status}"
        except Exception as exc:  # unreachable, refused, timed out, a URL httpx cannot use
            error = f"{type(exc).__name__}: {exc}"[:500]
        record["attempts"] = int(record.get("attempts") or 0) + 1
        record["last_status"], record["last_error"] = status, error
        if error is None:
            record["state"], record["delivered_at"] = "delivered", utcnow().isoformat()
        elif record["attempts"] >= self.settings.callback_attempts:
            record["state"] = "failed"
        with self.store.session() as session:
            job = find_job(session, job_id)
            if job is not None:
                job.callback = record
        if record["state"] == "delivered":
            log.info("enrollment job %s: callback delivered (%s)", job_id, status)
            return None
        if record["state"] == "failed":
            log.warning("enrollment job %s: callback given up after %s tries: %s", job_id, record["attempts"], error)
            return None
        return self.settings.callback_backoff_s * 2 ** (record["attempts"] - 1)

