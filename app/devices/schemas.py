from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema

SLUG = r"^[a-z0-9][a-z0-9._-]{0,63}$"

PROFILE_EXAMPLE: dict[str, Any] = {"preset": "scanner", "degree": 4, "max_s_r_um": 2.0}


class DeviceCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "id": "scanner-1",
                    "name": "Film scanner 1",
                    "description": "hall B",
                    "unit": "counts",
                    "profile": PROFILE_EXAMPLE,
                }
            ]
        },
    )

    id: str = Field(pattern=SLUG, description="Slug: lower-case letters, digits, '.', '_', '-'.")
    name: str = Field(min_length=1, max_length=200)
    description: str = Field(default="", max_length=10_000)
    unit: str = Field(min_length=1, max_length=32, description="Unit of the measured (u, v).")
    profile: dict[str, Any] = Field(
        default_factory=dict, description='Fit profile: {"preset"?, ...any fit parameter}.'
    )


class DevicePatch(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"profile": {"preset": "realtime", "max_r_max_um": 5}}]},
    )

    # Absent means unchanged; null is refused (service), so the schema does not offer it.
    name: Annotated[
        str | None, WithJsonSchema({"type": "string", "minLength": 1, "maxLength": 200})
    ] = Field(default=None, min_length=1, max_length=200)
    description: Annotated[str | None, WithJsonSchema({"type": "string", "maxLength": 10_000})] = (
        Field(default=None, max_length=10_000)
    )
    profile: Annotated[
        dict[str, Any] | None,
        WithJsonSchema({"type": "object", "additionalProperties": True}),
    ] = Field(default=None, description="Replaces the profile.")


class DeviceRead(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "scanner-1",
                    "name": "Film scanner 1",
                    "description": "hall B",
                    "unit": "counts",
                    "profile": PROFILE_EXAMPLE,
                    "active_version": 3,
                    "resolved_params": {"method": "poly", "degree": 4},
                    "due": True,
                    "due_reasons": [
                        "active calibration version 3 is 31.2 days old (max_age_days 30)"
                    ],
                    "created_at": "2025-01-01T00:00:00Z",
                    "updated_at": "2025-01-01T00:00:00Z",
                }
            ]
        }
    )

    id: str
    name: str
    description: str
    unit: str
    profile: dict[str, Any]
    active_version: int | None
    resolved_params: dict[str, Any]
    due: bool = Field(
        description="Recalibration due: no active calibration, one older than the profile's "
        "max_age_days, or a latest plate that fails the stability test."
    )
    due_reasons: list[str] = Field(description="Why it is due (empty when it is not).")
    created_at: datetime
    updated_at: datetime


class DeviceList(BaseModel):
    items: list[DeviceRead]
    next: str | None


class AuditEventRead(BaseModel):
    model_config = ConfigDict(
        from_attributes=True,
        json_schema_extra={
            "examples": [
                {
                    "id": 17,
                    "action": "calibration.activate",
                    "actor": "key_3f9a1c2b4d5e",
                    "at": "2025-03-01T09:31:02Z",
                    "data": {
                        "from_version": 3,
                        "to_version": 2,
                        "rollback": True,
                        "forced": False,
                        "reason": "v3 drifts at the corners; back to v2 until the re-measure",
                    },
                }
            ]
        },
    )

    id: int
    action: str
    actor: str | None
    at: datetime
    data: dict[str, Any]


class AuditList(BaseModel):
    items: list[AuditEventRead]
    next: str | None
