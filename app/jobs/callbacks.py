"""End-of-job callbacks: the job summary POSTed to the job's `callback_url` once it ends, from a
thread of its own (the worker never waits on a client's server), retried with backoff, and a
delivery record kept on the job (`callback`) so that a restart sends the unsettled ones again.

Of processes sharing the database, the one holding the ended job's lease sends its callback (the
worker still finishing a cancelled job's photo holds it too, so the summary is final); the next
try's time is in the record, so a process picking up another's unsettled callback keeps its backoff."""

from __future__ import annotations

import heapq
import logging
import threading
import time
from datetime import UTC, datetime
from typing import Any

import httpx

from app.jobs.summary import job_summary
from app.problems import BadRequest
from app.settings import Settings
from indexer.serving.enrollment_jobs import ENDED, claim_job, find_job, release_lease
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
    record, so a restart sends the unsettled ones again (`EnrollmentWorker.recover`). `owner`
    names this process in the job's lease, taken for each try.
    """

    def __init__(self, store: Store, settings: Settings, owner: str) -> None:
        self.store = store
        self.settings = settings
        self.owner = owner
        # Held through one POST: longer than its timeout, so no other process takes it meanwhile.
        self.lease_s = max(settings.job_lease_seconds, settings.callback_timeout_s + 10.0)
        self._due: list[tuple[float, int]] = []  # (time.monotonic() when due, job id), a heap
        self._scheduled: dict[int, float] = {}  # job id -> when due: one live entry per job
        self._now: set[int] = set()  # jobs to try at once, whatever their record's next try says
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

    def notify(self, job_id: int, delay_s: float = 0.0, *, at_once: bool = False) -> None:
        """Deliver the callback of `job_id` (if it has one and has ended) after `delay_s`; with
        `at_once` (a restart) without waiting for the next try its record names."""
        due = time.monotonic() + delay_s
        with self._lock:
            if at_once:
                self._now.add(job_id)
            if job_id in self._scheduled and self._scheduled[job_id] <= due:
                return
            self._scheduled[job_id] = due
            heapq.heappush(self._due, (due, job_id))
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                ready = self._due[0][1] if self._due and self._due[0][0] <= now else None
                if ready is not None:
                    due, _ = heapq.heappop(self._due)
                    if self._scheduled.get(ready) != due:
                        continue  # replaced by an earlier entry
                    del self._scheduled[ready]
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
        with self.store.session() as session:
            job = find_job(session, job_id)
            if job is None or job.callback_url is None or job.status not in ENDED:
                return None
            record = dict(job.callback) if isinstance(job.callback, dict) else new_delivery()
            if record.get("state") != "pending":
                return None
            wait = _seconds_until(record.get("next_at"))
            if wait > 0 and job_id not in self._now:
                return wait
            if claim_job(session, job_id, self.owner, self.lease_s, statuses=ENDED) is None:
                return 0.2  # its worker is finishing the photo in hand, or another process sends it
            self._now.discard(job_id)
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
        again = self.settings.callback_backoff_s * 2 ** (record["attempts"] - 1)
        record["next_at"] = None if record["state"] != "pending" else datetime.fromtimestamp(
            time.time() + again, UTC).isoformat()
        with self.store.session() as session:
            job = find_job(session, job_id)
            if job is not None:
                job.callback = record
                release_lease(session, job_id, self.owner)
        if record["state"] == "delivered":
            log.info("enrollment job %s: callback delivered (%s)", job_id, status)
            return None
        if record["state"] == "failed":
            log.warning("enrollment job %s: callback given up after %s tries: %s", job_id, record["attempts"], error)
            return None
        return again


def _seconds_until(moment: str | None) -> float:
    """Seconds from now until the ISO instant `moment` (0 when past, absent or unreadable)."""
    if not moment:
        return 0.0
    try:
        return max(0.0, datetime.fromisoformat(moment).timestamp() - time.time())
    except (TypeError, ValueError):
        return 0.0

