"""Test-session set-up: Taichi is initialised once, from the environment.

TAICHI_GEM_ARCH (default cpu) and TAICHI_GEM_PRECISION (default float64) pick the
backend; :func:`tol` loosens a float64 tolerance for float32 runs.
"""

import os

import pytest

ARCH = os.environ.get("TAICHI_GEM_ARCH", "cpu")
PRECISION = os.environ.get("TAICHI_GEM_PRECISION", "float64")


def tol(t64: float, t32: float | None = None) -> float:
    """The tolerance for the precision in force (float32 gets ``t32`` or sqrt-ish)."""
    if PRECISION == "float64":
        return t64
    return t32 if t32 is not None else max(t64, 1e-4)


@pytest.fixture(scope="session")
def ti_runtime():
    """Initialise taichi_gem once per session; tests needing kernels depend on this."""
    import taichi_gem

    return taichi_gem.init(arch=ARCH, precision=PRECISION)
