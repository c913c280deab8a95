"""Scaling of the cell batch (issue 6, item 2): cost per cell-step against the batch size
and against the disks per cell, with the Krylov iterations that explain it.

One compressive increment of 1e-4 (E_V) from equilibrium, best of --repeat:
* batch sizes --cells of the shipped 200-disk cell;
* cells of --disks disks (generated from seed 1 at 0.2 MPa; 200 is the shipped one),
  --batch copies each.
Prints wall time, ms per cell-step, us per disk per solve, Newton iterations (max over
cells) and Krylov iterations per Newton iteration.

    python benchmarks/bench_scale.py [--cells 1 8 64 512 2048] [--disks 50 200 800 1600]
    python benchmarks/bench_scale.py --cell-loops --cells 1 8 64 512 2048

``--cell-loops``: the two forms of the cells' iterative loops (backend.CELL_LOOPS: False,
"disks", batch-wide launches per iteration; True, "cells", each cell's whole BiCGSTAB
solve and each chunk of FIRE steps in one thread) side by side, alternating in one
process: the increment, the tangent that follows it, and --fire FIRE steps of the cells
after every disk is shaken by up to 2 % of its radius (best of --repeat; each form's
results compared bit for bit).
"""

import argparse
import platform
import time

import numpy as np
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent


def _one(pk, n, repeat):
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings

    b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                  SolverSettings(tol_eq=1e-8))
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])
    best, rep = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        rep = cell_solver.solve_step(b, dE)
        best = min(best, time.perf_counter() - t0)
        b.revert()
    its = int(np.max(rep.iterations))
    kry = float(np.max(rep.krylov_iterations)) / max(its, 1)
    return best, its, kry, bool(rep.all_converged)


def _forms(pk, n, repeat, fire_steps):
    """Best increment, tangent and relaxation times of both loop forms, alternating."""
    from taichi_gem.runtime import backend
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.relax import relax

    batches = {}
    for form in ("disks", "cells"):  # one each: a solve's list rebuilds outlive its revert
        backend.CELL_LOOPS = form == "cells"
        batches[form] = b = CellBatch([pk] * n, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                                      SolverSettings(tol_eq=1e-8))
        assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
        b.commit()
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])
    r = b.r.to_numpy()
    shake = 0.02 * r[:, None] * np.random.default_rng(4).uniform(-1, 1, (b.n, 3))
    best = {f: [np.inf] * 3 for f in ("disks", "cells")}
    out = {}
    for _ in range(repeat):
        for form, b in batches.items():
            backend.CELL_LOOPS = form == "cells"
            t0 = time.perf_counter()
            assert cell_solver.solve_step(b, dE).all_converged
            t1 = time.perf_counter()
            C = consistent_tangent(b)
            t2 = time.perf_counter()
            got = [b.stress_voigt().copy(), C.copy()]
            b.revert()
            b.du.from_numpy(shake)
            t3 = time.perf_counter()
            relax(b, np.ones(n, bool), 1e-12, fire_steps)
            t4 = time.perf_counter()
            got.append(b.du.to_numpy().copy())
            b.revert()
            best[form] = [min(a, t) for a, t in zip(best[form], (t1 - t0, t2 - t1, t4 - t3))]
            out.setdefault(form, got)  # the first round: the same state in both batches
    backend.CELL_LOOPS = None
    same = all(np.array_equal(a, c) for a, c in zip(out["disks"], out["cells"]))
    return best, same


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 8, 64, 512, 2048])
    ap.add_argument("--disks", type=int, nargs="+", default=[50, 200, 800, 1600])
    ap.add_argument("--batch", type=int, default=8, help="copies per cell size")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--cell-loops", action="store_true",
                    help="compare the two forms of the cells' loops instead (see the docstring)")
    ap.add_argument("--fire", type=int, default=200, help="FIRE steps for --cell-loops")
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import read_packing

    taichi_gem.init(arch=args.arch, precision="float64")
    pk200 = read_packing(generate.default_packing_path())
    print(f"machine: {platform.processor() or platform.machine()}, {platform.node()}; "
          f"best of {args.repeat}")
    if args.cell_loops:
        print(f"{'cells':>6} {'solve disks':>12} {'solve cells':>12} {'ratio':>6} "
              f"{'tangent disks':>14} {'tangent cells':>14} {'ratio':>6} "
              f"{'FIRE disks':>11} {'FIRE cells':>11} {'ratio':>6} same bits")
        for n in args.cells:
            best, same = _forms(pk200, n, args.repeat, args.fire)
            row = "".join(f" {d:12.4f} {c:12.4f} {d / c:6.2f}"
                          for d, c in zip(best["disks"], best["cells"]))
            print(f"{n:>6}{row} {same}")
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
