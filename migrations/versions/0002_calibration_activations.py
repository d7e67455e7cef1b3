"""calibration activations: intervals of validity

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20 10:00:00

Each activation becomes a row (device, calibration, since = the calibration's
valid_from, when, by whom); the calibration that applies at T is the one of the
latest activation with since <= T. Existing databases are filled from the audit
log's ``calibration.activate`` events, in their order; if a device's active
calibration is not the last one activated there (a database older than its audit
log), one more activation of it is appended, so that the active calibration is
the one that applies now.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import app.core.db

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

UTC_TIME = app.core.db.UTCDateTime(timezone=True)


def upgrade() -> None:
    activations = op.create_table(
        "calibration_activations",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("device_id", sa.String(length=64), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=False),
        sa.Column("since", UTC_TIME, nullable=False),
        sa.Column("activated_at", UTC_TIME, nullable=False),
        sa.Column("activated_by", sa.String(length=40), nullable=True),
        sa.ForeignKeyConstraint(
            ["calibration_id"],
            ["calibrations.id"],
            name=op.f("fk_calibration_activations_calibration_id_calibrations"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["device_id"],
            ["devices.id"],
            name=op.f("fk_calibration_activations_device_id_devices"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibration_activations")),
    )
    with op.batch_alter_table("calibration_activations", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_calibration_activations_calibration_id"),
            ["calibration_id"],
            unique=False,
        )
        batch_op.create_index(
            "ix_calibration_activations_device_order", ["device_id", "id"], unique=False
        )
    _backfill(activations)


def _backfill(activations: sa.Table) -> None:
    """Activations from the audit log, then the active calibrations it does not explain."""
    bind = op.get_bind()
    audit = sa.table(
        "audit_events",
        sa.column("id", sa.Integer()),
        sa.column("device_id", sa.String()),
        sa.column("action", sa.String()),
        sa.column("actor", sa.String()),
        sa.column("at", UTC_TIME),
        sa.column("data", sa.JSON()),
    )
    calibrations = sa.table(
        "calibrations",
        sa.column("id", sa.Integer()),
        sa.column("device_id", sa.String()),
        sa.column("version", sa.Integer()),
        sa.column("status", sa.String()),
        sa.column("valid_from", UTC_TIME),
        sa.column("activated_at", UTC_TIME),
        sa.column("first_activated_at", UTC_TIME),
    )
    by_version = {
        (device, version): (cid, valid_from)
        for cid, device, version, valid_from in bind.execute(
            sa.select(
                calibrations.c.id,
                calibrations.c.device_id,
                calibrations.c.version,
                calibrations.c.valid_from,
            )
        )
    }
    rows = []
    last: dict[str, int] = {}
    events = bind.execute(
        sa.select(audit.c.device_id, audit.c.actor, audit.c.at, audit.c.data)
        .where(audit.c.action == "calibration.activate")
        .order_by(audit.c.id)
    )
    for device, actor, at, data in events:
        version = (data or {}).get("to_version")
        found = by_version.get((device, version)) if isinstance(version, int) else None
        if found is None:
            continue
        cid, valid_from = found
        rows.append(
            {
                "device_id": device,
                "calibration_id": cid,
                "since": valid_from,
                "activated_at": at,
                "activated_by": actor,
            }
        )
        last[device] = cid
    active = bind.execute(
        sa.select(
            calibrations.c.id,
            calibrations.c.device_id,
            calibrations.c.valid_from,
            calibrations.c.activated_at,
            calibrations.c.first_activated_at,
        ).where(calibrations.c.status == "active")
    )
    for cid, device, valid_from, activated_at, first_activated_at in active:
        if last.get(device) != cid:
            rows.append(
                {
                    "device_id": device,
                    "calibration_id": cid,
                    "since": valid_from,
                    "activated_at": activated_at or first_activated_at or valid_from,
                    "activated_by": None,
                }
            )
    if rows:
        op.bulk_insert(activations, rows)


def downgrade() -> None:
    with op.batch_alter_table("calibration_activations", schema=None) as batch_op:
        batch_op.drop_index("ix_calibration_activations_device_order")
        batch_op.drop_index(batch_op.f("ix_calibration_activations_calibration_id"))
    op.drop_table("calibration_activations")
