"""Calibrations: versioning, storage, history, activation and ``at=`` resolution.

Versions are allocated inside the write transaction, after the device row is
locked (``SELECT … FOR UPDATE`` on PostgreSQL; on SQLite the transaction began
with ``BEGIN IMMEDIATE`` and holds the database write lock), so "max + 1" cannot
race. The unique constraint (device_id, version) is the last line of defence; a
violation is retried in a savepoint.

Which calibration applies at a time T (conditions-database intervals of validity):
every activation of a calibration C is recorded as an :class:`Activation` with
``since = C.valid_from``, and claims every time from ``since`` on; where claims
overlap, the latest activation wins. So the calibration applying at T is the one
of the **latest activation whose since ≤ T**, and the active calibration (the
latest activation of all, whose since is never in the future) is the one that
applies now: ``at=now`` and the default never disagree. :func:`periods` turns the
activations into the intervals ``[from, until)`` each calibration now covers.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import orjson
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, undefer

from app.audit import service as audit
from app.calibrations.models import STATUSES, Activation, Calibration
from app.core.db import utcnow
from app.core.errors import AppError
from app.core.inputs import MAX_DB_INT
from app.core.invalidation import Topic
from app.devices import service as devices
from app.numerics.fit import FitResult
from app.numerics.serialize import dump_model

VERSION_RETRIES = 5
#: The longest reason an activation may carry into the audit log.
MAX_REASON = 500
#: A device's active calibration changed: every process's resolver cache forgets the
#: device's entry once the change commits (keyed by device id).
ACTIVE_CHANGED = Topic("active calibration")


def content_hash(device_id: str, version: int, grid_hash: str, result: FitResult) -> str:
    return stored_content_hash(
        device_id, version, grid_hash, result.params.to_dict(), dump_model(result.model)
    )


def stored_content_hash(
    device_id: str, version: int, grid_hash: str, params: Any, model: Any
) -> str:
    """The content hash from what a row stores (``python -m app verify`` recomputes it)."""
    payload = {"device": device_id, "version": version, "grid": grid_hash}
    payload |= {"params": params, "model": model}
    return hashlib.sha256(
        orjson.dumps(payload, option=orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY)
    ).hexdigest()


def next_version(session: Session, device_id: str) -> int:
    current = session.scalar(
        select(func.max(Calibration.version)).where(Calibration.device_id == device_id)
    )
    return int(current or 0) + 1


def insert_calibration(
    session: Session,
    device_id: str,
    *,
    grid_id: str,
    grid_hash: str,
    result: FitResult,
    valid_from: datetime,
    actor: str | None,
) -> Calibration:
    """Store a new version; the caller holds the device lock."""
    model_dict = dump_model(result.model)
    for _ in range(VERSION_RETRIES):
        version = next_version(session, device_id)
        calibration = Calibration(
            device_id=device_id,
            version=version,
            grid_id=grid_id,
            status="candidate" if result.accepted else "rejected",
            method=result.params.method,
            params=result.params.to_dict(),
            summary=result.summary,
            accepted=bool(result.accepted),
            rejection_reasons=list(result.rejection_reasons),
            report=result.report,
            model=model_dict,
            content_hash=content_hash(device_id, version, grid_hash, result),
            valid_from=valid_from,
            created_at=utcnow(),
            created_by=actor,
        )
        try:
            with session.begin_nested():
                session.add(calibration)
                session.flush()
        except IntegrityError:
            continue
        audit.record(
            session,
            "calibration.create",
            actor=actor,
            device_id=device_id,
            version=version,
            status=calibration.status,
            method=calibration.method,
        )
        return calibration
    raise AppError(503, f"could not allocate a version for device {device_id!r}; retry")


def get_calibration(
    session: Session,
    device_id: str,
    version: int,
    *,
    with_report: bool = False,
    with_model: bool = False,
    for_update: bool = False,
) -> Calibration:
    if not is_version(version):  # PostgreSQL refuses to compare beyond its integer
        raise not_found(device_id, version)
    query = select(Calibration).where(
        Calibration.device_id == device_id, Calibration.version == version
    )
    if with_report:
        query = query.options(undefer(Calibration.report))
    if with_model:
        query = query.options(undefer(Calibration.model))
    if for_update:
        query = query.with_for_update()
    calibration = session.scalar(query)
    if calibration is None:
        raise not_found(device_id, version)
    return calibration


def is_version(version: int) -> bool:
    """Whether a calibration can have ``version``: versions count from 1, and one beyond a
    database integer (PostgreSQL's ``integer``) names no row on either database."""
    return 1 <= version <= MAX_DB_INT


def not_found(device_id: str, version: int) -> AppError:
    return AppError(404, f"device {device_id!r} has no calibration version {version}")


def active_calibration(session: Session, device_id: str) -> Calibration | None:
    return session.scalar(
        select(Calibration).where(
            Calibration.device_id == device_id, Calibration.status == "active"
        )
    )


@dataclass(frozen=True)
class Period:
    """An interval of validity ``[start, end)`` of one calibration (``end`` None: open)."""

    calibration_id: int
    version: int
    start: datetime
    end: datetime | None

    def to_dict(self, *, with_version: bool = True) -> dict[str, Any]:
        data: dict[str, Any] = {"from": self.start, "until": self.end}
        return {"version": self.version, **data} if with_version else data


def periods(claims: Sequence[tuple[int, int, datetime]]) -> list[Period]:
    """The intervals of validity made by activations ``(calibration_id, version, since)``
    in the order they happened: each claims ``[since, ∞)``, the later winning where
    they overlap. Oldest interval first; consecutive claims of one calibration merge.

    >>> from datetime import datetime as t
    >>> [(p.version, p.start.day, p.end and p.end.day) for p in periods(
    ...     [(1, 1, t(2025, 3, 1)), (2, 2, t(2025, 3, 10)), (3, 3, t(2025, 3, 5))])]
    [(1, 1, 5), (3, 5, None)]
    """
    stack: list[tuple[int, int, datetime]] = []
    for calibration_id, version, since in claims:
        while stack and stack[-1][2] >= since:
            stack.pop()
        if stack and stack[-1][0] == calibration_id:
            continue  # it already holds all of [since, ∞)
        stack.append((calibration_id, version, since))
    ends: list[datetime | None] = [since for _, _, since in stack[1:]]
    ends.append(None)
    return [
        Period(cid, version, since, end)
        for (cid, version, since), end in zip(stack, ends[: len(stack)], strict=True)
    ]


def activation_claims(session: Session, device_id: str) -> list[tuple[int, int, datetime]]:
    """The device's activations, oldest first, as :func:`periods` takes them."""
    query = (
        select(Activation.calibration_id, Calibration.version, Activation.since)
        .join(Calibration, Calibration.id == Activation.calibration_id)
        .where(Activation.device_id == device_id)
        .order_by(Activation.id)
    )
    return [(int(cid), int(version), since) for cid, version, since in session.execute(query)]


def validity(session: Session, device_id: str) -> list[Period]:
    """Which calibration applies when, for the device: its intervals of validity."""
    return periods(activation_claims(session, device_id))


@dataclass(frozen=True)
class ActivationResult:
    """What an activation did: the calibration (now active), the intervals it now covers,
    and the intervals of other calibrations it took over (all intervals are ``[from, until)``)."""

    calibration: Calibration
    covers: list[Period]
    replaces: list[Period]
    changed: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            **read_dict(self.calibration),
            "covers": [p.to_dict(with_version=False) for p in self.covers],
            "replaces": [p.to_dict() for p in self.replaces],
        }


def _taken_over(before: Sequence[Period], calibration_id: int, since: datetime) -> list[Period]:
    """The parts of ``before`` held by other calibrations that ``[since, ∞)`` now covers."""
    out = []
    for p in before:
        if p.calibration_id == calibration_id or (p.end is not None and p.end <= since):
            continue
        out.append(Period(p.calibration_id, p.version, max(p.start, since), p.end))
    return out


def not_yet_valid(calibration: Calibration, now: datetime) -> str | None:
    """Why ``calibration`` cannot be activated at ``now`` (its validity lies ahead), or None."""
    if calibration.valid_from <= now:
        return None
    stamp = calibration.valid_from.isoformat().replace("+00:00", "Z")
    return (
        f"calibration {calibration.version} of device {calibration.device_id!r} is valid from "
        f"{stamp}, which is still to come: the active calibration is the one that applies now, "
        "so it can be activated once its validity has begun"
    )


def activate(
    session: Session,
    device_id: str,
    version: int,
    *,
    actor: str | None,
    force: bool = False,
    reason: str | None = None,
) -> ActivationResult:
    """Make ``version`` the active calibration, superseding the current one; audited with
    ``reason`` (why the engineer activated it; None when none was given).

    Records an :class:`Activation` (the calibration claims every time from its
    ``valid_from`` on) and, once the transaction commits, makes this process's caches
    forget the device's active version (:data:`ACTIVE_CHANGED`). The caller holds the
    device lock, so the swap is atomic for other writers; the partial unique index
    guarantees at most one active row whatever happens.
    """
    target = get_calibration(session, device_id, version)
    before = validity(session, device_id)
    if target.status == "active":
        covers = [p for p in before if p.calibration_id == target.id]
        return ActivationResult(target, covers, [], changed=False)
    if target.status == "rejected" and not force:
        reasons = "; ".join(target.rejection_reasons) or "failed the acceptance thresholds"
        raise AppError(
            409,
            f"calibration {version} of device {device_id!r} was rejected ({reasons}); "
            "pass force=true to activate it anyway",
        )
    now = utcnow()
    ahead = not_yet_valid(target, now)
    if ahead is not None:
        raise AppError(409, ahead)
    current = active_calibration(session, device_id)
    previous = None
    if current is not None:
        previous = current.version
        current.status = "superseded"
        session.flush()  # the old row must leave 'active' before the new one enters
    target.status = "active"
    target.activated_at = now
    if target.first_activated_at is None:
        target.first_activated_at = now
    session.add(
        Activation(
            device_id=device_id,
            calibration_id=target.id,
            since=target.valid_from,
            activated_at=now,
            activated_by=actor,
        )
    )
    session.flush()
    after = validity(session, device_id)
    covers = [p for p in after if p.calibration_id == target.id]
    replaces = _taken_over(before, target.id, target.valid_from)
    audit.record(
        session,
        "calibration.activate",
        actor=actor,
        device_id=device_id,
        from_version=previous,
        to_version=version,
        rollback=previous is not None and version < previous,
        forced=force,
        reason=reason,
    )
    ACTIVE_CHANGED.after_commit(session, device_id)
    return ActivationResult(target, covers, replaces, changed=True)


def activation_reason(value: str | None, field: str) -> str | None:
    """The reason of an activation as the audit log keeps it: trimmed, None when blank;
    422 naming ``field`` when longer than :data:`MAX_REASON` characters."""
    text = (value or "").strip()
    if len(text) > MAX_REASON:
        raise AppError(
            422,
            f"{field.rpartition('.')[2]} must be at most {MAX_REASON} characters, got {len(text)}",
            errors=[{"field": field, "message": f"at most {MAX_REASON} characters"}],
        )
    return text or None


def activate_version(
    session: Session,
    device_id: str,
    version: int,
    *,
    actor: str | None,
    force: bool = False,
    reason: str | None = None,
) -> ActivationResult:
    """``POST …/calibrations/{version}/activate`` (API and history browser): lock the
    device, then :func:`activate`."""
    devices.lock_device(session, device_id)
    return activate(session, device_id, version, actor=actor, force=force, reason=reason)


def _iso(moment: datetime) -> str:
    return moment.isoformat().replace("+00:00", "Z")


def resolve_at(session: Session, device_id: str, moment: datetime) -> Calibration:
    """The calibration that applies at ``moment``: the one of the latest activation whose
    ``since`` ≤ moment (see the module docstring)."""
    claims = (
        select(Calibration)
        .join(Activation, Activation.calibration_id == Calibration.id)
        .where(Activation.device_id == device_id)
    )
    found = session.scalar(
        claims.where(Activation.since <= moment).order_by(Activation.id.desc()).limit(1)
    )
    if found is not None:
        return found
    first = session.execute(
        select(Calibration.version, Activation.since)
        .join(Calibration, Calibration.id == Activation.calibration_id)
        .where(Activation.device_id == device_id)
        .order_by(Activation.since, Activation.id.desc())
        .limit(1)
    ).first()
    if first is None:
        raise AppError(404, f"device {device_id!r} has no calibration that was ever activated")
    raise AppError(
        404,
        f"no calibration of device {device_id!r} was valid at {_iso(moment)}: the earliest "
        f"activated calibration (version {first[0]}) is valid from {_iso(first[1])}",
    )


def list_calibrations(
    session: Session,
    device_id: str,
    *,
    status: str | None,
    since: datetime | None,
    until: datetime | None,
    limit: int,
    before_version: int | None,
) -> list[Calibration]:
    """Newest first; ``since``/``until`` bound ``created_at`` (inclusive)."""
    query = select(Calibration).where(Calibration.device_id == device_id)
    if status is not None:
        if status not in STATUSES:
            raise AppError(
                422,
                f"status must be one of {', '.join(STATUSES)}, got {status!r}",
                errors=[{"field": "query.status", "message": "unknown status"}],
            )
        query = query.where(Calibration.status == status)
    if since is not None:
        query = query.where(Calibration.created_at >= since)
    if until is not None:
        query = query.where(Calibration.created_at <= until)
    if before_version is not None:
        query = query.where(Calibration.version < before_version)
    return list(session.scalars(query.order_by(Calibration.version.desc()).limit(limit)))


def read_dict(calibration: Calibration, *, with_report: bool = False) -> dict[str, Any]:
    """The calibration as the API shows it (built by hand: the report can be large)."""
    data: dict[str, Any] = {
        "device": calibration.device_id,
        "version": calibration.version,
        "status": calibration.status,
        "method": calibration.method,
        "params": calibration.params,
        "grid_id": calibration.grid_id,
        "valid_from": calibration.valid_from,
        "created_at": calibration.created_at,
        "created_by": calibration.created_by,
        "activated_at": calibration.activated_at,
        "accepted": calibration.accepted,
        "rejection_reasons": calibration.rejection_reasons,
        "content_hash": calibration.content_hash,
        "summary": calibration.summary,
    }
    if with_report:
        data["report"] = calibration.report
    return data


def etag(calibration: Calibration) -> str:
    """Content hash plus status: the content never changes, the status may."""
    return f'"{calibration.content_hash[:32]}-{calibration.status}"'
