"""Cost of the FE2 coupling: the macro FEM alone, and the split of a coupled load step.

Table 1 (no Taichi): one Newton step of a LinearElastic square of n x n Q4 elements
(2 (n+1)^2 dofs): assembly of K, assembly of f_int, sparse LU factor + solve, whole
``macro.solve_step``; milliseconds, best of ``--repeat``.

Table 2: one coupled load step (biaxial block, ``--strain`` compression, confining pressure =
the cells' initial stress) with one cell per Gauss point: wall time of the step, the part
spent in the cells (equilibrium solves + tangent solves) and the rest (macro assembly,
factorisation, bookkeeping), macro Newton iterations.

    python benchmarks/bench_fe2.py [--macro 4 8 16 32 64 128] [--coupled 1x1 1x2 2x2 2x4]
                                   [--cells jammed|default] [--strain 0.01] [--arch cpu]
"""

import argparse
import platform
import time

import numpy as np


def best(fn, repeat):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return min(t)


def macro_table(sizes, repeat):
    import scipy.sparse.linalg as spla

    from taichi_gem.macro import (Dirichlet, LinearElastic, Loads, assemble_internal_force,
                       assemble_stiffness, initial_state, lame_parameters, quadrature,
                       rectangle, solve_step)

    lam, mu = lame_parameters(100.0, 0.3)
    rows = []
    for n in sizes:
        mesh = rectangle(1.0, 1.0, n, n)
        quad = quadrature(mesh)
        mat = LinearElastic(mesh.n_gp, lam, mu)
        C = np.broadcast_to(mat.C, (mesh.n_gp, 3, 3))
        S = np.ones((mesh.n_gp, 3))
        loads = Loads([Dirichlet("bottom", 0, 0.0), Dirichlet("bottom", 1, 0.0),
                       Dirichlet("top", 1, -1e-3)])
        K = assemble_stiffness(quad, C)
        free = np.setdiff1d(np.arange(mesh.n_dofs), 2 * mesh.node_sets["bottom"])
        Kff = K[free][:, free].tocsc()
        rhs = np.ones(len(free))
        state = initial_state(mesh, mat, quad)
        t_k = best(lambda: assemble_stiffness(quad, C), repeat)
        t_f = best(lambda: assemble_internal_force(quad, S), repeat)
        t_lu = best(lambda: spla.splu(Kff).solve(rhs), repeat)
        t_step = best(lambda: solve_step(mesh, mat, state, loads, quad=quad), repeat)
        rows.append((mesh.n_elements, mesh.n_dofs, t_k * 1e3, t_f * 1e3, t_lu * 1e3,
                     t_step * 1e3))
    print("\nTable 1: macro FEM, one Newton step of LinearElastic (ms, best of "
          f"{repeat})")
    print("| elements | dofs | assemble K | assemble f_int | LU factor+solve | solve_step |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} |")


def coupled_table(shapes, kind, strain):
    import sys

    from taichi_gem.macro import Dirichlet, Loads, Pressure, rectangle
    from taichi_gem.coupling.fe2 import advance, equilibrate_initial, make_cells
    from taichi_gem.cell.params import ContactParams, SolverSettings

    if kind == "default":
        from taichi_gem.packing.generate import default_packing_path
        from taichi_gem.packing.disks import read_packing

        packing = read_packing(default_packing_path())
    else:
        sys.path.insert(0, "tests")
        from cells import jammed_hex

        packing = jammed_hex(6, 6, seed=1)
    rows = []
    for nx, ny in shapes:
        mesh = rectangle(float(nx), float(ny), nx, ny)
        t0 = time.perf_counter()
        mat = make_cells(packing, mesh.n_gp, ContactParams(), SolverSettings())
        t_prep = time.perf_counter() - t0
        p0 = -float(mat.stress0[:, :2].mean())
        d = strain * ny

        def loading(f):
            return Loads([Dirichlet("bottom", 0, 0.0), Dirichlet("bottom", 1, 0.0),
                          Dirichlet("top", 0, 0.0), Dirichlet("top", 1, -f * d)],
                         [Pressure("left", p0), Pressure("right", p0)])

        state, _, _ = equilibrate_initial(mesh, mat, loading)
        c0, n0 = mat.stats.cell_s, mat.stats.trials
        t0 = time.perf_counter()
        pr = advance(mesh, mat, loading, state, 0.0, 1.0, rtol=1e-6, utol=1e-6)
        wall = time.perf_counter() - t0
        cell = mat.stats.cell_s - c0
        its = sum(r.iterations for r in pr.substeps)
        rows.append((f"{nx}x{ny}", mesh.n_gp, mat.batch.n, t_prep, wall, cell, wall - cell,
                     its, pr.bisections, mat.stats.trials - n0))
    print(f"\nTable 2: one coupled load step ({100 * strain:g} % compression), cells = {kind} "
          f"({packing.n} disks each); seconds")
    print("| mesh | cells | disks | prepare | step | in cells | macro + rest | cells share "
          "| Newton its | bisections | cell trials |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.2f} | "
              f"{r[6]:.3f} | {100 * r[5] / r[4]:.1f} % | {r[7]} | {r[8]} | {r[9]} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--macro", type=int, nargs="*", default=[4, 8, 16, 32, 64, 128])
    ap.add_argument("--coupled", nargs="*", default=["1x1", "1x2", "2x2", "2x4"])
    ap.add_argument("--cells", choices=["jammed", "default"], default="jammed")
    ap.add_argument("--strain", type=float, default=0.01, help="axial compression of the step")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args(argv)
    print(f"machine: {platform.processor() or platform.machine()}, {platform.system()} "
          f"{platform.release()}, python {platform.python_version()}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    if args.macro:
        macro_table(args.macro, args.repeat)
    if args.coupled:
        import taichi_gem

        rt = taichi_gem.init(arch=args.arch, precision="float64")
        print(f"\ntaichi arch={rt.resolved_arch} precision={rt.precision}")
        shapes = [tuple(int(v) for v in s.split("x")) for s in args.coupled]
        coupled_table(shapes, args.cells, args.strain)


if __name__ == "__main__":
    main()
