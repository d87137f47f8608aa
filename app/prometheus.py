"""Prometheus metrics of one service instance (text exposition format at GET /metrics).

Each app gets its own registry, so several apps in one process (tests) do not share counters.
Besides the service's own series, the registry holds prometheus_client's process, platform and
garbage-collector collectors (`process_*`, `python_info`, `python_gc_*`), and every HTTP request
is counted and timed by method, route template (`/v1/trees/{tree_id}`, never the raw path:
bounded label values) and status class (`2xx` … `5xx`).
"""

from __future__ import annotations

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)

IDENTIFY_STAGES = ("signature", "prefilter", "rerank", "total")
# Seconds; identify is expected in the 50 ms - 2 s range, enrollment of one photo similar.
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4, 12.8)
# Methods a route serves; any other method is counted as "other" (label values stay bounded).
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class Metrics:
    """The counters and histograms the routes and the enrollment worker update."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        # The default collectors, registered on this registry (the global ones stay on the global).
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)
        self.http_requests = Counter(
            "barkid_http_requests", "HTTP requests answered, by method, route template and status class.",
            ["method", "route", "status_class"], registry=self.registry,
        )
        self.http_request_seconds = Histogram(
            "barkid_http_request_seconds", "Time to answer an HTTP request, by method, route template and "
            "status class.", ["method", "route", "status_class"], buckets=LATENCY_BUCKETS, registry=self.registry,
        )
        self.identify_seconds = Histogram(
            "barkid_identify_stage_seconds",
            "Time per identify stage (signature, BoW prefilter, GV rerank, total).",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.identifications = Counter(
            "barkid_identifications", "Identify queries answered, by outcome.", ["outcome"], registry=self.registry
        )
        self.enrolled_images = Counter(
            "barkid_enrolled_images", "Photos enrolled, by path (api or bulk job).", ["source"], registry=self.registry
        )
        self.enroll_seconds = Histogram(
            "barkid_enroll_image_seconds", "Time to enroll one photo.", buckets=LATENCY_BUCKETS, registry=self.registry
        )
        self.enroll_failures = Counter(
            "barkid_enroll_failures", "Photos that could not be enrolled, by path.", ["source"], registry=self.registry
        )
        self.http_errors = Counter(
            "barkid_http_errors", "Error responses, by status code.", ["status"], registry=self.registry
        )
        self.jobs_active = Gauge(
            "barkid_enrollment_jobs_active", "Bulk enrollment jobs queued or running.", registry=self.registry
        )
        self.catalogue = Gauge(
            "barkid_catalogue", "Enrolled trees, surfaces, images, indexed images.", ["kind"], registry=self.registry
        )
        self.index_generation = Gauge(
            "barkid_index_generation", "Generation of the in-memory BoW index.", registry=self.registry
        )
        for stage in IDENTIFY_STAGES:  # expose all series from the start, at zero
            self.identify_seconds.labels(stage=stage)
        for outcome in ("known", "novel"):
            self.identifications.labels(outcome=outcome)
        for source in ("api", "bulk"):
            self.enrolled_images.labels(source=source)
            self.enroll_failures.labels(source=source)

    def observe_identify(self, timings_ms: dict[str, float], novel: bool) -> None:
        """Record one identify answer: its per-stage times (milliseconds) and its outcome."""
        for stage in IDENTIFY_STAGES:
            if stage in timings_ms:
                self.identify_seconds.labels(stage=stage).observe(timings_ms[stage] / 1000.0)
        self.identifications.labels(outcome="novel" if novel else "known").inc()

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        """Count and time one answered request (`route`: its template)."""
        labels = {"method": method if method in HTTP_METHODS else "other", "route": route,
                  "status_class": f"{status // 100}xx"}
        self.http_requests.labels(**labels).inc()
        self.http_request_seconds.labels(**labels).observe(seconds)

    def set_catalogue(self, status: dict) -> None:
        """Copy `Identifier.status()` counts into the gauges."""
        for kind in ("trees", "surfaces", "images", "indexed_images"):
            if kind in status:
                self.catalogue.labels(kind=kind).set(status[kind])
        if "index_generation" in status:
            self.index_generation.set(status["index_generation"])

    def render(self) -> bytes:
        """The registry in Prometheus text format."""
        return generate_latest(self.registry)
