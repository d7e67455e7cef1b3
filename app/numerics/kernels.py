"""Compiled point kernels (numba): one pass over (N, 2) points each.

The per-degree kernels are generated into ``_generated.py`` (unrolled per polynomial
degree by ``kernelgen.py``, which also explains their design); the others are written
by hand in ``pointkernels.py`` (the uncertainty maps' in ``lookupkernels.py``); all are
built from the primitives of ``kernel_primitives.py``. Models call them through the
typed wrappers of ``kernel_calls.py``; :func:`run` is the untyped entry point below
those.

Each kernel is a block worker: it claims blocks of points from a shared counter until
none is left. A serial call runs it on the calling thread; a parallel call also on
:func:`threads` − 1 helper threads (the workers release the GIL), and returns as
soon as every block is done — a helper that a busy core has not even started yet
holds nothing up, it just finds no block. Both are the same compiled code and every
point's result depends on that point alone, so serial and parallel results are
bit-identical. :func:`run` picks serial below :data:`PARALLEL_THRESHOLD` points
(:data:`PARALLEL_THRESHOLDS` for the iterative kernels): handing work to a helper
costs more than a small batch takes.

A kernel is compiled with an explicit signature on first use and cached on disk
(``cache=True``), so after :func:`warm_up` (run at service start) no request pays
for compilation.

Stale caches: numba keys a kernel's cache entry on the source file that *defines* the
kernel (``_generated.py``, ``pointkernels.py`` or ``lookupkernels.py``: its path and
timestamp), not on the files of the functions it calls, whose code is compiled (mostly
inlined) into it.
After editing ``kernel_primitives.py`` alone, the kernels would load their old
machine code from the cache: delete the cache files first
(``find app -name '*.nbi' -delete; find app -name '*.nbc' -delete``), or touch
the kernel modules.

Conventions
-----------
``win``  (4,) = (centre_u, centre_v, 1/half_range_u, 1/half_range_v): the input
         normalisation of a polynomial.
``c``    (2, n_terms) power-basis coefficients in normalised coordinates, graded
         lexicographic order, one row per output; ``cs``, ``ct`` likewise for the
         partial derivatives ∂/∂s, ∂/∂t (degree m − 1).
``lat``  (4,) = (x0, y0, 1/step_x, 1/step_y) of the ideal lattice.
``idx_x``, ``idx_y``  lattice indices (float64) of a residual table's nodes.
``rect`` (4,) = (x_min, x_max, y_min, y_max) of the calibrated region, mm.
``cells`` (rows − 1, cols − 1, 8) per-cell bilinear coefficients of a node table, see
         :func:`cell_coefficients`.

Builds use ``error_model="numpy"``: a float division by zero gives inf/NaN instead of
raising, so that the branch-free passes of the iterative kernels need no per-division
check (which would stop vectorisation); the kernels test determinants explicitly.
No ``fastmath``: results are IEEE-exact.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numba
import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from . import _generated, lookupkernels, pointkernels
from .kernel_primitives import BLOCK
from .kernelgen import DEGREES, LOCATOR_DEGREES

#: Batches at least this large run on all threads. A parallel call costs ~20 µs more
#: (handing work to the pool) and gains nothing while the other core is busy; on an
#: idle machine it halves the time. Measured on the 2-core bench machine, the switch
#: is set where a serial call takes ~150 µs: there the loss under contention stays
#: below ~15 % and the idle gain is ~35 %. One-pass kernels take ~5 ns a point …
PARALLEL_THRESHOLD = 32_768
#: … the iterative ones 15–25 ns.
PARALLEL_THRESHOLDS = {
    "poly_newton": 8_192,
    "combined_forward": 8_192,
    "grid_forward": 8_192,
    "radial_newton": 8_192,
    "patch_fixed_point": 8_192,
}

# Inputs are declared read-only (writable arrays convert to them; cached, shared
# models keep theirs frozen); outputs are writable.
_R1 = types.Array(types.float64, 1, "C", readonly=True)
_R2 = types.Array(types.float64, 2, "C", readonly=True)
_R3 = types.Array(types.float64, 3, "C", readonly=True)
_RB2 = types.Array(types.boolean, 2, "C", readonly=True)
_W2 = types.Array(types.float64, 2, "C")
_WB1 = types.Array(types.boolean, 1, "C")
_f, _i = types.float64, types.int64
# counter[0]: next block to claim, counter[1]: blocks finished.
_COUNTER = types.Array(types.int64, 1, "C")

#: Kernel arguments (each worker takes ``counter, n_blk`` first); the first argument
#: is always the (N, 2) point array. The first five are generated per degree
#: (:data:`PER_DEGREE`), the others are hand-written (``pointkernels.py``, and
#: ``lookupkernels.py`` for :data:`LOOKUP_KERNELS`).
SIGNATURES = {
    "poly_eval": types.void(_R2, _R1, _R2, _W2),
    "poly_eval_rect": types.void(_R2, _R1, _R2, _R1, _f, _W2, _WB1),
    "poly_newton": types.void(_R2, _R2, _R1, _R2, _R2, _R2, _f, _f, _i, _W2, _WB1),
    "combined_forward": types.void(
        _R2, _R1, _R2, _R1, _R1, _R1, _f, _R3, _R1, _f, _f, _i, _W2, _WB1, _WB1
    ),
    "grid_forward": types.void(_R2, _R1, _R2, _R1, _i, _i, _R3, _RB2, _f, _W2, _WB1, _WB1),
    "table_add": types.void(_R2, _R1, _R1, _R1, _f, _R3, _W2),
    "grid_inverse": types.void(_R2, _R1, _i, _i, _R3, _f, _W2, _WB1),
    "rect_ood": types.void(_R2, _R1, _f, _WB1),
    "radial_eval": types.void(_R2, _R1, _W2),
    "radial_eval_rect": types.void(_R2, _R1, _R1, _f, _W2, _WB1),
    "radial_newton": types.void(_R2, _R2, _R1, _f, _f, _i, _W2, _WB1),
    "patch_add": types.void(_R2, _R1, _R1, _R1, _f, _R3, _W2),
    "patch_fixed_point": types.void(
        _R2, _R1, _R1, _R1, _f, _R3, _f, _f, _R1, _f, _f, _i, types.boolean, _W2, _WB1, _WB1
    ),
    "uncertainty_at": types.void(_R2, _R2, _R1, _R3, _R1, _W2),
}
PER_DEGREE = {
    "poly_eval": DEGREES,
    "poly_eval_rect": DEGREES,
    "poly_newton": DEGREES,
    "combined_forward": DEGREES,
    "grid_forward": LOCATOR_DEGREES,
}

#: The kernels defined in ``lookupkernels.py`` (the uncertainty maps').
LOOKUP_KERNELS = frozenset({"uncertainty_at"})

Worker = Callable[..., None]
_workers: dict[tuple[str, int], Worker] = {}
_lock = threading.Lock()


def _source_name(name: str, degree: int) -> str:
    return f"{name}_{degree}" if name in PER_DEGREE else name


def worker(name: str, degree: int = 0) -> Worker:
    """The compiled block worker ``name`` (for ``degree``), compiling or loading it once."""
    key = (name, degree)
    fn = _workers.get(key)
    if fn is None:
        with _lock:
            fn = _workers.get(key)
            if fn is None:
                src = _source_name(name, degree)
                hand = lookupkernels if name in LOOKUP_KERNELS else pointkernels
                py = getattr(_generated if name in PER_DEGREE else hand, src)
                sig = types.void(_COUNTER, _i, *SIGNATURES[name].args)
                fn = njit(sig, cache=True, nogil=True, error_model="numpy")(py)
                _workers[key] = fn
    return fn


def get(name: str, degree: int = 0, parallel: bool = False) -> Callable[..., None]:
    """Kernel ``name`` (for ``degree``) as a function of its arguments, serial or parallel."""
    fn = worker(name, degree)

    def call(*args: Any) -> None:
        (_run_parallel if parallel else _run_serial)(fn, args)

    return call


def run(name: str, degree: int, n_points: int, *args: Any) -> None:
    """Run a kernel on a batch, serial or parallel by its size."""
    fn = worker(name, degree)
    if n_points >= PARALLEL_THRESHOLDS.get(name, PARALLEL_THRESHOLD):
        _run_parallel(fn, args)
    else:
        _run_serial(fn, args)


def _n_blocks(args: tuple[Any, ...]) -> int:
    return (int(args[0].shape[0]) + BLOCK - 1) // BLOCK


def _run_serial(fn: Worker, args: tuple[Any, ...]) -> None:
    fn(np.zeros(2, np.int64), _n_blocks(args), *args)


def _run_parallel(fn: Worker, args: tuple[Any, ...]) -> None:
    n_blk = _n_blocks(args)
    helpers = min(threads() - 1, n_blk - 1)
    if helpers <= 0:
        _run_serial(fn, args)
        return
    counter = np.zeros(2, np.int64)
    pool = _pool()
    futures = [pool.submit(fn, counter, n_blk, *args) for _ in range(helpers)]
    fn(counter, n_blk, *args)
    # The blocks this thread did not do are claimed by helpers, which are at work on
    # them; wait for those, not for helpers that have not started (they find none).
    spins = 0
    while counter[1] < n_blk:
        if all(f.done() for f in futures):
            break
        spins += 1
        time.sleep(0 if spins < 1000 else 1e-5)
    if counter[1] < n_blk:  # a helper failed (allocation): re-raise its error
        for f in futures:
            f.result()
        raise RuntimeError(f"kernel {fn.__name__}: {n_blk - counter[1]} blocks not done")


def threads() -> int:
    """Threads a parallel call uses: numba's thread count, at most the usable cores."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(numba.get_num_threads(), cores))


_executor: ThreadPoolExecutor | None = None
_executor_pid = 0


def _pool() -> ThreadPoolExecutor:
    """The helper threads, created on first use (and again in a forked child)."""
    global _executor, _executor_pid
    if _executor is None or _executor_pid != os.getpid():
        with _lock:
            if _executor is None or _executor_pid != os.getpid():
                _executor = ThreadPoolExecutor(
                    max_workers=max(1, threads() - 1), thread_name_prefix="numerics-kernel"
                )
                _executor_pid = os.getpid()
    return _executor


def cell_coefficients(table: NDArray[np.float64]) -> NDArray[np.float64]:
    """(rows − 1, cols − 1, 8) bilinear coefficients of each cell of a (rows, cols, 2) table.

    Cell (i, j) maps local (s, t) ∈ [0, 1]² to a + b s + c t + d s t with a = p00,
    b = p10 − p00, c = p01 − p00, d = p11 − p10 − p01 + p00 (p10 the next column, p01
    the next row), stored (a0, a1, b0, b1, c0, c1, d0, d1): one cache line per cell
    for the forward search.
    """
    p00, p10 = table[:-1, :-1], table[:-1, 1:]
    p01, p11 = table[1:, :-1], table[1:, 1:]
    a, b, c = p00, p10 - p00, p01 - p00
    d = p11 - p10 - p01 + p00
    return np.ascontiguousarray(np.concatenate([a, b, c, d], axis=-1), dtype=np.float64)


def warm_up() -> int:
    """Compile (or load from the disk cache) every kernel; returns how many."""
    count = 0
    for name in SIGNATURES:
        for degree in PER_DEGREE.get(name, (0,)):
            worker(name, degree)
            count += 1
    return count
