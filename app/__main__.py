"""Command line: ``python -m app serve | migrate | keys … | demo [--serve] | backup PATH |
verify``."""

from __future__ import annotations

import argparse
import sqlite3
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from app.core.config import Settings, get_settings

if TYPE_CHECKING:
    from app.core.db import Database


def _database(settings: Settings) -> Database:
    from app.core.db import Database

    return Database(settings.database_url, settings)


def cmd_migrate(settings: Settings, args: argparse.Namespace) -> int:
    from app.core.migrate import current_revision, upgrade

    db = _database(settings)
    upgrade(db.engine, args.revision)
    print(f"schema at revision {current_revision(db.engine)} ({settings.database_url})")
    db.dispose()
    return 0


def cmd_serve(settings: Settings, args: argparse.Namespace) -> int:
    import uvicorn

    from app.core.logging import configure_logging

    configure_logging(settings.log_level)
    uvicorn.run(
        "app.main:app",
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_config=None,
        access_log=False,
        proxy_headers=True,
        http="httptools",
        loop="uvloop",
        # Longer than a proxy keeps an idle connection to us (docker/nginx.conf: 60 s):
        # the proxy closes first. With uvicorn's 5 s the proxy reused connections we
        # were closing, and a POST it may not retry came back as a 502.
        timeout_keep_alive=KEEP_ALIVE_S,
    )
    return 0


#: Seconds an idle client connection is kept open (see :func:`cmd_serve`).
KEEP_ALIVE_S = 75


def cmd_keys(settings: Settings, args: argparse.Namespace) -> int:
    from app.auth import service
    from app.core.migrate import check_schema

    db = _database(settings)
    check_schema(db.engine)
    with db.write_session() as session:
        if args.keys_command == "create":
            key, secret = service.create_key(session, args.role, args.label, actor="cli")
            print(
                f"id:     {key.id}\nrole:   {key.role}\nsecret: {secret}\n"
                "(the secret is shown once; only its hash is stored)"
            )
        elif args.keys_command == "list":
            for key in service.list_keys(session):
                state = f"revoked {key.revoked_at:%Y-%m-%d}" if key.revoked_at else "active"
                print(f"{key.id}  {key.role:8}  {state:18}  {key.label}")
        else:
            service.revoke_key(session, args.key_id, actor="cli")
            print(f"revoked {args.key_id}")
    db.dispose()
    return 0


def cmd_demo(settings: Settings, args: argparse.Namespace) -> int:
    from app.demo import run_demo

    run_demo(settings, host=args.host, port=args.port)
    if args.serve:
        return cmd_serve(settings, args)
    return 0


def cmd_backup(settings: Settings, args: argparse.Namespace) -> int:
    """A consistent copy of a live SQLite database; for PostgreSQL, how to make one."""
    from pathlib import Path

    from app.core.db import is_sqlite
    from app.ops.integrity import BackupError, backup_sqlite, pg_dump_advice

    if not is_sqlite(settings.database_url):
        print(pg_dump_advice(settings.database_url, args.path))
        return 2
    try:
        size = backup_sqlite(settings.database_url, Path(args.path), overwrite=args.overwrite)
    except (BackupError, OSError, sqlite3.Error) as exc:
        print(f"backup failed: {exc}", file=sys.stderr)
        return 1
    print(f"backed up {settings.database_url} to {args.path} ({size} bytes; integrity ok)")
    return 0


def cmd_verify(settings: Settings, args: argparse.Namespace) -> int:
    """Every stored grid and model against its content hash, versions, active calibrations."""
    from app.core.migrate import SchemaOutdatedError, check_schema
    from app.ops.integrity import verify

    db = _database(settings)
    try:
        check_schema(db.engine)
        report = verify(db.engine)
    except SchemaOutdatedError as exc:
        print(exc, file=sys.stderr)
        return 1
    finally:
        db.dispose()
    checked = f"{report.grids} grids, {report.calibrations} calibrations, {report.devices} devices"
    if report.ok:
        print(f"verified {checked}: no problem found")
        return 0
    print(f"checked {checked}: {len(report.problems)} problems", file=sys.stderr)
    for problem in report.problems:
        print(f"  - {problem}", file=sys.stderr)
    return 1


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m app", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP service (uvicorn)")
    demo = sub.add_parser("demo", help="create a simulated device with an active calibration")
    demo.add_argument("--serve", action="store_true", help="then serve it")
    for cmd in (serve, demo):
        cmd.add_argument("--host", default="127.0.0.1")
        cmd.add_argument("--port", type=int, default=8000)
        cmd.add_argument("--workers", type=int, default=1)

    migrate = sub.add_parser("migrate", help="upgrade the database schema")
    migrate.add_argument("revision", nargs="?", default="head")

    keys = sub.add_parser("keys", help="manage API keys")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    create = keys_sub.add_parser("create")
    create.add_argument("role", choices=["reader", "operator", "admin"])
    create.add_argument("--label", default="")
    keys_sub.add_parser("list")
    revoke = keys_sub.add_parser("revoke")
    revoke.add_argument("key_id")
    sub.add_parser("warm", help="compile the transform kernels into numba's disk cache")
    backup = sub.add_parser(
        "backup", help="copy a live SQLite database consistently (PostgreSQL: how to)"
    )
    backup.add_argument("path", help="the file to write")
    backup.add_argument("--overwrite", action="store_true", help="replace an existing file")
    sub.add_parser(
        "verify",
        help="check every grid and model against its content hash, gapless versions and "
        "one active calibration per device; exit status 1 if anything is wrong",
    )
    return p


def cmd_warm(settings: Settings, args: argparse.Namespace) -> int:
    """Compile every transform kernel into numba's disk cache (install and image build)."""
    import time

    from app.numerics import kernels

    started = time.perf_counter()
    count = kernels.warm_up()
    print(f"{count} kernels compiled or loaded in {time.perf_counter() - started:.1f} s")
    return 0


COMMANDS = {
    "serve": cmd_serve,
    "migrate": cmd_migrate,
    "keys": cmd_keys,
    "demo": cmd_demo,
    "warm": cmd_warm,
    "backup": cmd_backup,
    "verify": cmd_verify,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return COMMANDS[args.command](get_settings(), args)


if __name__ == "__main__":
    sys.exit(main())
