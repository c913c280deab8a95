"""Explicit, idempotent Taichi initialisation (the backend is chosen at the edge).

``init(arch, precision)`` is the only place that calls ``ti.init``. It may be called
again with the same arguments (a no-op); a different arch or precision after kernels
ran is refused, since Taichi cannot switch backends under live data.

A GPU backend that was asked for and is not on this machine is a one-line
:class:`BackendUnavailable` naming what is available, never Taichi's silent fall-back to
the CPU: the GPU backends are probed first in a child process (:func:`available_gpus`),
since Taichi's own probe can end the process with a segmentation fault.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from dataclasses import dataclass

ARCHS = ("cpu", "cuda", "vulkan", "metal", "gpu")
PRECISIONS = ("float64", "float32")
# the GPU backends --arch offers, in the order ``gpu`` tries them
GPU_ARCHS = ("cuda", "vulkan", "metal")
# GPU backends without float64 (init refuses float64 there rather than compute in float32)
NO_FLOAT64 = ("vulkan", "metal")


class BackendUnavailable(ValueError):
    """A backend that was asked for and is not on this machine (one-line message)."""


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


# A child python asks Taichi which GPU backends it finds, one line "name 0|1" each.
# Taichi 1.7.4 answers with its own probe (taichi.lang.misc.is_arch_supported, the test
# ti.init itself makes); on a machine without a GPU that probe ends the process with a
# segmentation fault for OpenGL, which ti.gpu tries, so it runs where a crash costs only
# the child. OpenGL and GLES are not offered (--arch has cuda, vulkan, metal).
PROBE_CODE = """
import sys
import taichi as ti
from taichi.lang.misc import is_arch_supported
for name in sys.argv[1:]:
    print(name, int(bool(is_arch_supported(getattr(ti, name)))), flush=True)
"""
PROBE_TIMEOUT_S = 120.0  # a driver that hangs this long counts as absent


def probe_archs(names) -> dict:
    """Whether Taichi finds each GPU backend of ``names`` on this machine.

    Each is probed in a child process (see :data:`PROBE_CODE`), so a probe that crashes
    or hangs (a broken driver) loses only the child; that backend then counts as absent
    and the rest are probed in a new child.

    Returns
    -------
    dict
        name -> bool, for every name given.
    """
    found, left = {}, list(names)
    while left:
        try:
            proc = subprocess.run([sys.executable, "-c", PROBE_CODE, *left], capture_output=True,
                                  timeout=PROBE_TIMEOUT_S)
            out = proc.stdout
        except subprocess.TimeoutExpired as exc:
            out = exc.stdout or b""
        for line in out.decode(errors="replace").splitlines():
            words = line.split()
            if len(words) == 2 and words[0] in left and words[1] in ("0", "1"):
                found[words[0]] = words[1] == "1"
        left = [n for n in left if n not in found]
        if left:  # the child died (or hung) probing left[0]
            found[left.pop(0)] = False
    return found


@functools.lru_cache(maxsize=None)
def available_gpus() -> tuple:
    """The backends of :data:`GPU_ARCHS` that Taichi finds here (probed once a process)."""
    found = probe_archs(GPU_ARCHS)
    return tuple(a for a in GPU_ARCHS if found[a])


def _available_text() -> str:
    return ", ".join(("cpu",) + available_gpus())


def resolve_arch(arch: str, precision: str = "float64") -> str:
    """The backend ``init`` will start for ``arch``: ``cpu`` or one of :data:`GPU_ARCHS`.

    ``gpu`` is the first of :data:`GPU_ARCHS` that is here and has the precision.

    Raises
    ------
    BackendUnavailable
        One line: a GPU backend (or, for ``gpu``, any) that is not on this machine, with
        what is; float64 asked of a backend without it.
    """
    if arch == "cpu":
        return "cpu"
    if arch != "gpu":
        if arch not in available_gpus():
            raise BackendUnavailable(f"arch {arch}: Taichi finds no {arch} device on this "
                                     f"machine (available: {_available_text()})")
        if arch in NO_FLOAT64 and precision == "float64":
            raise BackendUnavailable(f"arch {arch}: precision float64 is not supported on "
                                     f"{arch}; use precision float32")
        return arch
    if not available_gpus():
        raise BackendUnavailable(f"arch gpu: Taichi finds no GPU backend on this machine (none "
                                 f"of {', '.join(GPU_ARCHS)}; available: cpu)")
    fits = [a for a in available_gpus() if not (precision == "float64" and a in NO_FLOAT64)]
    if not fits:
        raise BackendUnavailable(f"arch gpu: the GPU backends here ({', '.join(available_gpus())})"
                                 " have no float64; use precision float32, or arch cpu")
    return fits[0]


def init(arch: str = "cpu", precision: str = "float64", *, quiet: bool = True,
         fast_math: bool = False) -> Runtime:
    """Initialise Taichi once for this process.

    Parameters
    ----------
    arch : {"cpu", "cuda", "vulkan", "metal", "gpu"}
        Backend. ``gpu``: the first of cuda, vulkan, metal that is here and has the
        precision (:func:`resolve_arch`); the one that ran is ``Runtime.resolved_arch``.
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

    Raises
    ------
    BackendUnavailable
        The backend is not on this machine, lacks the precision, or Taichi started
        another one (``TI_ARCH`` in the environment): never a silent fall-back to the CPU.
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
    concrete = resolve_arch(arch, precision)
    import taichi as ti

    fp = ti.f64 if precision == "float64" else ti.f32
    try:
        ti.init(
            arch=getattr(ti, concrete),
            enable_fallback=False,  # a backend asked for and absent is an error, not the CPU
            default_fp=fp,
            default_ip=ti.i32,
            random_seed=0,
            fast_math=bool(fast_math),
            offline_cache=True,
            log_level=ti.WARN if quiet else ti.INFO,
        )
    except RuntimeError as exc:
        raise BackendUnavailable(f"arch {arch}: Taichi could not start {concrete} "
                                 f"({' '.join(str(exc).split())})") from None
    resolved = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if resolved != concrete and not (concrete == "cpu" and resolved in ("x64", "arm64")):
        env = os.environ.get("TI_ARCH")
        raise BackendUnavailable(f"arch {arch}: Taichi started {resolved} instead of {concrete}"
                                 + (f" (the environment sets TI_ARCH={env})" if env else ""))
    _runtime = Runtime(arch=arch, precision=precision, resolved_arch=resolved)
    return _runtime


def current_runtime() -> Runtime | None:
    """The runtime in force, or None before :func:`init`."""
    return _runtime


def runtime_info() -> Runtime:
    """The runtime in force; raises if :func:`init` was not called."""
    if _runtime is None:
        raise RuntimeError("taichi_gem.init(arch=..., precision=...) has not been called")
    return _runtime
