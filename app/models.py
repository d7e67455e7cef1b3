"""Every ORM model, so that ``Base.metadata`` is complete (Alembic, tests).

It sits above the domain packages (and :mod:`app.core`, which imports none of them).
"""

from app.audit.models import AuditEvent
from app.auth.models import ApiKey
from app.calibrations.models import Calibration
from app.core.db import Base
from app.core.idempotency_models import IdempotencyRecord
from app.devices.models import Device
from app.grids.models import Grid

__all__ = ["ApiKey", "AuditEvent", "Base", "Calibration", "Device", "Grid", "IdempotencyRecord"]
