"""Serialized against parallel loops on the CPU backend (docs/cell_solver.md, "Serial
launches of small batches"): the threshold ``backend.SERIAL_BELOW_DISKS`` is read off
this table.

Each row runs the same work twice in one process, with the batch's loops compiled
serialized (``batch.serial = True``) and parallel, alternating, best of --repeat:
* one compressive increment of 1e-4 (E_V) from equilibrium on --cells copies of the
  shipped 200-disk cell (the bench_scale case);
* --path small steps (solve + commit) of a bonded 16-disk hexagonal cell, the 10,000-step
  drift test's cell (launch-bound: about 25 launches a step).
Both modes must give the same stress bits (checked; exit 1 if not).

    python benchmarks/bench_serial.py [--cells 1 8 64 128 256 512] [--path 300]
"""

import argparse
import platform
import sys
import time

import numpy as np
from taichi_gem.cell import solver as cell_solver


def _increment(pk, n, serial):
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings

    b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                  SolverSettings(tol_eq=1e-8))
    b.serial = serial
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])

    def run():
        rep = cell_solver.solve_step(b, dE)
        assert rep.all_converged
        S = b.stress().copy()
        b.revert()
        return S

    run()  # warm-up: compiles this mode's kernels
    return run


def _path(n_steps, serial):
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.disks import hexagonal_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings

    dE = 1e-7 * np.array([[1.0, 0.5], [0.5, -0.5]])

    def run():
        b = CellBatch([hexagonal_packing(4, 4, 0.5)],
                      ContactParams(kn=50.0, kt=35.0, phi_deg=25.0, cn=1.0, ct=1.0),
                      SolverSettings(tol_eq=1e-10))
        b.serial = serial
        b.bond_initial_contacts()
        for _ in range(n_steps):
            assert cell_solver.solve_step(b, dE).all_converged
            b.commit()
        return b.stress().copy()

    run()
    return run


def _best(fns, repeat):
    """Alternate the modes, best wall time of each; their last results."""
    best = {k: np.inf for k in fns}
    out = {}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            out[k] = f()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 8, 64, 128, 256, 512])
    ap.add_argument("--path", type=int, default=300, help="steps of the bonded-cell path")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem.packing import generate
    from taichi_gem.runtime.backend import SERIAL_BELOW_DISKS
    from taichi_gem.packing.disks import read_packing

    taichi_gem.init(arch="cpu", precision="float64")
    pk = read_packing(generate.default_packing_path())
    print(f"machine: {platform.processor() or platform.machine()}, {platform.node()}; "
          f"best of {args.repeat}, modes alternating; threshold now {SERIAL_BELOW_DISKS} disks")
    print(f"{'case':>28} {'disks':>7} {'serial s':>9} {'parallel s':>11} {'par/ser':>8} same")
    same_all = True
    cases = [(f"increment, {n} x 200 disks", n * pk.n, lambda s, n=n: _increment(pk, n, s))
             for n in args.cells]
    cases.append((f"bonded path, {args.path} steps", 16, lambda s: _path(args.path, s)))
    for name, disks, make in cases:
        best, out = _best({True: make(True), False: make(False)}, args.repeat)
        same = bool(np.array_equal(out[True], out[False]))
        same_all &= same
        print(f"{name:>28} {disks:>7} {best[True]:9.4f} {best[False]:11.4f} "
              f"{best[False] / best[True]:8.2f} {same}")
    return 0 if same_all else 1


if __name__ == "__main__":
    sys.exit(main())
