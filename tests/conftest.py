"""Test-session set-up: Taichi is initialised once, from the environment.

TAICHI_GEM_ARCH (default cpu) and TAICHI_GEM_PRECISION (default float64) pick the
backend. Tolerances follow the precision in force: :func:`tol` gives a float64 tolerance
its float32 counterpart, :func:`eps_tol` writes a rounding floor in units of the
precision's eps (:func:`precision_eps`), and a test marked ``float64_only(reason)`` is
skipped in float32 with that reason (docs/cell_solver.md, "What float32 guarantees").
"""

import os

import numpy as np
import pytest

from taichi_gem.cell.solver import CONTACT_ROUNDING

ARCH = os.environ.get("TAICHI_GEM_ARCH", "cpu")
PRECISION = os.environ.get("TAICHI_GEM_PRECISION", "float64")
F64 = PRECISION == "float64"
DTYPE = np.float64 if F64 else np.float32


def precision_eps() -> float:
    """Machine epsilon of the precision in force (2.2e-16 float64, 1.2e-7 float32)."""
    return float(np.finfo(DTYPE).eps)


def eps_tol(t64: float, units: float, scale: float = 1.0) -> float:
    """A rounding floor: ``t64`` in float64 (the check exactly as written for it), and in
    float32 the larger of ``t64`` and ``units`` x eps x ``scale``, the rounding a quantity
    computed in float32 carries (``units``: how many roundings of size eps x ``scale``;
    ``scale`` 1 for a relative tolerance)."""
    return t64 if F64 else max(t64, units * precision_eps() * scale)


def force_tol(t64: float, kn: float, r_max: float, fmean: float = 1.0) -> float:
    """A force tolerance (N, or relative to ``fmean`` N when given): ``t64`` in float64; in
    float32 at least the float32 equilibrium floor, the rounding of one contact force from
    its branch vector, CONTACT_ROUNDING eps kn 2 r_max (kn N/mm, r_max mm; the bound the
    cell solver holds a loaded float32 cell to, docs/cell_solver.md). Forces, residuals
    and stresses of a float32 cell are resolved no finer than that relative to the mean
    contact force."""
    return eps_tol(t64, CONTACT_ROUNDING, kn * 2.0 * r_max / fmean)


def tol(t64: float, t32: float | None = None) -> float:
    """The tolerance for the precision in force (float32 gets ``t32`` or sqrt-ish)."""
    if PRECISION == "float64":
        return t64
    return t32 if t32 is not None else max(t64, 1e-4)


def pytest_collection_modifyitems(config, items):
    """``float64_only(reason)``: a check float32 cannot pass (stated by ``reason``) is
    skipped in float32 with that reason; a marker without a reason is refused in any
    precision, so the float64 suite catches it."""
    for item in items:
        mark = item.get_closest_marker("float64_only")
        if mark is None:
            continue
        reason = mark.kwargs.get("reason", mark.args[0] if mark.args else "")
        if not reason:
            raise pytest.UsageError(f"{item.nodeid}: float64_only needs a reason")
        if not F64:
            item.add_marker(pytest.mark.skip(reason=f"float64 only: {reason}"))


@pytest.fixture(scope="session")
def ti_runtime():
    """Initialise taichi_gem once per session; tests needing kernels depend on this."""
    import taichi_gem

    return taichi_gem.init(arch=ARCH, precision=PRECISION)
