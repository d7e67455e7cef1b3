from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SUMMARY_EXAMPLE: dict[str, Any] = {
    "forward": {"s_x": 0.8, "s_y": 0.7, "s_R": 1.06, "R_max": 3.1, "mean_R": 0.9, "sigma_R": 0.5},
    "inverse": {
        "s_x": 0.0008,
        "s_y": 0.0007,
        "s_R": 0.00106,
        "R_max": 0.0031,
        "mean_R": 0.0009,
        "sigma_R": 0.0005,
    },
}
CALIBRATION_EXAMPLE: dict[str, Any] = {
    "device": "scanner-1",
    "version": 3,
    "status": "active",
    "method": "poly",
    "params": {"method": "poly", "degree": 5, "basis": "orthogonal"},
    "grid_id": "g018f2b3c4d5e6a7b8c9d",
    "valid_from": "2025-03-01T09:30:00Z",
    "created_at": "2025-03-01T09:31:02Z",
    "created_by": "key_3f9a1c2b4d5e",
    "activated_at": "2025-03-01T09:31:02Z",
    "accepted": True,
    "rejection_reasons": [],
    "content_hash": "9b1d…",
    "summary": SUMMARY_EXAMPLE,
}


class CalibrationCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "grid_id": "g018f2b3c4d5e6a7b8c9d",
                    "params": {"method": "combined", "degree": 3},
                    "activate": True,
                    "valid_from": "2025-03-01T00:00:00Z",
                }
            ]
        },
    )

    grid_id: str = Field(min_length=1, max_length=40)
    params: dict[str, Any] = Field(
        default_factory=dict, description="Overrides of the device profile's fit parameters."
    )
    activate: bool | None = Field(
        default=None, description="Activate if accepted (default: the profile's auto_activate)."
    )
    valid_from: datetime | None = Field(
        default=None, description="RFC 3339; default: the plate's measured_at."
    )


class CalibrationRead(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [CALIBRATION_EXAMPLE]})

    device: str
    version: int
    status: Literal["active", "superseded", "rejected", "candidate"]
    method: str
    params: dict[str, Any]
    grid_id: str
    valid_from: datetime
    created_at: datetime
    created_by: str | None
    activated_at: datetime | None
    accepted: bool
    rejection_reasons: list[str]
    content_hash: str
    summary: dict[str, Any]
    report: dict[str, Any] | None = Field(
        default=None, description="The full accuracy report (single-calibration endpoint)."
    )


class ValidityPeriod(BaseModel):
    """An interval of validity ``[from, until)``."""

    model_config = ConfigDict(populate_by_name=True)

    from_: datetime = Field(alias="from", description="Start (inclusive).")
    until: datetime | None = Field(
        description="End (exclusive); null: open-ended, so it applies now."
    )


class ReplacedPeriod(ValidityPeriod):
    version: int = Field(description="The calibration that applied there before.")


class ActivationRead(CalibrationRead):
    """An activation's answer: the calibration, now active, and what changed hands. It
    claims every time from its valid_from on; the latest activation wins."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    **CALIBRATION_EXAMPLE,
                    "covers": [{"from": "2025-03-01T09:30:00Z", "until": None}],
                    "replaces": [{"version": 2, "from": "2025-03-02T08:00:00Z", "until": None}],
                }
            ]
        }
    )

    covers: list[ValidityPeriod] = Field(
        description="The intervals in which this calibration now applies (at= resolution)."
    )
    replaces: list[ReplacedPeriod] = Field(
        description="The parts of other calibrations' intervals this activation took over."
    )


class CalibrationList(BaseModel):
    items: list[CalibrationRead]
    next: str | None


class SelectionRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "grid_id": "g018f2b3c4d5e6a7b8c9d",
                    "candidates": [
                        {"method": "poly", "degree": 3},
                        {"method": "poly", "degree": 5},
                        {"method": "interp"},
                        {"method": "combined", "degree": 3},
                    ],
                }
            ]
        },
    )

    grid_id: str = Field(min_length=1, max_length=40)
    candidates: list[dict[str, Any]] | None = Field(
        default=None, description="Partial parameter sets; default: the core's standard set."
    )
    params: dict[str, Any] = Field(
        default_factory=dict, description="Overrides of the profile applied to every candidate."
    )
