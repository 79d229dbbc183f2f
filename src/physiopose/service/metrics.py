"""Prometheus metrics (``GET /metrics``, text exposition format).

With several uvicorn worker processes, ``physiopose serve`` sets ``PROMETHEUS_MULTIPROC_DIR`` before the workers
start, every worker writes its values there, and whichever worker answers ``/metrics`` aggregates all of them
(``prometheus_client.multiprocess``). Gauges are summed over live processes.
"""

from __future__ import annotations

import collections
import os
import threading
import time

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0)

OPEN_STREAMS = Gauge("physiopose_open_streams", "WebSocket refinement streams open now", multiprocess_mode="livesum")
FRAMES = Counter("physiopose_frames_total", "Frames refined by streams", ["detected"])
FRAMES_PER_SECOND = Gauge(
    "physiopose_frames_per_second", "Frames refined per second over the last 10 s", multiprocess_mode="livesum"
)
FRAME_LATENCY = Histogram(
    "physiopose_frame_latency_seconds",
    "Server time per streamed frame, from receiving the message to sending the result",
    buckets=LATENCY_BUCKETS,
)
REJECTED = Counter("physiopose_rejected_messages_total", "Stream messages rejected", ["reason"])
STREAM_CLOSES = Counter("physiopose_stream_closes_total", "Streams closed, by WebSocket close code", ["code"])
STATE_STORES = Counter("physiopose_state_stores_total", "Participant bone-ratio states stored", ["result"])
REFINES = Counter("physiopose_refine_requests_total", "POST /v1/refine requests", ["status"])
REFINE_SECONDS = Histogram(
    "physiopose_refine_seconds",
    "POST /v1/refine compute time",
    buckets=(0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120),
)
AUTH_FAILURES = Counter("physiopose_auth_failures_total", "Requests with a missing or invalid API key")


class RateWindow:
    """Frames per second over a sliding window, published to :data:`FRAMES_PER_SECOND`."""

    def __init__(self, window_s: float = 10.0):
        self.window_s = window_s
        self._events: collections.deque[tuple[float, int]] = collections.deque()
        self._lock = threading.Lock()
        self._count = 0
        self._started = time.monotonic()

    def add(self, n: int = 1) -> None:
        self._count += n

    def tick(self) -> float:
        """Close the current bucket (call about once a second) and publish the rate."""
        now = time.monotonic()
        with self._lock:
            self._events.append((now, self._count))
            self._count = 0
            while self._events and self._events[0][0] < now - self.window_s:
                self._events.popleft()
            span = min(self.window_s, now - self._started)
            rate = sum(c for _, c in self._events) / span if span > 0 else 0.0
        FRAMES_PER_SECOND.set(rate)
        return rate


RATE = RateWindow()


def render() -> tuple[bytes, str]:
    """The exposition text of this process, or of all worker processes in multiprocess mode."""
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
        return generate_latest(registry), CONTENT_TYPE_LATEST
    return generate_latest(), CONTENT_TYPE_LATEST


def mark_process_dead(pid: int) -> None:
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        multiprocess.mark_process_dead(pid)
