"""Prometheus metrics of one process (``GET /metrics``).

Request metrics are labelled by route template (``/v1/devices/{device_id}``), never
by raw path, so that the label set stays bounded.
"""

from __future__ import annotations

from collections.abc import Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

REGISTRY = CollectorRegistry(auto_describe=True)

LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
)

REQUESTS = Counter(
    "calib_http_requests_total",
    "HTTP requests by route template, method and status.",
    ("method", "route", "status"),
    registry=REGISTRY,
)
REQUEST_SECONDS = Histogram(
    "calib_http_request_duration_seconds",
    "HTTP request latency by route template.",
    ("method", "route"),
    buckets=LATENCY_BUCKETS,
    registry=REGISTRY,
)
TRANSFORMS = Counter(
    "calib_transforms_total",
    "Transform requests served.",
    ("direction", "encoding"),
    registry=REGISTRY,
)
POINTS = Counter(
    "calib_transform_points_total",
    "Points transformed.",
    ("direction",),
    registry=REGISTRY,
)
FITS = Counter(
    "calib_fits_total",
    "Fits made, by method and outcome.",
    ("method", "outcome"),
    registry=REGISTRY,
)
FIT_SECONDS = Histogram(
    "calib_fit_duration_seconds",
    "Time to fit a calibration (numerics only).",
    buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
    registry=REGISTRY,
)
MODEL_CACHE = Counter(
    "calib_model_cache_total",
    "Model cache lookups.",
    ("result",),
    registry=REGISTRY,
)


def device_gauges(due: Mapping[str, tuple[bool, float | None]]) -> bytes:
    """``calib_active_calibration_age_seconds`` and ``calib_recalibration_due`` per device,
    from ``{device: (due, age_seconds | None)}`` read at scrape time (a registry of its own,
    so that a device deleted or recalibrated since never lingers)."""
    registry = CollectorRegistry(auto_describe=True)
    age = Gauge(
        "calib_active_calibration_age_seconds",
        "Age of the active calibration (now - its valid_from), per device.",
        ("device",),
        registry=registry,
    )
    flag = Gauge(
        "calib_recalibration_due",
        "1 when the device is due for recalibration (see GET /v1/devices/{id}), else 0.",
        ("device",),
        registry=registry,
    )
    for device, (is_due, seconds) in sorted(due.items()):
        if seconds is not None:
            age.labels(device).set(seconds)
        flag.labels(device).set(1.0 if is_due else 0.0)
    return generate_latest(registry)
