"""Cached kernel launches against Taichi's own launch path (taichi_gem/runtime/launch.py).

Both modes (backend.FAST_LAUNCH True / False) side by side in one process, alternating,
each on its own batch of the same cells, best of --repeat; every row's stresses (and
tangent) compared bit for bit between the modes:

* one compressive increment of 1e-4 from equilibrium on --cells copies of the shipped
  200-disk cell (the launch-bound small batches up to the compute-bound 512);
* the tangent after it;
* a hard step (shear + compression of --hard, in sub-steps of up to 1/8: Newton, FIRE
  relaxations and the sub-step commits of a collapsing cell, as in the band of the
  full biaxial run) on --hard-cells cells.

    python benchmarks/bench_launch.py [--cells 1 8 64 512] [--repeat 3]
"""

import argparse
import platform
import time

import numpy as np
from taichi_gem.cell import solver as cell_solver


def _batch(pk, n, settings):
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams

    b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0), settings)
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    return b


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _case(pk, n, dE, settings, repeat, tangent):
    """Best wall times per mode of solve (and tangent), and whether the bits agree."""
    from taichi_gem.runtime import backend

    batches = {}
    for fast in (True, False):
        backend.FAST_LAUNCH = fast
        batches[fast] = _batch(pk, n, settings)
    best = {(f, w): np.inf for f in (True, False) for w in ("solve", "tangent")}
    res = {}
    for _ in range(repeat):
        for fast in (True, False):
            backend.FAST_LAUNCH = fast
            b = batches[fast]
            t, rep = _timed(lambda: cell_solver.solve_step(b, dE))
            best[fast, "solve"] = min(best[fast, "solve"], t)
            out = [b.stress_voigt(), rep.iterations]
            if tangent:
                t, C = _timed(b.tangent)
                best[fast, "tangent"] = min(best[fast, "tangent"], t)
                out.append(C)
            res[fast] = (out, bool(rep.all_converged))
            b.revert()
    backend.FAST_LAUNCH = None
    same = all(np.array_equal(a, c) for a, c in zip(res[True][0], res[False][0]))
    return best, same, res[True][1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 8, 64, 512])
    ap.add_argument("--hard-cells", type=int, default=4)
    ap.add_argument("--hard", type=float, default=1.5e-3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import taichi_gem
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import SolverSettings

    taichi_gem.init(arch="cpu", precision="float64")
    pk = read_packing(generate.default_packing_path())
    print(f"# bench_launch: {platform.processor() or platform.machine()}, best of {args.repeat}, "
          "cached launches (fast) against Taichi's path (taichi)")
    print("| case | cells | fast s | taichi s | taichi / fast | same bits | converged |")
    print("|---|---:|---:|---:|---:|---|---|")
    inc = np.array([[0.0, 0.0], [0.0, -1e-4]])
    _case(pk, 1, inc, SolverSettings(tol_eq=1e-8), 1, True)  # compile everything once
    for n in args.cells:
        best, same, ok = _case(pk, n, inc, SolverSettings(tol_eq=1e-8), args.repeat, True)
        for what in ("solve", "tangent"):
            f, t = best[True, what], best[False, what]
            print(f"| 1e-4 increment, {what} | {n} | {f:.4f} | {t:.4f} | {t / f:.2f} | {same} | {ok} |",
                  flush=True)
    hard = args.hard * np.array([[1.0, 0.8], [0.8, -2.0]])
    st = SolverSettings(max_substeps=8)
    best, same, ok = _case(pk, args.hard_cells, hard, st, args.repeat, False)
    f, t = best[True, "solve"], best[False, "solve"]
    print(f"| hard step {args.hard:g} in sub-steps | {args.hard_cells} | {f:.4f} | {t:.4f} | "
          f"{t / f:.2f} | {same} | {ok} |", flush=True)


if __name__ == "__main__":
    main()
