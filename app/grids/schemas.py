from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

#: The same limits for JSON and CSV uploads (the CSV's come in the query).
OPERATOR_MAX_LENGTH = 200
NOTE_MAX_LENGTH = 10_000
PLATE_EXAMPLE: dict[str, Any] = {"rows": 3, "cols": 3, "step_x": 10.0, "step_y": 10.0}
MEASURED_EXAMPLE: list[Any] = [
    [[-10.01, -9.98], [0.02, -10.0], [10.0, -10.02]],
    [[-10.0, 0.01], [0.0, 0.0], None],
    [[-9.99, 10.0], [0.01, 10.01], [10.02, 9.99]],
]


class PlateIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rows: int = Field(description="Rows of crosses (y grows with the row index).")
    cols: int = Field(description="Columns of crosses (x grows with the column index).")
    step_x: float = Field(description="Column step, mm.")
    step_y: float = Field(description="Row step, mm.")


class GridUpload(BaseModel):
    """JSON plate upload; ``measured[r][i][j] = [u, v] | null`` (or ``measured[i][j]``)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "plate": PLATE_EXAMPLE,
                    "measured": MEASURED_EXAMPLE,
                    "measured_at": "2025-03-01T09:30:00Z",
                    "operator": "A. Lab",
                    "note": "weekly",
                }
            ]
        },
    )

    plate: PlateIn
    measured: Any = Field(description="(ℓ, rows, cols, 2) nested lists, null at missing nodes.")
    measured_at: datetime | None = Field(default=None, description="RFC 3339, with a zone.")
    operator: str | None = Field(default=None, max_length=OPERATOR_MAX_LENGTH)
    note: str | None = Field(default=None, max_length=NOTE_MAX_LENGTH)


class GridRead(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "id": "g018f2b3c4d5e6a7b8c9d",
                    "device": "scanner-1",
                    "plate": PLATE_EXAMPLE,
                    "repetitions": 1,
                    "n_missing": 1,
                    "measured_at": "2025-03-01T09:30:00Z",
                    "operator": "A. Lab",
                    "note": "weekly",
                    "stability": {
                        "verdict": "not_tested",
                        "message": "not tested: the stability "
                        "test needs at least 3 repetitions, got 1",
                    },
                    "content_hash": "5be0…",
                    "created_at": "2025-03-01T09:31:00Z",
                    "created_by": "key_3f9a1c2b4d5e",
                    "measured": MEASURED_EXAMPLE,
                }
            ]
        }
    )

    id: str
    device: str
    plate: dict[str, Any]
    repetitions: int
    n_missing: int
    measured_at: datetime
    operator: str | None
    note: str | None
    stability: dict[str, Any]
    content_hash: str
    created_at: datetime
    created_by: str | None
    measured: list[Any] | None = Field(
        default=None, description="The raw data (single-grid endpoint only)."
    )


class GridList(BaseModel):
    items: list[GridRead]
    next: str | None
