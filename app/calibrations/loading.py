"""A calibration's model: loaded into the per-process cache, and exported as a document.

The transform endpoints, ``GET …/drift`` and the history browser all load models
here, into one :class:`ModelCache` (``app.state.models``), and the API's
``…/model`` and the browser's download serve the one :func:`model_export`.
Calibrations are immutable, so a cached entry is never stale.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.calibrations import service
from app.calibrations.core import model_from_dict
from app.calibrations.models import Calibration
from app.core.errors import AppError
from app.core.metrics import MODEL_CACHE
from app.devices import service as devices
from app.numerics.models import CalibrationModel

CACHE_HIT, CACHE_MISS = MODEL_CACHE.labels("hit"), MODEL_CACHE.labels("miss")
MODEL_FORMAT = "calib-model/1"


@dataclass(frozen=True)
class LoadedCalibration:
    """A loaded model with what its answers must say about it: whether it passed the
    profile's acceptance thresholds (``version=N`` may serve one that did not)."""

    calibration_id: int
    device_id: str
    version: int
    model: CalibrationModel
    extrapolation: str
    content_hash: str
    accepted: bool = True
    rejection_reasons: tuple[str, ...] = field(default=())


class ModelCache:
    """Loaded models by calibration id (LRU)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._entries: OrderedDict[int, LoadedCalibration] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, calibration_id: int) -> LoadedCalibration | None:
        with self._lock:
            entry = self._entries.get(calibration_id)
            if entry is not None:
                self._entries.move_to_end(calibration_id)
        (CACHE_HIT if entry is not None else CACHE_MISS).inc()
        return entry

    def put(self, entry: LoadedCalibration) -> None:
        with self._lock:
            self._entries[entry.calibration_id] = entry
            self._entries.move_to_end(entry.calibration_id)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)


def _read(session: Session, calibration: Calibration) -> LoadedCalibration:
    # Only the model column: the row may have been read without it (it is deferred).
    document = session.scalar(select(Calibration.model).where(Calibration.id == calibration.id))
    return LoadedCalibration(
        calibration_id=calibration.id,
        device_id=calibration.device_id,
        version=calibration.version,
        model=model_from_dict(document or {}),
        extrapolation=str(calibration.params.get("extrapolation", "flag")),
        content_hash=calibration.content_hash,
        accepted=bool(calibration.accepted),
        rejection_reasons=tuple(calibration.rejection_reasons or ()),
    )


def load(session: Session, models: ModelCache, calibration: Calibration) -> LoadedCalibration:
    """The calibration's model from the cache, else read, loaded and cached."""
    entry = models.get(calibration.id)
    if entry is None:
        entry = _read(session, calibration)
        models.put(entry)
    return entry


def load_id(session: Session, models: ModelCache, calibration_id: int) -> LoadedCalibration:
    """:func:`load` by calibration id (404 if there is none)."""
    entry = models.get(calibration_id)
    if entry is None:
        calibration = session.get(Calibration, calibration_id)
        if calibration is None:
            raise AppError(404, f"calibration {calibration_id} does not exist")
        entry = _read(session, calibration)
        models.put(entry)
    return entry


def load_version(
    session: Session, models: ModelCache, device_id: str, version: int
) -> LoadedCalibration:
    """:func:`load` by device and version (404 if the device has no such version)."""
    return load(session, models, service.get_calibration(session, device_id, version))


@dataclass(frozen=True)
class ModelExport:
    """The exported model of one calibration; ``content_hash`` identifies it (ETag)."""

    content_hash: str
    document: dict[str, Any]


def model_export(session: Session, device_id: str, version: int) -> ModelExport:
    """``GET …/calibrations/{version}/model`` and the history browser's download: load it
    with ``app.numerics.serialize.load_model(document["model"])``."""
    device = devices.get_device(session, device_id)
    calibration = service.get_calibration(session, device_id, version, with_model=True)
    document = {
        "format": calibration.model.get("format", MODEL_FORMAT),
        "device": device_id,
        "version": version,
        "content_hash": calibration.content_hash,
        "unit": device.unit,
        "params": calibration.params,
        "valid_from": calibration.valid_from,
        "model": calibration.model,
    }
    return ModelExport(calibration.content_hash, document)
