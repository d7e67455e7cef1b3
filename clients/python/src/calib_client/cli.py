"""``calib``: the command line for lab work, on :mod:`calib_client` only (no server install).

The service's address and key come from ``--url`` / ``--key`` or the environment
(``CALIB_URL``, default ``http://127.0.0.1:8000``; ``CALIB_KEY``)::

    calib upload examples/plate.json --device scanner-2 --fit
    calib upload plate.csv --device scanner-2 --step 5 --fit --activate
    calib fit scanner-2 g01a2... --method poly --degree 5 --no-activate
    calib history scanner-2
    calib transform scanner-2 points.f64 xy.npy --at 2025-03-01T12:00:00Z
    calib export scanner-2 3 --as csv -o residuals-v3.csv
    calib export scanner-2 3 --as npy -o map-v3.npy
    calib export scanner-2 3 --as pdf -o certificate-v3.pdf

Exit status 0 on success, 1 when the service refuses (its problem details on stderr),
2 for a wrong command line or an unreadable file.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from .client import Client
from .errors import ApiError, CalibClientError
from .models import load_model

DEFAULT_URL = "http://127.0.0.1:8000"
#: Points per request of ``calib transform`` (progress is reported after each).
CHUNK_POINTS = 500_000


class UsageError(Exception):
    """A wrong argument or an unreadable input file (exit status 2)."""


# ----------------------------------------------------------------------------- files


def read_points(path: Path) -> np.ndarray:
    """(N, 2) points from ``.csv`` (two columns, optional header), ``.npy`` or ``.f64``."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif suffix == ".f64":
            raw = path.read_bytes()
            if len(raw) % 16:
                raise UsageError(f"{path}: {len(raw)} bytes is not a whole number of (u, v) pairs")
            arr = np.frombuffer(raw, "<f8").reshape(-1, 2)
        elif suffix == ".csv":
            arr = _read_point_csv(path)
        else:
            raise UsageError(f"{path}: unknown format {suffix!r}; use .csv, .npy or .f64")
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise UsageError(f"{path}: expected N × 2 points, got shape {arr.shape}")
    return arr


def _read_point_csv(path: Path) -> np.ndarray:
    rows: list[tuple[float, float]] = []
    with path.open(newline="") as f:
        for n, line in enumerate(csv.reader(f), start=1):
            if not line or not "".join(line).strip():
                continue
            if len(line) < 2:
                raise ValueError(f"line {n}: expected two columns, got {len(line)}")
            try:
                rows.append((float(line[0]), float(line[1])))
            except ValueError:
                if rows or n > 1:
                    raise ValueError(f"line {n}: not a number: {line[:2]}") from None
                # the header
    return np.array(rows, dtype=np.float64).reshape(-1, 2)


def write_array(path: Path, arr: np.ndarray, header: Sequence[str]) -> None:
    """``.npy``, raw little-endian float64 ``.f64`` or ``.csv`` with a header line."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        np.save(path, arr)
    elif suffix == ".f64":
        path.write_bytes(np.ascontiguousarray(arr, dtype="<f8").tobytes())
    elif suffix == ".csv":
        with path.open("w", newline="") as f:
            out = csv.writer(f)
            out.writerow(header)
            out.writerows((repr(float(v)) for v in row) for row in arr)
    else:
        raise UsageError(f"{path}: unknown format {suffix!r}; use .csv, .npy or .f64")


def read_measurement(
    path: Path, args: argparse.Namespace
) -> tuple[np.ndarray, dict[str, Any], dict[str, Any]]:
    """(measured, plate, annotations) from an upload body ``.json``, a ``row,col,repeat,u,v``
    ``.csv`` or an ``.npy`` array (repetitions, rows, cols, 2) / (rows, cols, 2)."""
    suffix = path.suffix.lower()
    notes: dict[str, Any] = {}
    try:
        if suffix == ".json":
            body = json.loads(path.read_text())
            if not isinstance(body, dict) or "measured" not in body:
                raise UsageError(f"{path}: expected an upload body with 'plate' and 'measured'")
            measured = _nested_to_array(body["measured"])
            plate = dict(body.get("plate") or {})
            notes = {k: body[k] for k in ("measured_at", "operator", "note") if k in body}
        elif suffix == ".csv":
            measured = _read_measurement_csv(path, args.rows, args.cols)
            plate = {}
        elif suffix == ".npy":
            measured = np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
            plate = {}
        else:
            raise UsageError(f"{path}: unknown format {suffix!r}; use .json, .csv or .npy")
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None
    if measured.ndim == 3:
        measured = measured[None]
    if measured.ndim != 4 or measured.shape[-1] != 2:
        raise UsageError(f"{path}: expected (repetitions, rows, cols, 2), got {measured.shape}")
    step_x = args.step_x if args.step_x is not None else args.step
    step_y = args.step_y if args.step_y is not None else args.step
    plate.setdefault("rows", measured.shape[1])
    plate.setdefault("cols", measured.shape[2])
    if step_x is not None:
        plate["step_x"] = step_x
    if step_y is not None:
        plate["step_y"] = step_y
    missing = [k for k in ("step_x", "step_y") if k not in plate]
    if missing:
        raise UsageError(f"{path}: the plate's step is unknown: give --step (or --step-x/--step-y)")
    for key, value in (
        ("measured_at", args.measured_at),
        ("operator", args.operator),
        ("note", args.note),
    ):
        if value is not None:
            notes[key] = value
    return measured, plate, notes


def _nested_to_array(nested: Any) -> np.ndarray:
    def walk(node: Any) -> Any:
        if node is None:
            return [np.nan, np.nan]
        if isinstance(node, list) and node and isinstance(node[0], int | float):
            return node
        if isinstance(node, list):
            return [walk(n) for n in node]
        raise ValueError(f"not a reading: {node!r}")

    return np.asarray(walk(nested), dtype=np.float64)


def _read_measurement_csv(path: Path, rows: int | None, cols: int | None) -> np.ndarray:
    text = path.read_text()
    reader = csv.DictReader(io.StringIO(text.replace("\r\n", "\n").replace("\r", "\n")))
    need = {"row", "col", "repeat", "u", "v"}
    if reader.fieldnames is None or not need <= {f.strip() for f in reader.fieldnames}:
        raise ValueError("expected the header row,col,repeat,u,v")
    entries: list[tuple[int, int, int, float, float]] = []
    for n, line in enumerate(reader, start=2):
        line = {k.strip(): (v or "").strip() for k, v in line.items() if k is not None}
        try:
            u = float(line["u"]) if line["u"] else np.nan
            v = float(line["v"]) if line["v"] else np.nan
            entries.append((int(line["row"]), int(line["col"]), int(line["repeat"]), u, v))
        except ValueError:
            raise ValueError(f"line {n}: not a number in {line}") from None
    if not entries:
        raise ValueError("no measurements")
    table = np.array(entries, dtype=np.float64)
    r0 = int(table[:, 2].min())
    if r0 not in (0, 1) or table[:, :2].min() < 0:
        raise ValueError("rows and columns count from 0, repetitions from 0 or 1")
    n_rows = rows or int(table[:, 0].max()) + 1
    n_cols = cols or int(table[:, 1].max()) + 1
    reps = int(table[:, 2].max()) - r0 + 1
    measured = np.full((reps, n_rows, n_cols, 2), np.nan)
    i, j, r = table[:, 0].astype(int), table[:, 1].astype(int), table[:, 2].astype(int) - r0
    if i.max() >= n_rows or j.max() >= n_cols:
        raise ValueError(f"a node lies outside the {n_rows} × {n_cols} plate")
    measured[r, i, j] = table[:, 3:5]
    return measured


# ----------------------------------------------------------------------------- commands


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _summary(cal: dict[str, Any] | None) -> str:
    if not cal:
        return "no calibration"
    fwd = (cal.get("summary") or {}).get("forward") or {}
    s_r = fwd.get("s_R_cv", fwd.get("s_R"))
    figure = f", s_R (cross-validated) {s_r:.3f} µm" if isinstance(s_r, int | float) else ""
    reasons = cal.get("rejection_reasons") or []
    why = f" ({'; '.join(map(str, reasons))})" if reasons else ""
    return f"version {cal['version']} {cal['status']} ({cal['method']}{figure}){why}"


def cmd_upload(api: Client, args: argparse.Namespace, out: TextIO) -> None:
    measured, plate, notes = read_measurement(Path(args.file), args)
    reps, rows, cols = measured.shape[:3]
    _progress(
        f"uploading {rows} × {cols} nodes × {reps} repetitions to {args.device}"
        + (" and fitting" if args.fit else "")
        + " …"
    )
    answer = api.upload(
        args.device,
        measured,
        plate=plate,
        fit=args.fit,
        activate=True if args.activate else None,
        measured_at=notes.get("measured_at"),
        operator=notes.get("operator"),
        note=notes.get("note"),
    )
    if args.json:
        json.dump(answer, out, indent=2)
        out.write("\n")
        return
    grid = answer["grid"]
    verdict = (grid.get("stability") or {}).get("verdict", "not_tested")
    out.write(f"grid {grid['id']} (stability: {verdict})\n")
    if args.fit:
        out.write(_summary(answer.get("calibration")) + "\n")


def _param_value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def cmd_fit(api: Client, args: argparse.Namespace, out: TextIO) -> None:
    params: dict[str, Any] = {}
    if args.method:
        params["method"] = args.method
    if args.degree is not None:
        params["degree"] = args.degree
    for item in args.param or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UsageError(f"--param {item!r}: expected NAME=VALUE")
        params[name] = _param_value(value)
    _progress(f"fitting grid {args.grid} of {args.device} …")
    cal = api.fit(args.device, args.grid, activate=args.activate, **params)
    if args.json:
        json.dump(cal, out, indent=2)
        out.write("\n")
    else:
        out.write(_summary(cal) + "\n")


def cmd_history(api: Client, args: argparse.Namespace, out: TextIO) -> None:
    items = list(api.calibrations(args.device, status=args.status))
    if args.json:
        json.dump(items, out, indent=2)
        out.write("\n")
        return
    header = ("version", "status", "method", "valid_from", "created_at", "s_R_cv_um", "R_max_cv_um")
    out.write("\t".join(header) + "\n")
    for c in items:
        fwd = (c.get("summary") or {}).get("forward") or {}

        def num(key: str, fwd: dict[str, Any] = fwd) -> str:
            value = fwd.get(key)
            return f"{value:.3f}" if isinstance(value, int | float) else "-"

        row = (
            str(c["version"]),
            str(c["status"]),
            str(c["method"]),
            str(c.get("valid_from", "-")),
            str(c.get("created_at", "-")),
            num("s_R_cv"),
            num("R_max_cv"),
        )
        out.write("\t".join(row) + "\n")


def cmd_transform(api: Client, args: argparse.Namespace, out: TextIO) -> None:
    points = read_points(Path(args.input))
    target = Path(args.output)
    if target.suffix.lower() not in (".csv", ".npy", ".f64"):
        raise UsageError(f"{target}: unknown format {target.suffix!r}; use .csv, .npy or .f64")
    direction = "inverse" if args.inverse else "forward"
    n = points.shape[0]
    version, at = args.version, args.at
    parts: list[np.ndarray] = []
    out_of_domain = 0
    done = 0
    for start in range(0, max(n, 1), CHUNK_POINTS):
        chunk = points[start : start + CHUNK_POINTS]
        kwargs: dict[str, Any] = {
            "version": version,
            "at": at,
            "extrapolation": args.extrapolation,
            "uncertainty": args.uncertainty,
        }
        if args.inverse and args.exact:
            kwargs["inverse"] = "exact"
        call = api.inverse if args.inverse else api.forward
        res = call(args.device, chunk, **kwargs)
        # Every chunk on the version the first one got (an activation meanwhile changes nothing).
        version, at = res.version, None
        cols = [res.points] if res.uncertainty is None else [res.points, res.uncertainty]
        parts.append(np.hstack(cols) if len(cols) > 1 else res.points)
        out_of_domain += len(res.out_of_domain)
        done += chunk.shape[0]
        if n > CHUNK_POINTS:
            _progress(f"{direction}: {done:,} / {n:,} points ({100 * done / n:.0f} %)")
    result = np.vstack(parts) if parts else np.empty((0, 2))
    names = ("x", "y") if direction == "forward" else ("u", "v")
    header = [*names] + ([f"s_{names[0]}", f"s_{names[1]}"] if result.shape[1] == 4 else [])
    write_array(target, result, header)
    out.write(
        f"{n} points {direction} with version {version} → {target} "
        f"({out_of_domain} out of domain)\n"
    )


def residual_table(cal: dict[str, Any], plate: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """One line per plate node: nominal position, forward residuals (µm) and inverse
    residuals (device units) from the calibration's report; empty where not measured."""
    report = cal.get("report") or {}
    rows, cols = int(plate["rows"]), int(plate["cols"])
    sx, sy = float(plate["step_x"]), float(plate["step_y"])
    sections = []
    for direction, suffix in (("forward", "um"), ("inverse", "device")):
        res = (report.get(direction) or {}).get("residuals") or {}
        for comp in ("x", "y", "r"):
            if comp in res:
                named = {"x": "u", "y": "v"}.get(comp, comp) if direction == "inverse" else comp
                sections.append((f"{direction}_{named}_{suffix}", res[comp]))
    if not sections:
        raise CalibClientError(f"calibration version {cal.get('version')} has no residual tables")
    header = ["row", "col", "x_mm", "y_mm", *[name for name, _ in sections]]
    lines: list[list[Any]] = []
    for i in range(rows):
        for j in range(cols):
            x = (j - (cols - 1) / 2.0) * sx
            y = (i - (rows - 1) / 2.0) * sy
            values = []
            for _, table in sections:
                value = table[i][j] if i < len(table) and j < len(table[i]) else None
                values.append("" if value is None else repr(float(value)))
            lines.append([i, j, repr(x), repr(y), *values])
    return header, lines


def dense_map(document: dict[str, Any], plate: dict[str, Any], density: int) -> np.ndarray:
    """(R, C, 4) ``x, y, u, v`` on a lattice ``density`` times as dense as the plate's:
    plate positions (mm) and where the device reads them (the inverse map, device units)."""
    rows, cols = int(plate["rows"]), int(plate["cols"])
    sx, sy = float(plate["step_x"]) / density, float(plate["step_y"]) / density
    R, C = (rows - 1) * density + 1, (cols - 1) * density + 1
    x = (np.arange(C) - (C - 1) / 2.0) * sx
    y = (np.arange(R) - (R - 1) / 2.0) * sy
    xy = np.stack(np.meshgrid(x, y), axis=-1).reshape(-1, 2)
    uv = load_model(document).inverse(xy).points
    return np.concatenate([xy, uv], axis=1).reshape(R, C, 4)


def cmd_export(api: Client, args: argparse.Namespace, out: TextIO) -> None:
    target = Path(args.output or f"{args.device}-v{args.version}.{args.as_}")
    if args.as_ == "pdf":
        body = api.certificate(args.device, args.version)
        target.write_bytes(body)
        out.write(f"certificate of version {args.version} ({len(body):,} bytes) → {target}\n")
        return
    path = f"/v1/devices/{args.device}/calibrations/{int(args.version)}"
    cal = api.get_json(path)
    plate = api.get_json(f"/v1/devices/{args.device}/grids/{cal['grid_id']}")["plate"]
    if args.as_ == "csv":
        header, lines = residual_table(cal, plate)
        with target.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(lines)
        out.write(f"residual tables of version {args.version} ({len(lines)} nodes) → {target}\n")
    else:
        _progress(f"evaluating version {args.version} on a {args.density}× denser lattice …")
        arr = dense_map(api.model(args.device, args.version), plate, args.density)
        np.save(target, arr)
        out.write(f"dense map x, y, u, v of version {args.version} {arr.shape} → {target}\n")


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calib",
        description="Command line of the calibration service (calib_client).",
        epilog="CALIB_URL and CALIB_KEY in the environment give --url and --key.",
    )
    parser.add_argument("--url", default=os.environ.get("CALIB_URL", DEFAULT_URL))
    parser.add_argument("--key", default=os.environ.get("CALIB_KEY"))
    parser.add_argument("--timeout", type=float, default=120.0)
    parser.add_argument("--json", action="store_true", help="print the service's answers")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("upload", help="upload a plate measurement (.json, .csv, .npy)")
    p.add_argument("file")
    p.add_argument("--device", required=True)
    p.add_argument("--fit", action="store_true", help="also fit it with the device's profile")
    p.add_argument("--activate", action="store_true", help="activate the new calibration")
    p.add_argument("--rows", type=int, help="plate rows (CSV: default the largest row + 1)")
    p.add_argument("--cols", type=int, help="plate columns (CSV: default the largest col + 1)")
    p.add_argument("--step", type=float, help="plate step in mm, both directions")
    p.add_argument("--step-x", type=float)
    p.add_argument("--step-y", type=float)
    p.add_argument("--measured-at", help="RFC 3339 time of the measurement")
    p.add_argument("--operator")
    p.add_argument("--note")
    p.set_defaults(run=cmd_upload)

    p = sub.add_parser("fit", help="fit a stored grid")
    p.add_argument("device")
    p.add_argument("grid")
    p.add_argument("--method")
    p.add_argument("--degree", type=int)
    p.add_argument("--param", action="append", metavar="NAME=VALUE", help="any fit parameter")
    p.add_argument("--activate", action=argparse.BooleanOptionalAction, default=None)
    p.set_defaults(run=cmd_fit)

    p = sub.add_parser("history", help="a device's calibrations, newest first")
    p.add_argument("device")
    p.add_argument("--status")
    p.set_defaults(run=cmd_history)

    p = sub.add_parser("transform", help="transform a file of points (.csv, .npy, .f64)")
    p.add_argument("device")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--inverse", action="store_true", help="plate mm → device units")
    p.add_argument("--exact", action="store_true", help="with --inverse: Newton on the forward")
    p.add_argument("--version", type=int)
    p.add_argument("--at", help="the calibration valid at this RFC 3339 time")
    p.add_argument("--extrapolation", choices=("flag", "nan", "error"))
    p.add_argument("--uncertainty", action="store_true", help="add s_x, s_y columns")
    p.set_defaults(run=cmd_transform)

    p = sub.add_parser(
        "export", help="residual tables (.csv), a dense map (.npy) or the certificate (.pdf)"
    )
    p.add_argument("device")
    p.add_argument("version", type=int)
    p.add_argument("--as", dest="as_", choices=("csv", "npy", "pdf"), required=True)
    p.add_argument("-o", "--output")
    p.add_argument("--density", type=int, default=4, help="npy: lattice refinement (4)")
    p.set_defaults(run=cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "transform" and args.version is not None and args.at is not None:
        parser.error("give --version or --at, not both")
    try:
        with Client(args.url, key=args.key, timeout=args.timeout) as api:
            args.run(api, args, sys.stdout)
    except UsageError as exc:
        print(f"calib: {exc}", file=sys.stderr)
        return 2
    except ApiError as exc:
        print(f"calib: {exc.status}: {exc.detail}", file=sys.stderr)
        for error in exc.errors or []:
            print(f"  {error.get('field')}: {error.get('message')}", file=sys.stderr)
        return 1
    except CalibClientError as exc:
        print(f"calib: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
