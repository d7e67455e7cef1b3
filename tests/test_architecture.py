"""Import rules of the layers, read from the source (every import statement, at any depth).

``app.core`` is the shared infrastructure below the domains: it imports none of them
(the registry of every ORM model is :mod:`app.models`, above them). ``app.numerics`` is
the pure numerical core: it imports nothing else of ``app``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOMAINS = (
    "devices",
    "grids",
    "calibrations",
    "auth",
    "audit",
    "ui",
    "transforms_api",
    "ops",
    "plots",
)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(source: str, module: str, *, is_package: bool = False) -> Iterator[tuple[int, str]]:
    """(line, dotted name) of everything a module's source imports; ``from a import b``
    yields ``a`` and ``a.b`` (b may be a submodule), relative imports are resolved."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = module if is_package else module.rpartition(".")[0]
                for _ in range(node.level - 1):
                    package = package.rpartition(".")[0]
                base = f"{package}.{base}" if base else package
            yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def violations(folder: str, allowed: tuple[str, ...], forbidden: tuple[str, ...]) -> list[str]:
    """``file:line name`` for each import of a ``forbidden`` package not under ``allowed``."""
    found = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        module = module_name(path)
        source = path.read_text(encoding="utf-8")
        for line, name in imported(source, module, is_package=path.name == "__init__.py"):
            if any(within(name, f) for f in forbidden) and not any(
                within(name, a) for a in allowed
            ):
                found.append(f"{path.relative_to(ROOT)}:{line} {name}")
    return sorted(set(found))


def test_core_imports_no_domain_package() -> None:
    assert violations("app/core", (), tuple(f"app.{d}" for d in DOMAINS)) == []


def test_numerics_imports_nothing_else_of_the_app() -> None:
    assert violations("app/numerics", ("app.numerics",), ("app",)) == []


def test_every_layer_is_read() -> None:
    """The rules see the files they are about (an empty glob would pass anything)."""
    assert len(list((ROOT / "app/core").rglob("*.py"))) >= 10
    assert len(list((ROOT / "app/numerics").rglob("*.py"))) >= 20


@pytest.mark.parametrize(
    ("source", "module", "expected"),
    [
        ("from app.auth.service import Principal", "app.core.x", "app.auth.service"),
        ("import app.calibrations.models as m", "app.core.x", "app.calibrations.models"),
        ("from app import ui", "app.core.x", "app.ui"),
        ("def f():\n    from ..grids import parsing", "app.core.x", "app.grids.parsing"),
        (
            "from ...devices.service import get_device",
            "app.numerics.models.poly",
            "app.devices.service",
        ),
    ],
    ids=["from", "import-as", "from-app", "relative-in-function", "relative-two-up"],
)
def test_the_reader_sees_each_spelling_of_an_import(
    source: str, module: str, expected: str
) -> None:
    names = {name for _line, name in imported(source, module)}
    assert expected in names


def test_a_relative_import_inside_the_package_stays_inside() -> None:
    names = {name for _line, name in imported("from .errors import X", "app.numerics.fit")}
    assert names == {"app.numerics.errors", "app.numerics.errors.X"}
    names = {
        name
        for _line, name in imported("from . import poly", "app.numerics.models", is_package=True)
    }
    assert names == {"app.numerics.models", "app.numerics.models.poly"}


@pytest.mark.parametrize("script", sorted((ROOT / "bench").glob("*.py")), ids=lambda p: p.name)
def test_bench_scripts_compile(script: Path) -> None:
    """The benchmarks are not run by the suite; a script that does not even compile (a
    name used before its ``global`` declaration) would only show when someone runs it."""
    compile(script.read_text(encoding="utf-8"), str(script), "exec")
