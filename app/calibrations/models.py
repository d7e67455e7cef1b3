from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    ForeignKey,
    Index,
    Integer,
    String,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, deferred, mapped_column, relationship

from app.core.db import Base, UTCDateTime, utcnow
from app.devices.models import Device
from app.grids.models import Grid

STATUSES = ("active", "superseded", "rejected", "candidate")


class Calibration(Base):
    """One fitted calibration. Everything but the status fields is written once.

    ``first_activated_at`` marks calibrations that have ever been active; which one
    applies at a time is decided by the :class:`Activation` rows.
    """

    __tablename__ = "calibrations"
    __table_args__ = (
        UniqueConstraint("device_id", "version"),
        CheckConstraint(
            "status IN ('active', 'superseded', 'rejected', 'candidate')", name="status"
        ),
        CheckConstraint("version >= 1", name="version_positive"),
        # At most one active calibration per device, enforced by the database itself.
        Index(
            "uq_calibrations_one_active",
            "device_id",
            unique=True,
            sqlite_where=text("status = 'active'"),
            postgresql_where=text("status = 'active'"),
        ),
        Index("ix_calibrations_device_valid_from", "device_id", "valid_from"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    grid_id: Mapped[str] = mapped_column(ForeignKey("grids.id"), index=True)
    status: Mapped[str] = mapped_column(String(16))
    method: Mapped[str] = mapped_column(String(16))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    summary: Mapped[dict[str, Any]] = mapped_column(JSON)
    accepted: Mapped[bool] = mapped_column(Boolean)
    rejection_reasons: Mapped[list[str]] = mapped_column(JSON, default=list)
    report: Mapped[dict[str, Any]] = deferred(mapped_column(JSON, nullable=False))
    model: Mapped[dict[str, Any]] = deferred(mapped_column(JSON, nullable=False))
    content_hash: Mapped[str] = mapped_column(String(64))
    valid_from: Mapped[datetime] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    created_by: Mapped[str | None] = mapped_column(String(40), default=None)
    first_activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)
    activated_at: Mapped[datetime | None] = mapped_column(UTCDateTime(), default=None)

    # No query may hide in an attribute access: load explicitly or not at all.
    device: Mapped[Device] = relationship(lazy="raise")
    grid: Mapped[Grid] = relationship(lazy="raise")


class Activation(Base):
    """One activation, an interval of validity's ``since`` (conditions-database style).

    From ``since`` (the calibration's ``valid_from``) on, ``calibration_id`` applies —
    except where a later activation (a higher ``id``: activations of one device are
    serialised by its lock) claims the time again. Rows are only ever added: the
    history of who made which calibration apply when is never rewritten.
    """

    __tablename__ = "calibration_activations"
    __table_args__ = (Index("ix_calibration_activations_device_order", "device_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    device_id: Mapped[str] = mapped_column(ForeignKey("devices.id", ondelete="CASCADE"))
    calibration_id: Mapped[int] = mapped_column(
        ForeignKey("calibrations.id", ondelete="CASCADE"), index=True
    )
    since: Mapped[datetime] = mapped_column(UTCDateTime())
    activated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    activated_by: Mapped[str | None] = mapped_column(String(40), default=None)
