"""Prometheus metrics on a registry of the app's own (two apps in one process do not share counters)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.sessions = Gauge("orinet_sessions", "Streaming sessions alive", registry=self.registry)
        self.connections = Gauge("orinet_connections", "Live WebSocket connections", registry=self.registry)
        self.samples_in = Counter(
            "orinet_samples_in", "IMU samples accepted over WebSocket", ["method"], registry=self.registry
        )
        self.samples_out = Counter(
            "orinet_samples_out", "Quaternions sent over WebSocket", ["method"], registry=self.registry
        )
        self.error_frames = Counter(
            "orinet_error_frames", "WebSocket error frames sent", ["code"], registry=self.registry
        )
        self.inference_latency = Histogram(
            "orinet_inference_latency_seconds",
            "Wall time of one inference-worker round (all sessions it advanced)",
            buckets=(0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0),
            registry=self.registry,
        )
        self.batch_size = Histogram(
            "orinet_batch_size",
            "Requests (one per session) advanced together in one inference-worker round",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024),
            registry=self.registry,
        )
        self.throttled_s = Counter(
            "orinet_stream_throttled_seconds",
            "Seconds WebSocket frames waited for their session's rate cap (ORINET_STREAM_RATE_FACTOR)",
            registry=self.registry,
        )
        self.direct_frames = Counter(
            "orinet_direct_frames",
            "WebSocket frames answered straight from the protocol's callback (runtime.ws_protocol, ORINET_DIRECT_FRAMES)",
            registry=self.registry,
        )
        self.jobs = Counter("orinet_jobs", "Jobs finished", ["kind", "status"], registry=self.registry)
        self.imu_checks = Counter(
            "orinet_imu_checks",
            "Other-IMU checks of sessions with nothing measured (runtime.imu_watch), by result: matches, other, failed",
            ["result"], registry=self.registry,
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
