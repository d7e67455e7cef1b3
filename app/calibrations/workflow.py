"""Upload and fit, end to end: a short read, the computation, then one write transaction.

Nothing is written until everything has been computed and validated, and then
everything (grid, calibration, activation, audit, idempotency record) is written
in one transaction: bad input never leaves a row behind, and a process killed
mid-fit leaves nothing at all.

Both return an :class:`Outcome`; the API's routers and the history browser make of
it what they answer.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import orjson
from sqlalchemy.orm import Session

from app.auth.service import ROLE_RANK
from app.calibrations import service
from app.calibrations.core import fit_measurement
from app.calibrations.models import Calibration
from app.core.db import utcnow
from app.core.errors import AppError
from app.core.idempotency import Answer, Idempotency
from app.core.responses import dumps
from app.devices import service as devices
from app.grids import service as grids
from app.grids.parsing import ParsedUpload
from app.numerics.fit import FitResult, acceptance
from app.numerics.params import FitParams


@dataclass(frozen=True)
class Outcome:
    """What an upload or a fit stored: the answer's ``document``, and ``answer``, the same
    serialised as kept for retries with the request's ``Idempotency-Key``. A retry gets the
    first answer back (``answer.replayed``; its document is the stored JSON's)."""

    document: dict[str, Any]
    answer: Answer

    @classmethod
    def stored(cls, session: Session, idem: Idempotency, document: dict[str, Any]) -> Outcome:
        """A new answer (201), kept under the request's key in the same transaction."""
        answer = Answer(201, dumps(document))
        idem.save(session, answer.status, answer.body)
        return cls(document, answer)

    @classmethod
    def replayed(cls, answer: Answer) -> Outcome:
        return cls(orjson.loads(answer.body), answer)

    @property
    def calibration_version(self) -> int | None:
        """The version of the calibration fitted (None: none was)."""
        calibration = self.document.get("calibration", self.document)
        return calibration.get("version") if isinstance(calibration, dict) else None


def device_params(
    read: Session, device_id: str, overrides: dict[str, Any] | None = None, *, field: str = "params"
) -> FitParams:
    device = devices.get_device(read, device_id)
    return devices.resolve_params(device.profile, overrides, field=field)


@dataclass(frozen=True)
class ActivationPolicy:
    """Who may activate by fitting (issue 9, item 6).

    Activation is an admin's act. A fit by anyone else activates only where the
    device's profile — as the admin set it, not as the request overrode it — says
    ``auto_activate``, and only a calibration that passes the profile's own
    thresholds; asking for more (``"activate": true`` or ``?activate=true``) is a 403.
    """

    device_id: str
    role: str
    profile: FitParams
    activate: bool | None

    @property
    def is_admin(self) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK["admin"]

    def wanted(self, params: FitParams) -> bool:
        return params.auto_activate if self.activate is None else self.activate

    def check_before_fit(self, params: FitParams) -> None:
        """403 at once when the profile forbids what the request asks (nothing computed)."""
        if self.wanted(params) and not self.is_admin and not self.profile.auto_activate:
            raise AppError(
                403,
                f"activating a calibration is an admin's act: the profile of device "
                f"{self.device_id!r} does not set auto_activate, so a fit by a key with the "
                f"{self.role} role cannot activate it; fit with activate=false and ask an "
                "admin to activate the version",
            )

    def decide(self, result: FitResult) -> bool:
        """Whether to activate the fitted calibration; 403 if asked for and not allowed."""
        if not self.wanted(result.params):
            return False
        if self.is_admin:
            return bool(result.accepted)
        reasons = list(result.rejection_reasons)
        reasons += [r for r in acceptance(result.summary, self.profile) if r not in reasons]
        if not reasons:
            return True
        if self.activate:
            raise AppError(
                403,
                f"a key with the {self.role} role may activate only a calibration that passes "
                f"the thresholds of device {self.device_id!r}'s profile, and this one does not "
                f"({'; '.join(reasons)}); nothing was stored: fit with activate=false, and an "
                "admin may activate it with force=true",
            )
        return False


def activation_policy(
    read: Session, device_id: str, role: str, activate: bool | None
) -> ActivationPolicy:
    profile = devices.resolve_params(devices.get_device(read, device_id).profile, field="profile")
    return ActivationPolicy(device_id, role, profile, activate)


def check_validity_begun(valid_from: datetime | None, field: str) -> None:
    """422 when a calibration to be activated would only apply in the future."""
    if valid_from is None or valid_from <= utcnow():
        return
    stamp = valid_from.isoformat().replace("+00:00", "Z")
    detail = (
        f"{field} {stamp} is still to come: a calibration can be activated only once its "
        "validity has begun (the active calibration is the one that applies now); send "
        "activate=false to store it without activating"
    )
    raise AppError(422, detail, errors=[{"field": field, "message": detail}])


def _activate_new(session: Session, calibration: Calibration, actor: str) -> dict[str, Any]:
    """Activate the calibration just stored; its answer, with the periods it now covers."""
    if calibration.status != "candidate":
        return service.read_dict(calibration)
    done = service.activate(session, calibration.device_id, calibration.version, actor=actor)
    return done.to_dict()


def upload(
    read: Session,
    session: Session,
    device_id: str,
    parse: Any,
    *,
    fit: bool,
    activate: bool | None,
    actor: str,
    role: str,
    idem: Idempotency,
) -> Outcome:
    """POST /grids: parse, test stability, fit (optional), then store all of it at once."""
    replay = idem.replay(read)
    if replay is not None:
        return Outcome.replayed(replay)
    params = device_params(read, device_id, field="profile")
    policy = activation_policy(read, device_id, role, activate)
    read.rollback()
    if fit:
        policy.check_before_fit(params)
    parsed: ParsedUpload = parse()
    stability = grids.stability_report(parsed.measurement, params.stability_p)
    result = fit_measurement(parsed.measurement, params, stability) if fit else None
    activating = result is not None and policy.decide(result)
    if activating:
        check_validity_begun(parsed.measured_at, "measured_at")

    devices.lock_device(session, device_id)
    replay = idem.replay(session)
    if replay is not None:
        return Outcome.replayed(replay)
    grid = grids.new_grid(device_id, parsed, stability, actor=actor)
    session.add(grid)
    session.flush()
    calibration_body = None
    if result is not None:
        calibration = service.insert_calibration(
            session,
            device_id,
            grid_id=grid.id,
            grid_hash=grid.content_hash,
            result=result,
            valid_from=grid.measured_at,
            actor=actor,
        )
        calibration_body = (
            _activate_new(session, calibration, actor)
            if activating
            else service.read_dict(calibration)
        )
    document = {
        "grid": grids.to_read(grid).model_dump(mode="json", exclude={"measured"}),
        "calibration": calibration_body,
    }
    return Outcome.stored(session, idem, document)


def fit_grid(
    read: Session,
    session: Session,
    device_id: str,
    *,
    grid_id: str,
    overrides: dict[str, Any],
    activate: bool | None,
    valid_from: datetime | None,
    actor: str,
    role: str,
    idem: Idempotency,
) -> Outcome:
    """POST /calibrations: fit a stored grid with the profile plus ``overrides``."""
    replay = idem.replay(read)
    if replay is not None:
        return Outcome.replayed(replay)
    params = device_params(read, device_id, overrides)
    policy = activation_policy(read, device_id, role, activate)
    grid = grids.get_grid(read, device_id, grid_id, with_data=True)
    measurement = grids.measurement_of(grid)
    grid_hash, measured_at = grid.content_hash, grid.measured_at
    read.rollback()
    if valid_from is not None and valid_from.tzinfo is None:
        raise AppError(
            422,
            "valid_from must be an RFC 3339 time with a zone (e.g. 'Z')",
            errors=[{"field": "valid_from", "message": "time zone missing"}],
        )
    policy.check_before_fit(params)
    result: FitResult = fit_measurement(measurement, params)
    activating = policy.decide(result)
    if activating:
        check_validity_begun(valid_from or measured_at, "valid_from")

    devices.lock_device(session, device_id)
    replay = idem.replay(session)
    if replay is not None:
        return Outcome.replayed(replay)
    calibration = service.insert_calibration(
        session,
        device_id,
        grid_id=grid_id,
        grid_hash=grid_hash,
        result=result,
        valid_from=valid_from or measured_at,
        actor=actor,
    )
    document = (
        _activate_new(session, calibration, actor) if activating else service.read_dict(calibration)
    )
    return Outcome.stored(session, idem, document)
