"""Backups and integrity checks: ``python -m app backup PATH`` and ``python -m app verify``.

* :func:`backup_sqlite` copies a live SQLite database with sqlite3's online backup
  API: one consistent snapshot (the copy is made inside one read transaction; in
  WAL mode writers go on meanwhile), checked afterwards with ``PRAGMA
  integrity_check``. PostgreSQL is backed up with its own tool (:func:`pg_dump_advice`).
* :func:`verify` reads everything stored and reports every problem found: a grid or
  a calibration whose content no longer matches its content hash, versions of a
  device that are not exactly 1…n, more than one active calibration, and an active
  calibration that is not the one the activations make apply now.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, undefer

from app.calibrations.models import Activation, Calibration
from app.calibrations.service import stored_content_hash
from app.grids import service as grids
from app.grids.models import Grid


class BackupError(RuntimeError):
    """The backup could not be made, or the copy is not sound."""


def sqlite_path(url: str) -> Path:
    database = make_url(url).database
    if not database or database == ":memory:":
        raise BackupError(f"{url} is not a SQLite file")
    return Path(database)


def backup_sqlite(url: str, target: Path, *, overwrite: bool = False) -> int:
    """Copy the SQLite database at ``url`` to ``target`` online; returns the copy's size."""
    source_path = sqlite_path(url)
    if not source_path.exists():
        raise BackupError(f"no database at {source_path}")
    if target.resolve() == source_path.resolve():
        raise BackupError("the backup must not overwrite the database itself")
    if target.exists() and not overwrite:
        raise BackupError(f"{target} exists; remove it or pass --overwrite")
    partial = target.with_name(target.name + ".partial")
    partial.unlink(missing_ok=True)
    source = sqlite3.connect(f"file:{source_path}?mode=ro", uri=True, timeout=60)
    copy = sqlite3.connect(partial)
    try:
        source.backup(copy)  # every page, in one step: one consistent snapshot
        copy.execute("PRAGMA journal_mode=DELETE")  # a self-contained single file
        result = copy.execute("PRAGMA integrity_check").fetchone()
        if result is None or result[0] != "ok":
            raise BackupError(f"the copy failed SQLite's integrity check: {result}")
    finally:
        copy.close()
        source.close()
    partial.replace(target)
    return target.stat().st_size


def pg_dump_advice(url: str, target: str) -> str:
    """How to back a PostgreSQL database up (and restore it) with its own tools."""
    parsed = make_url(url)
    libpq = parsed.set(drivername="postgresql").render_as_string(hide_password=True)
    return (
        "PostgreSQL is backed up with its own tools, which take a consistent snapshot of a\n"
        "live database (pg_dump runs in one repeatable-read transaction):\n\n"
        f"  pg_dump --format=custom --file={target} '{libpq}'\n\n"
        "(give the password with PGPASSWORD or ~/.pgpass). Restore into an empty database,\n"
        "then start the service on it:\n\n"
        f"  pg_restore --no-owner --dbname='<empty database URL>' {target}\n"
    )


@dataclass
class Report:
    """What :func:`verify` checked and the problems it found (empty: all sound)."""

    grids: int = 0
    calibrations: int = 0
    devices: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _mismatch(where: str, actual: str, stored: str) -> str:
    return (
        f"{where}: content does not match its hash (sha256 {actual[:16]}…, stored {stored[:16]}…)"
    )


def _grid_problems(session: Session, report: Report) -> Iterator[str]:
    query = (
        select(Grid)
        .options(undefer(Grid.samples))
        .order_by(Grid.device_id, Grid.id)
        .execution_options(yield_per=16)  # one plate's samples at a time, not all of them
    )
    for grid in session.scalars(query):
        report.grids += 1
        where = f"grid {grid.id} of device {grid.device_id!r}"
        expected = 8 * grid.repetitions * grid.rows * grid.cols * 2
        if len(grid.samples) != expected:
            yield f"{where}: {len(grid.samples)} bytes of samples, expected {expected}"
            session.expunge(grid)
            continue
        samples = np.frombuffer(grid.samples, dtype="<f8").reshape(
            grid.repetitions, grid.rows, grid.cols, 2
        )
        actual = grids.content_hash(grids.plate_of(grid), samples)
        if actual != grid.content_hash:
            yield _mismatch(where, actual, grid.content_hash)
        session.expunge(grid)


def _calibration_problems(session: Session, report: Report) -> Iterator[str]:
    grid_hashes = {gid: h for gid, h in session.execute(select(Grid.id, Grid.content_hash))}
    ids = session.scalars(
        select(Calibration.id).order_by(Calibration.device_id, Calibration.version)
    ).all()
    for calibration_id in ids:
        row = session.execute(
            select(
                Calibration.device_id,
                Calibration.version,
                Calibration.grid_id,
                Calibration.params,
                Calibration.model,
                Calibration.content_hash,
            ).where(Calibration.id == calibration_id)
        ).one()
        report.calibrations += 1
        device_id, version, grid_id, params, model, stored = row
        where = f"calibration {version} of device {device_id!r}"
        grid_hash = grid_hashes.get(grid_id)
        if grid_hash is None:
            yield f"{where}: its grid {grid_id} is missing"
            continue
        actual = stored_content_hash(device_id, version, grid_hash, params, model)
        if actual != stored:
            yield _mismatch(where, actual, stored)


def _version_problems(session: Session, report: Report) -> Iterator[str]:
    counts = session.execute(
        select(
            Calibration.device_id,
            func.count(),
            func.min(Calibration.version),
            func.max(Calibration.version),
            func.count(func.distinct(Calibration.version)),
        ).group_by(Calibration.device_id)
    )
    for device_id, n, lowest, highest, distinct in counts:
        if (lowest, highest, distinct) != (1, n, n):
            have = sorted(
                session.scalars(
                    select(Calibration.version).where(Calibration.device_id == device_id)
                )
            )
            missing = sorted(set(range(1, max(have) + 1)) - set(have))
            yield (
                f"device {device_id!r}: versions are not 1…{n} without gaps or duplicates "
                f"(missing {missing or 'none'}, {n - distinct} duplicated)"
            )


def _active_problems(session: Session, report: Report) -> Iterator[str]:
    active: dict[str, list[int]] = {}
    for device_id, version in session.execute(
        select(Calibration.device_id, Calibration.version).where(Calibration.status == "active")
    ):
        active.setdefault(device_id, []).append(version)
    latest = (
        select(Activation.device_id, func.max(Activation.id).label("last"))
        .group_by(Activation.device_id)
        .subquery()
    )
    last_activated = session.execute(
        select(latest.c.device_id, Calibration.version)
        .join(Activation, Activation.id == latest.c.last)
        .join(Calibration, Calibration.id == Activation.calibration_id)
    )
    applies_now = {device_id: int(version) for device_id, version in last_activated}
    for device_id, versions in sorted(active.items()):
        if len(versions) > 1:
            yield f"device {device_id!r}: {len(versions)} active calibrations ({sorted(versions)})"
        elif applies_now.get(device_id) != versions[0]:
            yield (
                f"device {device_id!r}: calibration {versions[0]} is active but the latest "
                f"activation is of {applies_now.get(device_id) or 'none'}"
            )
    for device_id, version in sorted(applies_now.items()):
        if device_id not in active:
            yield f"device {device_id!r}: the latest activation is of {version}, not active"


def verify(engine: Engine) -> Report:
    """Check everything stored; see the module docstring."""
    report = Report()
    with Session(engine) as session:
        report.devices = len(
            set(session.scalars(select(Calibration.device_id).distinct()))
            | set(session.scalars(select(Grid.device_id).distinct()))
        )
        for check in (_grid_problems, _calibration_problems, _version_problems, _active_problems):
            report.problems.extend(check(session, report))
    return report
