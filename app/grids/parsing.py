"""Reading plate uploads: JSON bodies and ``text/csv`` with ``row,col,repeat,u,v``.

Sizes are checked against :class:`UploadLimits` before anything is allocated: the
plate's nodes, then nodes × repetitions (a 138-byte body may claim a 1000 × 1000 plate
measured 30 times), and the measured fraction of every repetition once the data are read
(a ten-line CSV may claim the same plate). CSV is read as a stream straight into the
samples array, so its cost is the array's, never a Python object per line.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.core.config import Settings
from app.core.errors import AppError, calibration_error_problem
from app.core.inputs import NUL_MESSAGE, parse_json, to_utc, utf8_error
from app.grids.schemas import NOTE_MAX_LENGTH, OPERATOR_MAX_LENGTH, GridUpload
from app.numerics.errors import PlateError
from app.numerics.plate import Measurement, Plate

CSV_HEADER = ("row", "col", "repeat", "u", "v")
NOTHING_MEASURED = "no node was measured: every value is null"


#: Lists nest at most this deep in ``measured`` (``measured[r][i][j] = [u, v]``).
MAX_MEASURED_DEPTH = 4


@dataclass(frozen=True)
class UploadLimits:
    """What one upload may cost; see the ``CALIB_MAX_PLATE_*`` settings."""

    max_nodes: int = 50_000
    max_samples: int = 250_000
    min_measured_fraction: float = 0.25

    @classmethod
    def of(cls, settings: Settings) -> UploadLimits:
        return cls(
            settings.max_plate_nodes, settings.max_plate_samples, settings.min_measured_fraction
        )


def _invalid(field: str, message: str) -> AppError:
    return AppError(422, message, errors=[{"field": field, "message": message}])


def check_plate_nodes(rows: Any, cols: Any, limits: UploadLimits) -> None:
    """422 for a plate larger than the limit, before anything of its size exists."""
    if isinstance(rows, bool) or isinstance(cols, bool):
        return
    if not (isinstance(rows, int) and isinstance(cols, int) and rows >= 2 and cols >= 2):
        return  # the plate's own checks name the field
    nodes = rows * cols
    if nodes > min(limits.max_nodes, limits.max_samples):
        limit = min(limits.max_nodes, limits.max_samples)
        raise _invalid(
            "plate",
            f"plate of {rows} × {cols} = {nodes} nodes exceeds the limit of {limit} nodes",
        )


def _samples_limit(repetitions: int, nodes: int, limits: UploadLimits) -> AppError:
    return _invalid(
        "measured",
        f"measured holds {repetitions} repetitions of {nodes} nodes "
        f"({repetitions * nodes} node measurements), more than the limit of "
        f"{limits.max_samples}",
    )


def measured_bound(measured: Any) -> int:
    """An upper bound on the repetitions ``measured`` holds (what the core allocates),
    found without recursion; 422 if lists nest deeper than ``measured[r][i][j] = [u, v]``."""
    if not isinstance(measured, list):
        return 1
    deepest = 0
    stack: list[tuple[list[Any], int]] = [(measured, 1)]
    while stack:
        current, depth = stack.pop()
        deepest = max(deepest, depth)
        for item in current:
            if isinstance(item, list):
                if depth + 1 > MAX_MEASURED_DEPTH:
                    raise _invalid(
                        "measured",
                        f"measured nests lists more than {MAX_MEASURED_DEPTH} deep; send "
                        "measured[r][i][j] = [u, v] or, for one repetition, measured[i][j]",
                    )
                stack.append((item, depth + 1))
    return max(1, len(measured)) if deepest == MAX_MEASURED_DEPTH else 1


def all_null(value: Any) -> bool:
    """True if a nested list holds nothing but nulls (no number, string or boolean)."""
    stack = [value]
    while stack:
        current = stack.pop()
        if isinstance(current, list):
            stack.extend(current)
        elif current is not None:
            return False
    return True


def check_measured_fraction(
    measurement: Measurement, limits: UploadLimits, *, field: str, first: int = 0
) -> None:
    """422 unless every repetition measures at least the configured fraction of the nodes."""
    nodes = measurement.plate.n_nodes
    needed = math.ceil(limits.min_measured_fraction * nodes)
    counts = np.isfinite(measurement.samples).all(axis=-1).sum(axis=(1, 2))
    for r, count in enumerate(counts.tolist()):
        if count < needed:
            raise _invalid(
                field,
                f"repetition {r + first} measures {count} of the plate's {nodes} nodes; "
                f"every repetition must measure at least "
                f"{limits.min_measured_fraction:.0%} of them ({needed})",
            )


@dataclass(frozen=True)
class ParsedUpload:
    measurement: Measurement
    measured_at: datetime | None
    operator: str | None
    note: str | None


#: Largest accepted plate step: a kilometre. Larger finite steps pass the plate's own
#: checks but overflow the report's computations.
MAX_STEP_MM = 1e6


def check_plate_scale(plate: Plate) -> Plate:
    for name in ("step_x", "step_y"):
        value = float(getattr(plate, name))
        if value > MAX_STEP_MM:
            message = f"plate.{name} must be at most {MAX_STEP_MM:g} mm, got {value:g}"
            raise AppError(422, message, errors=[{"field": f"plate.{name}", "message": message}])
    return plate


def plate_error(exc: PlateError) -> AppError:
    return calibration_error_problem(exc, default_field="measured")


def pydantic_error(exc: ValidationError, prefix: str = "") -> AppError:
    items = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        items.append(
            {
                "field": f"{prefix}{loc}" if loc else prefix.rstrip(".") or "body",
                "message": err["msg"],
            }
        )
    return AppError(422, "invalid request: " + ", ".join(i["field"] for i in items), errors=items)


def parse_json_body(body: bytes) -> Any:
    return parse_json(body)


def check_aware(value: datetime | None, field: str) -> datetime | None:
    if value is not None and value.tzinfo is None:
        raise AppError(
            422,
            f"{field} must be an RFC 3339 time with a zone (e.g. 'Z'), got {value.isoformat()}",
            errors=[{"field": field, "message": "time zone missing"}],
        )
    return to_utc(value, field) if value is not None else None


def check_json_upload_bytes(body: bytes, limits: UploadLimits) -> None:
    """Refuse, before parsing, a body holding more JSON lists or values than an upload
    within the limits can: parsed, ``[[],[],…]`` grows ~20-fold."""
    allowance = 2 * limits.max_samples + 2 * NOTE_MAX_LENGTH + 1000
    if body.count(b"[") > allowance or body.count(b",") > allowance + limits.max_samples:
        raise _invalid(
            "measured",
            f"the body holds more values than an upload of at most {limits.max_samples} "
            "node measurements can",
        )


def parse_json_upload(body: bytes, limits: UploadLimits | None = None) -> ParsedUpload:
    limits = limits or UploadLimits()
    if len(body) > 1 << 20:
        check_json_upload_bytes(body, limits)
    data = parse_json_body(body)
    if not isinstance(data, dict):
        raise AppError(422, f"request body must be a JSON object, got {type(data).__name__}")
    if isinstance(data.get("plate"), dict):
        check_plate_nodes(data["plate"].get("rows"), data["plate"].get("cols"), limits)
    try:
        upload = GridUpload.model_validate(data)
    except ValidationError as exc:
        raise pydantic_error(exc) from None
    try:
        plate = Plate(
            upload.plate.rows, upload.plate.cols, upload.plate.step_x, upload.plate.step_y
        )
        check_plate_scale(plate)
        repetitions = measured_bound(upload.measured)
        if repetitions * plate.n_nodes > limits.max_samples:
            raise _samples_limit(repetitions, plate.n_nodes, limits)
        measurement = Measurement.from_nested(plate, upload.measured)
    except PlateError as exc:
        if isinstance(upload.measured, list) and all_null(upload.measured):
            raise AppError(
                422, NOTHING_MEASURED, errors=[{"field": "measured", "message": NOTHING_MEASURED}]
            ) from None
        raise plate_error(exc) from None
    check_measured_fraction(measurement, limits, field="measured")
    return ParsedUpload(
        measurement, check_aware(upload.measured_at, "measured_at"), upload.operator, upload.note
    )


def parse_plate_query(query: dict[str, str], limits: UploadLimits) -> Plate:
    values: dict[str, Any] = {}
    for name, kind in (("rows", int), ("cols", int), ("step_x", float), ("step_y", float)):
        raw = query.get(name)
        if raw is None:
            raise AppError(
                422,
                f"a CSV upload needs the plate in the query: {name} is missing",
                errors=[{"field": f"query.{name}", "message": "missing"}],
            )
        try:
            if kind is int and not (raw.strip().lstrip("+-").isascii() and len(raw) <= 12):
                raise ValueError(raw)
            values[name] = kind(raw)
        except ValueError:
            raise AppError(
                422,
                f"query parameter {name} must be {'an integer' if kind is int else 'a number'}, "
                f"got {raw!r}",
                errors=[{"field": f"query.{name}", "message": "not a number"}],
            ) from None
    check_plate_nodes(values["rows"], values["cols"], limits)
    try:
        return check_plate_scale(Plate(**values))
    except PlateError as exc:
        raise plate_error(exc) from None


def _csv_error(line: int, message: str) -> AppError:
    detail = f"CSV line {line}: {message}"
    return AppError(422, detail, errors=[{"field": "body", "message": detail}])


def _shown(text: str) -> str:
    """A cell as quoted in a message: long ones cut (a cell may be 100 000 characters)."""
    return repr(text if len(text) <= 40 else f"{text[:40]}…")


def _csv_float(text: str, name: str, line: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _csv_error(line, f"{name} must be a number or empty, got {_shown(text)}") from None
    if not math.isfinite(value):
        raise _csv_error(line, f"{name} must be a finite number, got {_shown(text)}")
    return value


def _csv_index(text: str, name: str, line: int, upper: int, why: str = "") -> int:
    # int() also reads '٣' and '1_000'; more than 12 digits is out of range anyway.
    if not (text.isascii() and text.isdigit() and len(text) <= 12):
        if text.startswith("-") and text[1:].isascii() and text[1:].isdigit():
            raise _csv_error(line, f"{name} {_shown(text)[1:-1]} is out of range (0 … {upper - 1})")
        raise _csv_error(line, f"{name} must be an integer, got {_shown(text)}")
    value = int(text)
    if value >= upper:
        raise _csv_error(line, f"{name} {value} is out of range (0 … {upper - 1}){why}")
    return value


def _csv_records(body: bytes) -> Iterator[list[str]]:
    """The CSV's records, decoded as a stream (no copy of the text, no list of lines);
    any line ending (LF, CRLF, CR); 422 for bytes that are not UTF-8 or a malformed line."""
    stream = io.TextIOWrapper(io.BytesIO(body), encoding="utf-8-sig", newline="")
    reader = csv.reader(stream)
    try:
        yield from reader
    except UnicodeDecodeError:
        detail = (utf8_error(body) or "not valid UTF-8").replace("request body", "CSV body")
        raise AppError(422, detail, errors=[{"field": "body", "message": detail}]) from None
    except csv.Error as exc:
        raise _csv_error(reader.line_num, str(exc)) from None


def parse_csv_samples(
    plate: Plate, body: bytes, limits: UploadLimits | None = None
) -> tuple[np.ndarray, int]:
    """(ℓ, rows, cols, 2) samples from CSV lines ``row,col,repeat,u,v`` (u, v empty =
    missing), and the number of the first repetition (0 or 1).

    Rows and columns count from 0; repetitions from 0 or 1, without gaps, at most as
    many as the limit on node measurements allows. Nodes not listed are missing.
    """
    limits = limits or UploadLimits()
    nodes = plate.n_nodes
    most = max(1, limits.max_samples // nodes)
    records = _csv_records(body)
    header = next(records, None)
    if header is None or tuple(h.strip().lower() for h in header) != CSV_HEADER:
        shown = ",".join(header or [])
        raise _csv_error(1, f"the header must be {','.join(CSV_HEADER)}, got {_shown(shown)}")
    # Repetitions are numbered from 0 or 1: room for numbers 0 … most, trimmed below.
    samples = np.full((most + 1, plate.rows, plate.cols, 2), np.nan)
    seen = np.zeros((most + 1, plate.rows, plate.cols), dtype=bool)
    why = (
        f": a plate of {nodes} nodes may be measured at most {most} times "
        f"({limits.max_samples} node measurements)"
    )
    line = 1
    for line, record in enumerate(records, start=2):
        if not record or all(not cell.strip() for cell in record):
            continue
        if len(record) != 5:
            raise _csv_error(line, f"expected 5 fields, got {len(record)}")
        row = _csv_index(record[0].strip(), "row", line, plate.rows)
        col = _csv_index(record[1].strip(), "col", line, plate.cols)
        rep = _csv_index(record[2].strip(), "repeat", line, most + 1, why)
        u_text, v_text = record[3].strip(), record[4].strip()
        if seen[rep, row, col]:
            raise _csv_error(line, f"node (row {row}, col {col}, repeat {rep}) appears twice")
        seen[rep, row, col] = True
        if not u_text and not v_text:
            continue
        if not u_text or not v_text:
            raise _csv_error(line, "give both u and v, or neither for a missing node")
        samples[rep, row, col] = (_csv_float(u_text, "u", line), _csv_float(v_text, "v", line))
    present = np.flatnonzero(seen.any(axis=(1, 2))).tolist()
    if not present:
        raise AppError(
            422, "CSV body has no data lines", errors=[{"field": "body", "message": "empty"}]
        )
    first = present[0]
    if first not in (0, 1) or present != list(range(first, first + len(present))):
        raise AppError(
            422,
            f"CSV repeat numbers must run 0, 1, 2… or 1, 2, 3… without gaps, got {present[:10]}",
            errors=[{"field": "body", "message": "repeat numbers"}],
        )
    if len(present) > most:
        raise _csv_error(line, f"repeat {present[-1]} is out of range (1 … {most}){why}")
    return samples[first : first + len(present)].copy(), first


ANNOTATION_LENGTHS = {"operator": OPERATOR_MAX_LENGTH, "note": NOTE_MAX_LENGTH}


def check_annotation(name: str, value: str | None, field: str | None = None) -> str | None:
    """``operator`` or ``note`` given outside a JSON body (query, form): the JSON body's
    limits, and no NUL character (PostgreSQL cannot store one)."""
    if value is None:
        return None
    most = ANNOTATION_LENGTHS[name]
    if len(value) > most:
        raise _invalid(field or name, f"{name} must be at most {most} characters, got {len(value)}")
    if "\x00" in value:
        raise _invalid(field or name, f"{name} {NUL_MESSAGE}")
    return value


def parse_csv_upload(
    body: bytes, query: dict[str, str], limits: UploadLimits | None = None
) -> ParsedUpload:
    limits = limits or UploadLimits()
    plate = parse_plate_query(query, limits)
    operator = check_annotation("operator", query.get("operator"), "query.operator")
    note = check_annotation("note", query.get("note"), "query.note")
    measured_at = None
    if "measured_at" in query:
        try:
            measured_at = datetime.fromisoformat(query["measured_at"])
        except ValueError:
            raise AppError(
                422,
                f"measured_at must be an RFC 3339 time, got {_shown(query['measured_at'])}",
                errors=[{"field": "query.measured_at", "message": "not a time"}],
            ) from None
    measured_at = check_aware(measured_at, "measured_at")
    samples, first = parse_csv_samples(plate, body, limits)
    try:
        measurement = Measurement(plate, samples)
    except PlateError as exc:
        raise plate_error(exc) from None
    check_measured_fraction(measurement, limits, field="body", first=first)
    return ParsedUpload(measurement, measured_at, operator, note)
