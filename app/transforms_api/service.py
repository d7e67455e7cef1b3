"""Which calibration a transform request uses, and loading its model (cached)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.calibrations import service as calibrations
from app.calibrations.core import model_from_dict
from app.calibrations.models import Calibration
from app.core.db import Database
from app.core.errors import AppError
from app.devices import service as devices
from app.transforms_api.cache import LoadedCalibration, ModelCache, ResolverCache

POLICIES = ("flag", "nan", "error")


@dataclass(frozen=True)
class Selector:
    """``version=N`` or ``at=T`` or neither (the active version)."""

    version: int | None = None
    at: datetime | None = None


def query_error(name: str, message: str) -> AppError:
    return AppError(422, message, errors=[{"field": f"query.{name}", "message": message}])


def parse_selector(version: str | None, at: str | None) -> Selector:
    if version is not None and at is not None:
        raise query_error("version", "give either version or at, not both")
    if version is not None:
        if not version.isdigit() or int(version) < 1:
            raise query_error(
                "version", f"query parameter version must be a positive integer, got {version!r}"
            )
        return Selector(version=int(version))
    if at is not None:
        try:
            moment = datetime.fromisoformat(at)
        except ValueError:
            moment = None
        if moment is None or moment.tzinfo is None:
            raise query_error(
                "at",
                f"query parameter at must be an RFC 3339 time with a zone "
                f"(e.g. 2025-03-01T12:00:00Z), got {at!r}",
            )
        return Selector(at=moment)
    return Selector()


def parse_policy(value: str | None, default: str) -> str:
    if value is None:
        return default
    if value not in POLICIES:
        raise query_error(
            "extrapolation",
            f"query parameter extrapolation must be one of 'flag', 'nan', 'error', got {value!r}",
        )
    return value


def parse_inverse_mode(value: str | None) -> bool | None:
    if value is None:
        return None
    if value not in ("fit", "exact"):
        raise query_error(
            "inverse", f"query parameter inverse must be 'fit' or 'exact', got {value!r}"
        )
    return value == "exact"


def _pick(session: Session, device_id: str, selector: Selector) -> Calibration:
    if selector.version is not None:
        return calibrations.get_calibration(session, device_id, selector.version)
    if selector.at is not None:
        devices.get_device(session, device_id)
        return calibrations.resolve_at(session, device_id, selector.at)
    active = calibrations.active_calibration(session, device_id)
    if active is None:
        devices.get_device(session, device_id)
        raise AppError(
            404,
            f"device {device_id!r} has no active calibration; activate a version or pass version=",
        )
    return active


def resolve_and_load(
    db: Database, models: ModelCache, resolver: ResolverCache, device_id: str, selector: Selector
) -> LoadedCalibration:
    """Resolve the selector in the database, then load the model unless cached."""
    stamp = resolver.stamp()  # before the read: an activation committed after it wins
    with db.read_session() as session:
        calibration = _pick(session, device_id, selector)
        calibration_id, version = calibration.id, calibration.version
        if selector.version is None and selector.at is None:
            resolver.put_active(device_id, calibration_id, stamp)
        resolver.put_version(device_id, version, calibration_id)
        cached_entry = models.get(calibration_id)
        if cached_entry is not None:
            return cached_entry
        extrapolation = str(calibration.params.get("extrapolation", "flag"))
        content_hash = calibration.content_hash
        model_dict = session.scalar(
            select(Calibration.model).where(Calibration.id == calibration_id)
        )
    entry = LoadedCalibration(
        calibration_id=calibration_id,
        device_id=device_id,
        version=version,
        model=model_from_dict(model_dict or {}),
        extrapolation=extrapolation,
        content_hash=content_hash,
    )
    models.put(entry)
    return entry


def cached(
    models: ModelCache, resolver: ResolverCache, device_id: str, selector: Selector
) -> tuple[LoadedCalibration | None, bool]:
    """The loaded calibration without touching the database, when the caches allow it,
    and whether the active-version entry behind it is stale (to be revalidated)."""
    if selector.at is not None:
        return None, False
    stale = False
    if selector.version is not None:
        calibration_id = resolver.version(device_id, selector.version)
    else:
        freshness, calibration_id = resolver.active(device_id)
        stale = freshness == "stale"
    if calibration_id is None:
        return None, False
    return models.get(calibration_id), stale
