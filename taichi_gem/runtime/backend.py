"""Explicit, idempotent Taichi initialisation (the backend is chosen at the edge).

``init(arch, precision)`` is the only place that calls ``ti.init``. It may be called
again with the same arguments (a no-op); a different arch or precision after kernels
ran is refused, since Taichi cannot switch backends under live data.
"""

from __future__ import annotations

from dataclasses import dataclass

ARCHS = ("cpu", "cuda", "vulkan", "metal", "gpu")
PRECISIONS = ("float64", "float32")


@dataclass(frozen=True)
class Runtime:
    """What actually runs: the requested and resolved arch, and the float precision."""

    arch: str
    precision: str
    resolved_arch: str

    @property
    def on_cpu(self) -> bool:
        """Whether the resolved backend is Taichi's CPU one (x64 or arm64)."""
        return self.resolved_arch in ("x64", "arm64", "cpu")

    @property
    def np_float(self):
        import numpy as np

        return np.float64 if self.precision == "float64" else np.float32


_runtime: Runtime | None = None

# A parallel loop on Taichi's CPU backend wakes its thread pool at every launch: ~100 us
# whatever the loop holds (a serialized loop: ~25 us; benchmarks/bench_serial.py). Below
# this many disks a batch's loops run serialized on the calling thread (docs/cell_solver.md,
# "Serial launches of small batches"). Same bits either way: no kernel sums in parallel.
SERIAL_BELOW_DISKS = 50000


# Each cell's iterative loops (a BiCGSTAB solve, a chunk of FIRE steps) in one thread, one
# launch for all its iterations (True), or batch-wide launches per iteration, parallel over
# disks (False: what a GPU needs). None: True on the CPU backend. Same bits either way
# (docs/cell_solver.md, "A cell's whole BiCGSTAB solve in one thread").
CELL_LOOPS: bool | None = None


# Repeated kernel launches skip Taichi's per-call Python argument handling (None or True;
# see taichi_gem/runtime/launch.py), or go through Taichi every time (False). CPU backend only.
# Same compiled code, same bits either way.
FAST_LAUNCH: bool | None = None


# Taichi 1.7's CPU backend hands a parallel range loop to its thread pool in tasks of 512
# to 1024 iterations, so a loop over the cells of a batch (512 or fewer) ran on one thread
# whatever its work (measured: cpu time = wall time; 1024 iterations used both cores; the
# packing generator had met it too, generate_kernels.CELL_STRIDE). A per-cell loop
# therefore runs over CELL_SPREAD slots per cell on the CPU, the first slot of each doing
# the cell: one cell per task (more in big batches), handed to the threads as they free
# up. Same arithmetic per cell, so the same bits.
CELL_SPREAD = 1024


def cell_spread(serial) -> int:
    """Loop slots per cell of a per-cell kernel loop (compile time): CELL_SPREAD on the
    CPU backend, 1 in a serial batch and off the CPU (a GPU runs a thread per slot)."""
    return 1 if serial or not runtime_info().on_cpu else CELL_SPREAD


def cell_loops() -> bool:
    """Whether iterative loops run per cell in one thread (see :data:`CELL_LOOPS`)."""
    return runtime_info().on_cpu if CELL_LOOPS is None else bool(CELL_LOOPS)


def serial_launches(n_disks: int) -> bool:
    """Whether a batch of ``n_disks`` disks compiles its loops serialized: on the CPU
    backend below :data:`SERIAL_BELOW_DISKS`, never on a GPU (one thread there)."""
    return runtime_info().on_cpu and n_disks < SERIAL_BELOW_DISKS


def init(arch: str = "cpu", precision: str = "float64", *, quiet: bool = True,
         fast_math: bool = False) -> Runtime:
    """Initialise Taichi once for this process.

    Parameters
    ----------
    arch : {"cpu", "cuda", "vulkan", "metal", "gpu"}
        Backend. ``gpu`` lets Taichi pick an available GPU backend.
    precision : {"float64", "float32"}
        Default float type of every cell kernel. float64 is the default; float32 is an
        option whose error is measured in ``benchmarks/``.
    quiet : bool
        Silence Taichi's banner.
    fast_math : bool
        Taichi's ``fast_math`` (off by default, which is not Taichi's default): with it
        LLVM may reassociate and contract floating-point operations, differently in the
        serial and the parallel form of a kernel and from one CPU model to another, so a
        cell's bits would depend on its batch and on the machine (measured: an AMD EPYC
        gave other tangents for the two forms, which an Intel Xeon had given alike;
        docs/cell_solver.md, "Batch independence and determinism"). For benchmarks only.

    Returns
    -------
    Runtime
        The arch and precision in force (also available as :func:`runtime_info`).
    """
    global _runtime
    if arch not in ARCHS:
        raise ValueError(f"unknown arch {arch!r}: choose one of {', '.join(ARCHS)}")
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}: choose float64 or float32")
    if _runtime is not None:
        if (_runtime.arch, _runtime.precision) == (arch, precision):
            return _runtime
        raise RuntimeError(
            f"taichi_gem already initialised with arch={_runtime.arch}, "
            f"precision={_runtime.precision}; cannot switch to {arch}/{precision}"
        )
    import taichi as ti

    ti_arch = {
        "cpu": ti.cpu,
        "cuda": ti.cuda,
        "vulkan": ti.vulkan,
        "metal": ti.metal,
        "gpu": ti.gpu,
    }[arch]
    fp = ti.f64 if precision == "float64" else ti.f32
    ti.init(
        arch=ti_arch,
        default_fp=fp,
        default_ip=ti.i32,
        random_seed=0,
        fast_math=bool(fast_math),
        offline_cache=True,
        log_level=ti.WARN if quiet else ti.INFO,
    )
    resolved = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if arch == "cpu" and resolved not in ("x64", "arm64"):
        resolved = resolved
    if precision == "float64" and resolved in ("metal", "vulkan"):
        # These backends lack f64; fail loudly instead of silently computing in f32.
        raise RuntimeError(f"precision float64 is not supported on {resolved}; use --precision float32")
    _runtime = Runtime(arch=arch, precision=precision, resolved_arch=resolved)
    return _runtime


def runtime_info() -> Runtime:
    """The runtime in force; raises if :func:`init` was not called."""
    if _runtime is None:
        raise RuntimeError("taichi_gem.init(arch=..., precision=...) has not been called")
    return _runtime
