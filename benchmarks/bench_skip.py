"""Skipping what a scene does not need (issue 6, item 3), each measured on and off in one run.

Batches of the shipped 200-disk cell (kn 50, kt 35, phi 25), one compressive increment
of 1e-4 from the equilibrated state, best of --repeat runs:

* bond logic compiled out (the default for a scene without cohesion) against compiled in
  (``CellBatch(bonds=True)`` on the same non-cohesive cells): same stresses, time ratio;
* converged-cell masking: 64 cells of which only one is loaded (the other 63 get a zero
  increment and leave the iteration at once) against 64 loaded cells, and against the
  one cell alone — with masking the mostly-idle batch costs about what the single cell
  costs, not what 64 cost;
* tangent only when asked: the three condensation solves of the consistent tangent,
  against the equilibrium solve of the same step (what the FE2 driver saves when a macro
  iteration needs no new tangent);
* compact sub-step solves: the one loaded cell of the masking case, set to four
  sub-steps, solved in a compact batch of its own (``settings.compact_fraction``) against
  inside the big batch (compact_fraction = 0): the same bits, time ratio;
* the elastic shortcut: a bonded hexagonal cell (no contact changes status) takes its step
  in one Newton iteration by construction of the iteration (it is linear), which is what
  the issue asks a shortcut to do; the number is printed.

    python benchmarks/bench_skip.py [--cells 64] [--repeat 3]
"""

import argparse
import platform
import time

import numpy as np
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent


def _time(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import hexagonal_packing, read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings

    taichi_gem.init(arch=args.arch, precision="float64")
    pk = read_packing(default_packing_path())
    law = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    st = SolverSettings(tol_eq=1e-8)
    C = args.cells
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])

    def ready(n, **kw):
        b = CellBatch([pk] * n, law, st, **kw)
        assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
        b.commit()
        return b

    def step(b, strain):
        def go():
            rep = cell_solver.solve_step(b, strain)
            S = b.stress().copy()
            b.revert()
            return rep, S
        return go

    rows = []
    b_off, b_on = ready(C), ready(C, bonds=True)
    t_off, (r_off, S_off) = _time(step(b_off, dE), args.repeat)
    t_on, (r_on, S_on) = _time(step(b_on, dE), args.repeat)
    same = float(np.abs(S_on - S_off).max())
    rows.append(("bond logic", f"{C} cells, compiled out", t_off, f"compiled in {t_on:.3f} s",
                 t_on / t_off, f"max |dS| {same:.1e} MPa"))

    one = np.zeros((C, 2, 2))
    one[0] = dE
    t_mask, (r_mask, _) = _time(step(b_off, one), args.repeat)
    t_all, _ = _time(step(b_off, np.broadcast_to(dE, (C, 2, 2)).copy()), args.repeat)
    b1 = ready(1)
    t_1, _ = _time(step(b1, dE), args.repeat)
    rows.append(("masking", f"{C} cells, 1 loaded", t_mask, f"{C} loaded {t_all:.3f} s, "
                 f"1 alone {t_1:.3f} s", t_all / t_mask, f"idle cells' iterations "
                 f"{int(np.asarray(r_mask.iterations)[1:].max())}"))

    def solve_and_tangent():
        cell_solver.solve_step(b_off, dE)
        t0 = time.perf_counter()
        consistent_tangent(b_off)
        tt = time.perf_counter() - t0
        b_off.revert()
        return tt
    _, t_tan = _time(solve_and_tangent, 1)
    t_tan = min(t_tan, *[solve_and_tangent() for _ in range(args.repeat - 1)])
    rows.append(("tangent", f"{C} cells, solve only", t_off, f"tangent {t_tan:.3f} s",
                 t_tan / t_off, "3 condensation solves"))

    from dataclasses import replace

    def substepped(frac):
        def go():
            b_off.settings = replace(st, compact_fraction=frac)
            b_off.cell_path[0] = [0.25, 0.5, 0.75, 1.0]
            rep = cell_solver.solve_step(b_off, one)
            S = b_off.stress().copy()
            b_off.revert()
            b_off.settings = st
            return rep, S
        return go
    t_cmp, (r_cmp, S_cmp) = _time(substepped(0.25), args.repeat)
    t_big, (r_big, S_big) = _time(substepped(0.0), args.repeat)
    assert r_cmp.substeps[0] == 4 and np.array_equal(S_cmp, S_big)
    rows.append(("compact", f"{C} cells, 1 in 4 sub-steps", t_cmp, f"in the big batch {t_big:.3f} s",
                 t_big / t_cmp, "same bits"))

    hb = CellBatch([hexagonal_packing(10, 10, 0.5)] * C,
                   ContactParams(kn=50.0, kt=35.0, phi_deg=25.0, cn=1.0, ct=1.0), st)
    hb.bond_initial_contacts()
    t_el, (r_el, _) = _time(step(hb, np.array([[1e-4, 5e-5], [5e-5, -1e-4]])), args.repeat)
    rows.append(("elastic step", f"{C} bonded hexagons", t_el, "", float("nan"),
                 f"Newton iterations {int(np.max(r_el.iterations))}"))

    print(f"machine: {platform.processor() or platform.machine()}, "
          f"{platform.node()}; best of {args.repeat}")
    print(f"{'skip':<14} {'case':<26} {'time s':>8}  {'other side':<36} {'ratio':>6}  note")
    for name, case, t, other, ratio, note in rows:
        print(f"{name:<14} {case:<26} {t:8.3f}  {other:<36} {ratio:6.2f}  {note}")


if __name__ == "__main__":
    main()
