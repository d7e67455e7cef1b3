"""Which calibration a transform request uses, and loading its model (cached)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy.orm import Session

from app.calibrations import loading
from app.calibrations import service as calibrations
from app.calibrations.loading import LoadedCalibration, ModelCache
from app.calibrations.models import Calibration
from app.core.db import Database
from app.core.errors import AppError
from app.core.inputs import parse_positive_int, parse_query_time
from app.devices import service as devices
from app.transforms_api.cache import ResolverCache

POLICIES = ("flag", "nan", "error")


@dataclass(frozen=True)
class Selector:
    """``version=N`` or ``at=T`` or neither (the active version)."""

    version: int | None = None
    at: datetime | None = None
    #: A ``version=`` beyond every database's integer range (as given): no calibration has it.
    impossible: str | None = None


def query_error(name: str, message: str) -> AppError:
    return AppError(422, message, errors=[{"field": f"query.{name}", "message": message}])


def parse_selector(version: str | None, at: str | None) -> Selector:
    if version is not None and at is not None:
        raise query_error("version", "give either version or at, not both")
    if version is not None:
        number = parse_positive_int("version", version)
        if number is None:
            return Selector(impossible=version if len(version) <= 40 else f"{version[:40]}…")
        return Selector(version=number)
    if at is not None:
        return Selector(at=parse_query_time("at", at, dates=False))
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


#: Spellings of a boolean query parameter, as FastAPI reads the other endpoints' booleans.
TRUE_WORDS = frozenset(("true", "1", "yes", "on"))
FALSE_WORDS = frozenset(("false", "0", "no", "off"))


def parse_uncertainty(value: str | None) -> bool:
    """``uncertainty=true|false`` (absent: false)."""
    if value is None:
        return False
    word = value.strip().lower()
    if word in TRUE_WORDS:
        return True
    if word in FALSE_WORDS:
        return False
    shown = value if len(value) <= 40 else f"{value[:40]}…"
    raise query_error(
        "uncertainty", f"query parameter uncertainty must be 'true' or 'false', got {shown!r}"
    )


def check_uncertainty_maps(entry: LoadedCalibration) -> None:
    """409 when ``uncertainty=true`` asks a calibration made before the maps existed."""
    if entry.model.uncertainty is not None:
        return
    message = (
        f"calibration version {entry.version} of device {entry.device_id!r} has no "
        "uncertainty maps: it was fitted before they existed, or on a plate too small to "
        'cross-validate (its model document has no "uncertainty"); fit its plate again for '
        "a calibration with them, or leave out uncertainty=true"
    )
    raise AppError(
        409,
        message,
        errors=[
            {"field": "query.uncertainty", "message": "this calibration has no uncertainty maps"}
        ],
    )


def _pick(session: Session, device_id: str, selector: Selector) -> Calibration:
    if selector.impossible is not None:
        devices.get_device(session, device_id)
        raise AppError(
            404, f"device {device_id!r} has no calibration version {selector.impossible}"
        )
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
        if selector.version is None and selector.at is None and selector.impossible is None:
            resolver.put_active(device_id, calibration.id, stamp)
        resolver.put_version(device_id, calibration.version, calibration.id)
        return loading.load(session, models, calibration)


def cached(
    models: ModelCache, resolver: ResolverCache, device_id: str, selector: Selector
) -> tuple[LoadedCalibration | None, bool]:
    """The loaded calibration without touching the database, when the caches allow it,
    and whether the active-version entry behind it is stale (to be revalidated)."""
    if selector.at is not None or selector.impossible is not None:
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
