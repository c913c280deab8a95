"""One strain increment on batches of the 200-disk cell: batch (Taichi, PCG/BiCGSTAB)
against a loop over cells with scipy.sparse direct solves of the same Newton steps.

Prints a table: cells, wall time of the increment, cells/s, contact updates/s,
microseconds per disk per equilibrium solve, Newton and Krylov iterations, and the
baseline's time and the speed-up (ratio measured in the same run).

    python benchmarks/bench_cell.py [--cells 1 8 64 512] [--tol 1e-8] [--arch cpu]
"""

import argparse
import platform
import time

import numpy as np
from taichi_gem.cell import contacts
from taichi_gem.cell import solver as cell_solver


def baseline_increment(cells, dE):
    """Equilibrate each one-cell batch in a Python loop: Newton with spsolve of K_T."""
    import scipy.sparse.linalg as spla

    from taichi_gem.cell import solver

    from taichi_gem.cell import contacts
    from taichi_gem.cell.assemble import cell_kt

    newton = 0
    one = np.ones(1, bool)
    for b in cells:
        st = b.settings
        contacts.set_step(b, dE, one)
        for it in range(st.max_newton):
            contacts.update_contacts(b, one)
            rmax, fs, _ = contacts.residual_stats(b, one)
            if rmax[0] <= st.tol_eq * fs[0] + b.force_noise[0]:
                break
            contacts.prepare_operators(b, one)
            K = cell_kt(b, 0)
            x = spla.spsolve(K.tocsc(), b.res.to_numpy().astype(np.float64).ravel())
            x = x.reshape(-1, 3)
            x[:, :2] -= x[:, :2].mean(axis=0)
            b.du.from_numpy(b.du.to_numpy() + x)
            newton += 1
        else:
            raise RuntimeError("baseline cell did not converge")
        contacts.compute_stress(b, one)
    return newton


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 8, 64, 512])
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--strain", type=float, default=1e-4, help="axial compression increment")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--fast-math", action="store_true",
                    help="Taichi fast_math on (the cells run without it: see backend.init)")
    ap.add_argument("--baseline-max", type=int, default=512,
                    help="largest batch also run through the baseline loop")
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings

    rt = taichi_gem.init(arch=args.arch, fast_math=args.fast_math)
    p = read_packing(default_packing_path())
    st = SolverSettings(tol_eq=args.tol)
    dE = np.array([[0.0, 0.0], [0.0, -args.strain]])
    print(f"# bench_cell: {p.n}-disk cell, dE22 = {-args.strain:g}, tol_eq = {args.tol:g}, "
          f"arch = {rt.resolved_arch}, {platform.processor() or platform.machine()}")
    print("| cells | batch s | cells/s | contact updates/s | us/disk/solve | Newton | Krylov "
          "| baseline s | speed-up |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    # warm-up: compile every kernel once
    w = CellBatch([p], ContactParams(), st)
    cell_solver.solve_step(w, np.zeros((2, 2)))
    w.commit()
    cell_solver.solve_step(w, dE)
    for nc in args.cells:
        b = CellBatch([p] * nc, ContactParams(), st)
        rep0 = cell_solver.solve_step(b, np.zeros((2, 2)))
        assert rep0.all_converged
        b.commit()
        t = time.perf_counter()
        rep = cell_solver.solve_step(b, dE)
        tb = time.perf_counter() - t
        assert rep.all_converged, rep
        contacts = int(b.contact_counts()[:, 0].sum())
        newton = int(rep.iterations.max())
        updates = contacts * (newton + 1)
        S_batch = b.stress_voigt()
        base = ""
        ratio = ""
        if nc <= args.baseline_max:
            cells = []
            for _ in range(nc):
                one = CellBatch([p], ContactParams(), st)
                cell_solver.solve_step(one, np.zeros((2, 2)))
                one.commit()
                cells.append(one)
            t = time.perf_counter()
            baseline_increment(cells, dE)
            tl = time.perf_counter() - t
            S_base = np.concatenate([c.stress_voigt() for c in cells])
            err = np.abs(S_base - S_batch).max() / np.abs(S_batch).max()
            assert err < 1e-6, f"baseline and batch disagree: {err:.2e}"
            base = f"{tl:.3f}"
            ratio = f"{tl / tb:.2f}"
        print(f"| {nc} | {tb:.3f} | {nc / tb:.1f} | {updates / tb:.3g} | "
              f"{tb / (nc * p.n) * 1e6:.1f} | {newton} | {int(rep.krylov_iterations.max())} | "
              f"{base} | {ratio} |", flush=True)


if __name__ == "__main__":
    main()
