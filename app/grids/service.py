"""Plate measurements: storing the raw data with its stability report, reading them back."""

from __future__ import annotations

import hashlib
import secrets
import time
from datetime import datetime
from typing import Any

import numpy as np
import orjson
from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from app.core.db import utcnow
from app.core.errors import NUMERIC_FAILURES, AppError, numeric_failure
from app.grids.models import Grid
from app.grids.parsing import ParsedUpload
from app.grids.schemas import GridRead
from app.numerics.errors import CalibrationError
from app.numerics.plate import Measurement, Plate
from app.numerics.stability import linnik_test


def new_grid_id() -> str:
    """Time-ordered ids ("g" + 12 hex digits of milliseconds + 8 random hex), so that
    ordering by id is ordering by upload time."""
    return f"g{int(time.time() * 1000):012x}{secrets.token_hex(4)}"


def samples_bytes(samples: np.ndarray) -> bytes:
    return np.ascontiguousarray(samples, dtype="<f8").tobytes()


def content_hash(plate: Plate, samples: np.ndarray) -> str:
    digest = hashlib.sha256(orjson.dumps(plate.to_dict(), option=orjson.OPT_SORT_KEYS))
    digest.update(samples_bytes(samples))
    return digest.hexdigest()


#: Absurd but finite readings; the stability test's typed errors are reported the same way.
STABILITY_FAILURES: tuple[type[Exception], ...] = (CalibrationError, *NUMERIC_FAILURES)


def stability_report(measurement: Measurement, p: float) -> dict[str, Any]:
    try:
        return linnik_test(measurement.samples, p).to_dict()
    except STABILITY_FAILURES as exc:
        raise numeric_failure(exc, "the stability test failed on these data") from None


def new_grid(
    device_id: str, parsed: ParsedUpload, stability: dict[str, Any], *, actor: str | None
) -> Grid:
    """A grid row (not yet added to a session)."""
    m = parsed.measurement
    now = utcnow()
    return Grid(
        id=new_grid_id(),
        device_id=device_id,
        rows=m.plate.rows,
        cols=m.plate.cols,
        step_x=float(m.plate.step_x),
        step_y=float(m.plate.step_y),
        repetitions=m.repetitions,
        n_missing=int(m.plate.n_nodes - m.n_valid),
        measured_at=parsed.measured_at or now,
        operator=parsed.operator,
        note=parsed.note,
        samples=samples_bytes(m.samples),
        content_hash=content_hash(m.plate, m.samples),
        stability=stability,
        created_at=now,
        created_by=actor,
    )


def get_grid(session: Session, device_id: str, grid_id: str, *, with_data: bool = False) -> Grid:
    query = select(Grid).where(Grid.id == grid_id, Grid.device_id == device_id)
    if with_data:
        query = query.options(undefer(Grid.samples))
    grid = session.scalar(query)
    if grid is None:
        raise AppError(404, f"grid {grid_id!r} of device {device_id!r} does not exist")
    return grid


def list_grids(session: Session, device_id: str, *, limit: int, before: str | None) -> list[Grid]:
    query = select(Grid).where(Grid.device_id == device_id)
    if before is not None:
        query = query.where(Grid.id < before)
    return list(session.scalars(query.order_by(Grid.id.desc()).limit(limit)))


def plate_of(grid: Grid) -> Plate:
    return Plate(grid.rows, grid.cols, grid.step_x, grid.step_y)


def samples_of(grid: Grid) -> np.ndarray:
    flat = np.frombuffer(grid.samples, dtype="<f8")
    return flat.reshape(grid.repetitions, grid.rows, grid.cols, 2).astype(np.float64)


def measurement_of(grid: Grid) -> Measurement:
    return Measurement(plate_of(grid), samples_of(grid))


def nested_measured(samples: np.ndarray) -> list[Any]:
    """(ℓ, rows, cols, 2) → ``M[r][i][j] = [u, v] | None``, as uploaded."""
    nested: list[Any] = samples.tolist()
    for r, i, j in np.argwhere(np.isnan(samples).any(axis=-1)):
        nested[r][i][j] = None
    return nested


def to_read(grid: Grid, *, with_data: bool = False) -> GridRead:
    return GridRead(
        id=grid.id,
        device=grid.device_id,
        plate=plate_of(grid).to_dict(),
        repetitions=grid.repetitions,
        n_missing=grid.n_missing,
        measured_at=grid.measured_at,
        operator=grid.operator,
        note=grid.note,
        stability=grid.stability,
        content_hash=grid.content_hash,
        created_at=grid.created_at,
        created_by=grid.created_by,
        measured=nested_measured(samples_of(grid)) if with_data else None,
    )


def measured_before(grid: Grid, moment: datetime) -> bool:
    return grid.measured_at <= moment
