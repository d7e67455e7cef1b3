"""Jinja filters: numbers, times and ages as a metrology engineer reads them."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Any

from jinja2 import Environment

from app.calibrations.certificate import conditioning

VERDICTS = {
    "stable": "stable during measurement",
    "drifting": "drifting",
    "not_tested": "not tested (fewer than 3 repetitions)",
}


def num(value: Any, digits: int = 3) -> str:
    """A number with ``digits`` decimals; "—" for missing values."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "—" if value is None else str(value)
    if not math.isfinite(value):
        return "—"
    if value != 0 and abs(value) < 10 ** (-digits):
        return f"{value:.2e}"
    return f"{value:.{digits}f}"


def sci(value: Any) -> str:
    """Condition numbers and the like: 3 significant digits."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "—"
    return f"{value:.3g}"


def when(value: Any) -> str:
    """UTC time to the minute, e.g. "2025-03-01 09:30 UTC"."""
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value)
        except ValueError:
            return value
    if not isinstance(value, datetime):
        return "—"
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC")


def iso(value: Any) -> str:
    return (
        value.astimezone(UTC).isoformat().replace("+00:00", "Z")
        if isinstance(value, datetime)
        else ""
    )


def age(value: Any, now: datetime | None = None) -> str:
    """How long ago: "3 d", "5 h", "12 min"."""
    if not isinstance(value, datetime):
        return "—"
    seconds = ((now or datetime.now(UTC)) - value).total_seconds()
    if seconds < 0:
        return "in the future"
    for size, unit in ((86400 * 365.25, "y"), (86400, "d"), (3600, "h"), (60, "min")):
        if seconds >= size:
            amount = seconds / size
            text = f"{amount:.1f}" if amount < 10 and unit in ("y",) else f"{int(amount)}"
            return f"{text} {unit}"
    return "just now"


def verdict(value: Any) -> str:
    return VERDICTS.get(str(value), str(value) if value else "—")


def node(value: Any) -> str:
    if isinstance(value, list | tuple) and len(value) == 2:
        return f"row {value[0]}, col {value[1]}"
    return "—"


def param(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return str(value)


def install(env: Environment) -> None:
    env.filters.update(
        num=num,
        sci=sci,
        when=when,
        iso=iso,
        age=age,
        verdict=verdict,
        node=node,
        param=param,
        conditioning=conditioning,
    )
