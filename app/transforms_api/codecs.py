"""Request and response encodings of transform points.

JSON batches are parsed by orjson straight into lists and then one numpy array;
no pydantic model ever sees a large point list. Binary batches are N×2
little-endian float64, row-major; ``.npy`` is numpy's own format.
"""

from __future__ import annotations

import gc
import io
import math
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import orjson

from app.core.errors import AppError
from app.core.inputs import json_error

JSON = "application/json"
OCTET = "application/octet-stream"
NPY = "application/x-npy"
ENCODINGS = {JSON: "json", OCTET: "binary", NPY: "npy"}
#: Above this body size the garbage collector is paused while orjson builds lists:
#: millions of small lists otherwise trigger repeated full collections (3× slower).
GC_PAUSE_BYTES = 1 << 20


@dataclass(frozen=True)
class SinglePoint:
    a: float
    b: float


def media_type(content_type: str | None) -> str:
    if not content_type:
        raise AppError(
            415,
            "missing Content-Type; send application/json, application/octet-stream "
            "or application/x-npy",
        )
    media = content_type.split(";", 1)[0].strip().lower()
    if media not in ENCODINGS:
        raise AppError(
            415,
            f"unsupported Content-Type {media!r}; send application/json, "
            "application/octet-stream or application/x-npy",
        )
    return media


def loads(body: bytes) -> Any:
    if not body:
        raise AppError(400, "request body is empty; send a JSON object")
    pause = len(body) > GC_PAUSE_BYTES and gc.isenabled()
    if pause:
        gc.disable()
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise json_error(body, exc) from None
    finally:
        if pause:
            gc.enable()


def _coordinate(data: dict[str, Any], name: str) -> float:
    value = data[name]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise AppError(
            422,
            f"{name} must be a number, got {value!r}",
            errors=[{"field": name, "message": "not a number"}],
        )
    value = float(value)
    if not math.isfinite(value):
        raise AppError(
            422,
            f"{name} must be a finite number, got {value!r}",
            errors=[{"field": name, "message": "not finite"}],
        )
    return value


def check_batch_size(n: int, limit: int) -> None:
    if n > limit:
        raise AppError(413, f"batch of {n} points exceeds the limit of {limit} points")


def check_json_batch_bytes(body: bytes, limit: int) -> None:
    """413 before parsing for a JSON body holding more than ``limit`` points could.

    Parsed, every JSON list costs ~64 bytes and every number ~32: ``[[],[],…]`` grows
    ~20-fold, so the limit on points is checked on the raw bytes first. A batch of N
    pairs holds N + 1 lists and 2N − 1 commas outside the pairs' own; extra commas or
    brackets beyond that are not a batch of at most ``limit`` points.
    """
    if len(body) <= GC_PAUSE_BYTES:
        return
    lists = body.count(b"[")
    if lists > limit + 1:
        raise AppError(
            413, f"batch of at least {lists - 1} points exceeds the limit of {limit} points"
        )
    if body.count(b",") > 2 * limit + 16:
        raise AppError(413, f"JSON body holds more values than a batch of {limit} points")


def only_numbers(body: bytes, data: dict[str, Any]) -> bool:
    """True if every JSON value in ``body`` under the top-level keys is a number or a list.

    A cheap test on the raw bytes: strings need quotes beyond those of the keys, and the
    only other scalars are ``true``, ``false`` and ``null``. When in doubt (a key with an
    escaped quote, a key spelling "null"...) it answers False and the caller checks the
    values one by one.
    """
    return (
        body.count(b'"') == 2 * len(data)
        and b"true" not in body
        and b"false" not in body
        and b"null" not in body
    )


def all_numbers(points: list[Any]) -> bool:
    return all(type(value) is float or type(value) is int for value in chain.from_iterable(points))


def json_points(
    data: Any, names: tuple[str, str], limit: int, body: bytes = b""
) -> SinglePoint | np.ndarray:
    """A single point ``{a, b}`` or a batch ``{"points": [[a, b], ...]}``."""
    a, b = names
    if not isinstance(data, dict):
        raise AppError(
            422,
            f'body must be {{"{a}": .., "{b}": ..}} or {{"points": [[{a}, {b}], ...]}}, '
            f"got a JSON {type(data).__name__}",
        )
    if "points" in data:
        points = data["points"]
        if not isinstance(points, list):
            raise AppError(
                422,
                f"points must be a list of [{a}, {b}] pairs",
                errors=[{"field": "points", "message": "not a list"}],
            )
        check_batch_size(len(points), limit)
        arr = pairs_to_array(points)
        # np.fromiter would take true as 1.0 and "1" as 1.0: only numbers are points.
        if arr is not None and not only_numbers(body, data) and not all_numbers(points):
            arr = None
        if arr is None:
            raise AppError(
                422,
                f"points must be a list of [{a}, {b}] pairs of numbers",
                errors=[{"field": "points", "message": "wrong shape"}],
            )
        check_finite(arr)
        return arr
    missing = [n for n in names if n not in data]
    if missing:
        raise AppError(
            422,
            f'body must be {{"{a}": .., "{b}": ..}} or {{"points": [[{a}, {b}], ...]}}; '
            f"missing {', '.join(missing)}",
            errors=[{"field": n, "message": "missing"} for n in missing],
        )
    return SinglePoint(_coordinate(data, a), _coordinate(data, b))


def pairs_to_array(points: list[Any]) -> np.ndarray | None:
    """(N, 2) float64 from a list of [a, b] lists, or None if it is not one.

    ``np.fromiter`` over the flattened pairs is about 1.5× faster than ``np.array`` on
    nested lists (no shape discovery); the lengths are checked first so that a triple
    next to a single cannot pass as two pairs.
    """
    n = len(points)
    try:
        lengths = np.fromiter(map(len, points), dtype=np.intp, count=n)
        if n and (lengths.min() != 2 or lengths.max() != 2):
            return None
        flat = np.fromiter(chain.from_iterable(points), dtype=np.float64, count=2 * n)
    except (TypeError, ValueError):
        return None
    return flat.reshape(n, 2)


def check_finite(arr: np.ndarray) -> None:
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        first = int(np.flatnonzero(~finite)[0])
        raise AppError(
            422,
            f"points[{first}] is not a pair of finite numbers",
            errors=[{"field": f"points.{first}", "message": "not finite"}],
        )


def binary_points(body: bytes, limit: int) -> np.ndarray:
    if len(body) % 16:
        raise AppError(
            422,
            f"binary body of {len(body)} bytes is not a whole number of float64 pairs "
            "(16 bytes each)",
        )
    check_batch_size(len(body) // 16, limit)
    arr = np.frombuffer(body, dtype="<f8").reshape(-1, 2)
    check_finite(arr)
    return arr


def npy_header(body: bytes) -> tuple[tuple[int, ...], bool, np.dtype[Any], int]:
    """(shape, fortran_order, dtype, offset of the data) from a ``.npy`` header, read
    without allocating anything."""
    stream = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported .npy version {version[0]}.{version[1]}")
    except (ValueError, OSError, EOFError, SyntaxError, TypeError) as exc:
        raise AppError(422, f"body is not a valid .npy array: {exc}") from None
    return tuple(int(n) for n in shape), bool(fortran), dtype, stream.tell()


def npy_points(body: bytes, limit: int) -> np.ndarray:
    shape, fortran, dtype, offset = npy_header(body)
    if len(shape) != 2 or shape[1] != 2 or dtype.kind not in "fiu" or dtype.hasobject:
        raise AppError(422, f".npy array must be (N, 2) numbers, got shape {shape} dtype {dtype}")
    check_batch_size(shape[0], limit)
    expected = shape[0] * 2 * dtype.itemsize
    if len(body) - offset != expected:
        raise AppError(
            422,
            f".npy header declares shape {shape} of {dtype} ({expected} bytes of data), "
            f"but the body holds {len(body) - offset} bytes after the header",
        )
    flat = np.frombuffer(body, dtype=dtype, count=2 * shape[0], offset=offset)
    arr = flat.reshape(shape, order="F" if fortran else "C")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    check_finite(arr)
    return arr


def npy_bytes(arr: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(arr, dtype="<f8"), allow_pickle=False)
    return buffer.getvalue()
