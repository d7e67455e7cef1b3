"""Settings from the environment (pydantic-settings).

Every variable is documented in the README; names are the field names upper-cased,
except the few that carry the ``CALIB_`` prefix explicitly.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Service configuration; see README "Configuration"."""

    model_config = SettingsConfigDict(env_prefix="CALIB_", extra="ignore")

    database_url: str = Field(
        default_factory=lambda: f"sqlite:///{Path.cwd() / 'calib.db'}",
        validation_alias=AliasChoices("DATABASE_URL", "CALIB_DATABASE_URL"),
        description="SQLAlchemy URL; a SQLite file in the working directory by default.",
    )
    admin_key: str | None = Field(
        default=None,
        description="When set at start, an admin key with this secret exists (automation).",
    )
    auto_migrate: bool = Field(
        default=False, description="Upgrade the schema to the Alembic head at start."
    )
    bootstrap_admin: bool = Field(
        default=True,
        description="On a database without any admin key, create one and print it once.",
    )
    max_body_bytes: int = Field(
        default=64 * 1024 * 1024, ge=1024, description="Largest accepted request body (413)."
    )
    max_batch_points: int = Field(
        default=2_000_000, ge=1, description="Largest transform batch, in points (413)."
    )
    max_json_batch_points: int = Field(
        default=500_000,
        ge=1,
        description="Largest transform batch sent as JSON, in points (413): parsed into "
        "Python lists, a JSON point costs ~130 bytes (binary and .npy: 16).",
    )
    max_json_body_bytes: int = Field(
        default=1024 * 1024,
        ge=1024,
        description="Largest JSON body of the small endpoints (devices, keys, fits, "
        "selection): parsed into Python objects, a JSON body costs up to ~20× its size (413).",
    )
    max_plate_nodes: int = Field(
        default=50_000,
        ge=4,
        description="Largest plate (rows × cols) an upload may declare (422).",
    )
    max_plate_samples: int = Field(
        default=250_000,
        ge=4,
        description="Largest upload in node measurements: rows × cols × repetitions (422).",
    )
    min_measured_fraction: float = Field(
        default=0.25,
        ge=0.0,
        le=1.0,
        description="Each repetition of an upload must measure at least this fraction of "
        "the plate's nodes (a 1000 × 1000 plate with 10 measured nodes is refused).",
    )
    max_selection_candidates: int = Field(
        default=64, ge=1, description="Most candidates in one POST /selection (422)."
    )
    active_cache_seconds: float = Field(
        default=2.0,
        ge=0.0,
        description="How long a process trusts its cached active version and API keys.",
    )
    model_cache_size: int = Field(default=64, ge=1, description="Loaded models kept per process.")
    plot_cache_size: int = Field(
        default=256,
        ge=1,
        description="Rendered calibration plots kept per process (API and history browser).",
    )
    offload_points: int = Field(
        default=20_000,
        ge=1,
        description="Batches of at least this many points are computed in a worker thread.",
    )
    log_level: str = Field(default="INFO")
    access_log: bool = Field(default=True, description="One JSON log line per request.")
    sqlite_busy_timeout_s: float = Field(default=60.0, gt=0)
    bench_endpoints: bool = Field(
        default=False, description="Expose the /_bench echo baselines (bench/ only)."
    )
    warm_kernels: bool = Field(
        default=True,
        description="Compile (or load from numba's disk cache) every transform kernel at "
        "start, before serving, so that no request pays for compilation.",
    )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
