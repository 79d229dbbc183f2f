"""Prometheus metrics (``GET /metrics``, text exposition format).

With several uvicorn worker processes, ``physiopose serve`` sets ``PROMETHEUS_MULTIPROC_DIR`` before the workers
start, every worker writes its values there, and whichever worker answers ``/metrics`` aggregates all of them
(``prometheus_client.multiprocess``). Gauges are summed over live processes.

Rates are the monitoring system's to compute from the counters, e.g. frames per second over the last minute:
``sum(rate(physiopose_frames_total[1m]))``.
"""

from __future__ import annotations

import os

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0)

OPEN_STREAMS = Gauge("physiopose_open_streams", "WebSocket refinement streams open now", multiprocess_mode="livesum")
FRAMES = Counter("physiopose_frames_total", "Frames refined by streams", ["detected"])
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
