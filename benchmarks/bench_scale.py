"""Scaling of the cell batch (issue 6, item 2): cost per cell-step against the batch size
and against the disks per cell, with the Krylov iterations that explain it.

One compressive increment of 1e-4 (E_V) from equilibrium, best of --repeat:
* batch sizes --cells of the shipped 200-disk cell;
* cells of --disks disks (generated from seed 1 at 0.2 MPa; 200 is the shipped one),
  --batch copies each.
Prints wall time, ms per cell-step, us per disk per solve, Newton iterations (max over
cells) and Krylov iterations per Newton iteration.

    python benchmarks/bench_scale.py [--cells 1 8 64 512 2048] [--disks 50 200 800 1600]
    python benchmarks/bench_scale.py --bicg-forms --cells 1 8 64 512 2048

``--bicg-forms``: the two forms of the cells' iterative loops (backend.CELL_LOOPS: False,
"disks", batch-wide launches per iteration; True, "cells", each cell's whole BiCGSTAB
solve and each chunk of FIRE steps in one thread) side by side, alternating
in one process, on the increment and on the tangent that follows it (best of --repeat).
"""

import argparse
import platform
import time

import numpy as np


def _one(pk, n, repeat):
    from taichi_gem.batch import CellBatch
    from taichi_gem.params import ContactParams, SolverSettings

    b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                  SolverSettings(tol_eq=1e-8))
    assert b.solve(np.zeros((2, 2))).all_converged
    b.commit()
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])
    best, rep = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        rep = b.solve(dE)
        best = min(best, time.perf_counter() - t0)
        b.revert()
    its = int(np.max(rep.iterations))
    kry = float(np.max(rep.krylov_iterations)) / max(its, 1)
    return best, its, kry, bool(rep.all_converged)


def _forms(pk, n, repeat):
    """Best increment and tangent times of both BiCGSTAB forms, alternating."""
    from taichi_gem import backend
    from taichi_gem.batch import CellBatch
    from taichi_gem.params import ContactParams, SolverSettings

    b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                  SolverSettings(tol_eq=1e-8))
    assert b.solve(np.zeros((2, 2))).all_converged
    b.commit()
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])
    best = {f: [np.inf, np.inf] for f in ("disks", "cells")}
    stress = {}
    for _ in range(repeat):
        for form in best:
            backend.CELL_LOOPS = form == "cells"
            t0 = time.perf_counter()
            assert b.solve(dE).all_converged
            t1 = time.perf_counter()
            C = b.tangent()
            t2 = time.perf_counter()
            best[form] = [min(best[form][0], t1 - t0), min(best[form][1], t2 - t1)]
            stress[form] = (b.stress_voigt().copy(), C.copy())
            b.revert()
    backend.CELL_LOOPS = None
    same = all(np.array_equal(a, c) for a, c in zip(stress["disks"], stress["cells"]))
    return best, same


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 8, 64, 512, 2048])
    ap.add_argument("--disks", type=int, nargs="+", default=[50, 200, 800, 1600])
    ap.add_argument("--batch", type=int, default=8, help="copies per cell size")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--bicg-forms", action="store_true",
                    help="compare the two BiCGSTAB forms instead (see the docstring)")
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem import generate
    from taichi_gem.packing import read_packing

    taichi_gem.init(arch=args.arch, precision="float64")
    pk200 = read_packing(generate.default_packing_path())
    print(f"machine: {platform.processor() or platform.machine()}, {platform.node()}; "
          f"best of {args.repeat}")
    if args.bicg_forms:
        print(f"{'cells':>6} {'solve disks':>12} {'solve cells':>12} {'ratio':>6} "
              f"{'tangent disks':>14} {'tangent cells':>14} {'ratio':>6} same bits")
        for n in args.cells:
            best, same = _forms(pk200, n, args.repeat)
            (sd, td), (sc, tc) = best["disks"], best["cells"]
            print(f"{n:>6} {sd:12.4f} {sc:12.4f} {sd / sc:6.2f} {td:14.4f} {tc:14.4f} "
                  f"{td / tc:6.2f} {same}")
        return
    print(f"{'cells':>6} {'disks':>6} {'wall s':>9} {'ms/cell':>9} {'us/disk':>9} "
          f"{'newton':>7} {'krylov/newton':>14} ok")
    for n in args.cells:
        t, its, kry, ok = _one(pk200, n, args.repeat)
        print(f"{n:>6} {200:>6} {t:9.4f} {1e3 * t / n:9.3f} {1e6 * t / (n * 200):9.3f} "
              f"{its:7d} {kry:14.1f} {ok}")
    print()
    for d in args.disks:
        pk = pk200 if d == 200 else (read_packing(generate.reference_packing_path())
                                     if d == 1600 else generate.generate(d, 0.2, 50.0, seed=1,
                                                                         progress=False)[0])
        t, its, kry, ok = _one(pk, args.batch, args.repeat)
        print(f"{args.batch:>6} {pk.n:>6} {t:9.4f} {1e3 * t / args.batch:9.3f} "
              f"{1e6 * t / (args.batch * pk.n):9.3f} {its:7d} {kry:14.1f} {ok}")


if __name__ == "__main__":
    main()
