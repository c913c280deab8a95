"""Adaptive Krylov tolerance (``SolverSettings.forcing``) on and off, side by side.

Random strain increments of the shipped 200-disk cell (0.2 MPa): each cell of a batch gets
its own increment, of norm --size in a random direction (compression, extension, shear
mixed), from the equilibrated state, one batch per round. For each forcing value: cells
that failed, wall time, outer (Newton) and Krylov iterations summed over the cells, and the
largest stress difference to forcing = 0 among the cells both converged (MPa).

    python benchmarks/bench_forcing.py [--cells 8] [--rounds 4] [--size 5e-4]
        [--forcing 0 0.3 0.5 0.9] [--arch cpu]
"""

import argparse
import platform
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--size", type=float, nargs="+", default=[1e-4, 5e-4])
    ap.add_argument("--forcing", type=float, nargs="+", default=[0.0, 0.3, 0.5, 0.9])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args(argv)

    import taichi_gem
    from taichi_gem.batch import CellBatch
    from taichi_gem.generate import default_packing_path
    from taichi_gem.packing import read_packing
    from taichi_gem.params import ContactParams, SolverSettings
    from taichi_gem.solver import voigt_to_tensor

    rt = taichi_gem.init(arch=args.arch)
    p = read_packing(default_packing_path())
    rng = np.random.default_rng(args.seed)
    print(f"# bench_forcing: {p.n}-disk cell, {args.cells} cells x {args.rounds} rounds per "
          f"size, arch = {rt.resolved_arch}, {platform.processor() or platform.machine()}")
    print("| size | forcing | failed | wall s | outer its | Krylov its | max dS vs 0 (MPa) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    warm = CellBatch([p], ContactParams(), SolverSettings())
    warm.solve(np.zeros((2, 2)))
    for size in args.size:
        incs = []
        for _ in range(args.rounds):
            d = rng.normal(size=(args.cells, 3))
            d[:, 2] *= np.sqrt(2.0)  # engineering shear: tensor norm sqrt(E11^2+E22^2+2E12^2)
            norm = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + 0.5 * d[:, 2] ** 2)
            incs.append(voigt_to_tensor(size * d / norm[:, None]))
        ref = None
        for f in args.forcing:
            st = SolverSettings(forcing=f)
            fails = outer = kry = 0
            wall, stress, ok = 0.0, [], []
            for dE in incs:
                b = CellBatch([p] * args.cells, ContactParams(), st)
                assert b.solve(np.zeros((2, 2))).all_converged
                b.commit()
                t = time.perf_counter()
                rep = b.solve(dE)
                wall += time.perf_counter() - t
                fails += int((~rep.converged).sum())
                outer += int(rep.iterations.sum())
                kry += int(rep.krylov_iterations.sum())
                stress.append(b.stress_voigt())
                ok.append(rep.converged.copy())
            stress, ok = np.concatenate(stress), np.concatenate(ok)
            if ref is None:
                ref = (stress, ok)
            both = ok & ref[1]
            ds = float(np.abs(stress[both] - ref[0][both]).max()) if both.any() else float("nan")
            print(f"| {size:g} | {f:g} | {fails} | {wall:.2f} | {outer} | {kry} | {ds:.2e} |",
                  flush=True)


if __name__ == "__main__":
    main()
