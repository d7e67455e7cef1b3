"""The evaluator interface and the registry of methods."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ._common import BoolArray, FloatArray, Lattice, Solver


@dataclass(frozen=True)
class Evaluation:
    """Raw evaluator output: points (N, 2), out_of_domain and not_converged masks (N,)."""

    points: FloatArray
    out_of_domain: BoolArray
    not_converged: BoolArray


class Evaluator(Protocol):
    """One method's arithmetic, built from its model document."""

    @property
    def lattice(self) -> Lattice:
        """The plate lattice the model was fitted on."""
        ...

    def forward(self, pts: FloatArray) -> Evaluation:
        """(u, v) device units → (x, y) plate mm."""
        ...

    def inverse_fit(self, pts: FloatArray) -> Evaluation:
        """(x, y) → (u, v) by the separately fitted inverse."""
        ...

    def inverse_exact(self, pts: FloatArray) -> Evaluation:
        """(x, y) → (u, v) by solving forward(u) = x."""
        ...


#: method name → builder(document, solver). Add a method with :func:`register`.
EVALUATORS: dict[str, Callable[[dict[str, Any], Solver], Evaluator]] = {}


def register(
    method: str,
) -> Callable[
    [Callable[[dict[str, Any], Solver], Evaluator]], Callable[[dict[str, Any], Solver], Evaluator]
]:
    """Decorator: ``@register("poly")`` on a builder ``(document, solver) -> Evaluator``."""

    def wrap(
        builder: Callable[[dict[str, Any], Solver], Evaluator],
    ) -> Callable[[dict[str, Any], Solver], Evaluator]:
        EVALUATORS[method] = builder
        return builder

    return wrap


def no_flags(n: int) -> BoolArray:
    return np.zeros(n, dtype=np.bool_)
