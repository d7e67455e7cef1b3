"""Devices: creation, profile validation and changes (audited), lookups."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.audit import service as audit
from app.calibrations.models import Calibration
from app.core.db import utcnow
from app.core.errors import AppError, calibration_error_problem
from app.devices.models import Device
from app.devices.schemas import DeviceCreate, DevicePatch, DeviceRead
from app.grids.models import Grid
from app.numerics.errors import ParameterError
from app.numerics.params import FitParams


def resolve_params(
    profile: Mapping[str, Any], overrides: Mapping[str, Any] | None = None, *, field: str
) -> FitParams:
    """The profile's parameters with ``overrides`` on top; 422 naming ``field.<name>``."""
    merged = {**profile, **(overrides or {})}
    preset = merged.get("preset")
    if preset is not None and not isinstance(preset, str):
        raise AppError(
            422,
            f"preset must be a string, got {preset!r}",
            errors=[{"field": f"{field}.preset", "message": "must be a string"}],
        )
    try:
        return FitParams.resolve(preset, merged)
    except ParameterError as exc:
        raise calibration_error_problem(exc, prefix=field) from None
    except TypeError as exc:  # a field of the wrong kind that the dataclass cannot take
        raise AppError(
            422, f"invalid {field}: {exc}", errors=[{"field": field, "message": str(exc)}]
        ) from None


def not_found(device_id: str) -> AppError:
    return AppError(404, f"device {device_id!r} does not exist")


def get_device(session: Session, device_id: str, *, for_update: bool = False) -> Device:
    device = session.get(Device, device_id, with_for_update=for_update)
    if device is None:
        raise not_found(device_id)
    return device


def lock_device(session: Session, device_id: str) -> Device:
    """Serialise writers of one device: ``SELECT … FOR UPDATE`` (SQLite holds the db lock)."""
    device = session.scalar(
        select(Device)
        .where(Device.id == device_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    )
    if device is None:
        raise not_found(device_id)
    return device


def active_versions(session: Session, device_ids: list[str]) -> dict[str, int]:
    if not device_ids:
        return {}
    rows = session.execute(
        select(Calibration.device_id, Calibration.version).where(
            Calibration.device_id.in_(device_ids), Calibration.status == "active"
        )
    )
    return {device_id: version for device_id, version in rows}


@dataclass(frozen=True)
class Due:
    """Whether a device needs recalibrating, and why; the active calibration's age."""

    due: bool
    reasons: list[str]
    age_seconds: float | None


def all_due(session: Session, now: datetime | None = None) -> dict[str, Due]:
    """:func:`due_status` of every device (the ``/metrics`` gauges)."""
    return due_status(session, list(session.scalars(select(Device).order_by(Device.id))), now)


def due_status(
    session: Session, devices: list[Device], now: datetime | None = None
) -> dict[str, Due]:
    """Recalibration due: no active calibration, an active calibration whose plate
    (``valid_from``) is older than the profile's ``max_age_days``, or a latest plate that
    fails the stability test (``drifting``). Two queries for any number of devices."""
    if not devices:
        return {}
    now = now or utcnow()
    ids = [d.id for d in devices]
    active = {
        device_id: (version, valid_from)
        for device_id, version, valid_from in session.execute(
            select(Calibration.device_id, Calibration.version, Calibration.valid_from).where(
                Calibration.device_id.in_(ids), Calibration.status == "active"
            )
        )
    }
    latest = (
        select(Grid.device_id, func.max(Grid.created_at).label("at"))
        .where(Grid.device_id.in_(ids))
        .group_by(Grid.device_id)
        .subquery()
    )
    verdicts: dict[str, tuple[str, Any]] = {}
    for device_id, grid_id, stability in session.execute(
        select(Grid.device_id, Grid.id, Grid.stability)
        .join(latest, (Grid.device_id == latest.c.device_id) & (Grid.created_at == latest.c.at))
        .order_by(Grid.id)
    ):
        verdicts[device_id] = (grid_id, (stability or {}).get("verdict"))
    out = {}
    for device in devices:
        reasons = []
        age = None
        if device.id not in active:
            reasons.append("no active calibration")
        else:
            version, valid_from = active[device.id]
            age = (now - valid_from).total_seconds()
            try:
                limit = resolve_params(device.profile, field="profile").max_age_days
            except AppError:
                limit = None
            if limit is not None and age > limit * 86400.0:
                reasons.append(
                    f"active calibration version {version} is {age / 86400.0:.1f} days old "
                    f"(max_age_days {limit:g})"
                )
        grid = verdicts.get(device.id)
        if grid is not None and grid[1] == "drifting":
            reasons.append(f"latest plate {grid[0]} fails the stability test (drifting)")
        out[device.id] = Due(bool(reasons), reasons, age)
    return out


def to_read(device: Device, active_version: int | None, due: Due | None = None) -> DeviceRead:
    return DeviceRead(
        id=device.id,
        name=device.name,
        description=device.description,
        unit=device.unit,
        profile=device.profile,
        active_version=active_version,
        resolved_params=resolve_params(device.profile, field="profile").to_dict(),
        due=due.due if due is not None else active_version is None,
        due_reasons=(
            due.reasons
            if due is not None
            else ["no active calibration"]
            if active_version is None
            else []
        ),
        created_at=device.created_at,
        updated_at=device.updated_at,
    )


def create_device(session: Session, body: DeviceCreate, *, actor: str) -> Device:
    resolve_params(body.profile, field="profile")
    if session.get(Device, body.id) is not None:
        raise AppError(409, f"a device with id {body.id!r} already exists")
    device = Device(
        id=body.id,
        name=body.name,
        description=body.description,
        unit=body.unit,
        profile=dict(body.profile),
    )
    session.add(device)
    session.flush()
    audit.record(session, "device.create", actor=actor, device_id=device.id, profile=device.profile)
    return device


def update_device(session: Session, device_id: str, body: DevicePatch, *, actor: str) -> Device:
    device = get_device(session, device_id, for_update=True)
    changes = body.model_dump(exclude_unset=True)
    if "profile" in changes:
        if changes["profile"] is None:
            raise AppError(
                422,
                "profile must be an object, got null",
                errors=[{"field": "profile", "message": "must be an object"}],
            )
        resolve_params(changes["profile"], field="profile")
    for name in ("name", "description"):
        if changes.get(name) is None and name in changes:
            raise AppError(
                422,
                f"{name} must be a string, got null",
                errors=[{"field": name, "message": "must be a string"}],
            )
    before = {name: getattr(device, name) for name in changes}
    for name, value in changes.items():
        setattr(device, name, value)
    if changes:
        device.updated_at = utcnow()
        action = "device.profile" if "profile" in changes else "device.update"
        audit.record(
            session, action, actor=actor, device_id=device.id, before=before, after=changes
        )
    session.flush()
    return device


def list_devices(session: Session, *, limit: int, after: str | None) -> list[Device]:
    query = select(Device).order_by(Device.id).limit(limit)
    if after is not None:
        query = query.where(Device.id > after)
    return list(session.scalars(query))
