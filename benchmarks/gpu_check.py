"""The one prepared GPU check (issue 6, item 6): is the batch right on the accelerator, and
how fast is it, against the CPU backend of the same machine?

For each backend (the accelerator given by --arch, then cpu) in its own process (Taichi's
backend is fixed per process), one compressive increment of 1e-4 on batches of the
shipped 200-disk cell and a three-step bonded-hexagon path with its tangent. Prints one
table: backend, cells, wall time of the increment (after a warm-up solve that compiles
the kernels), us per disk per solve, Newton iterations; then the largest relative
difference of the accelerator's stresses and tangent from the CPU's (float64 on both;
the iterations take other rounding paths, so agreement is to the equilibrium tolerance,
not bitwise). Exit status 1 if they differ by more than 1e-6 or a solve fails.

    python benchmarks/gpu_check.py [--arch cuda] [--cells 1 64 512 4096]

Designed to finish in under five minutes on one GPU (most of it is kernel compilation).
"""

import argparse
import json
import platform
import subprocess
import sys
import time

import numpy as np
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent


def child(arch, cells):
    """Run in the child process: time and record one backend; prints one JSON line."""
    import taichi_gem
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import hexagonal_packing, read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings

    rt = taichi_gem.init(arch=arch, precision="float64")
    pk = read_packing(default_packing_path())
    law = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    dE = np.array([[0.0, 0.0], [0.0, -1e-4]])
    rows, stress = [], {}
    for n in cells:
        b = CellBatch([pk] * n, law, SolverSettings(tol_eq=1e-8))
        rep = cell_solver.solve_step(b, np.zeros((2, 2)))  # warm-up: compiles, equilibrates
        ok = bool(rep.all_converged)
        b.commit()
        t0 = time.perf_counter()
        rep = cell_solver.solve_step(b, dE)
        wall = time.perf_counter() - t0
        ok = ok and bool(rep.all_converged)
        rows.append({"cells": n, "wall_s": wall, "us_per_disk": 1e6 * wall / (n * pk.n),
                     "newton": int(np.max(rep.iterations)), "ok": ok})
        stress[n] = b.stress()[0].tolist()
    hb = CellBatch([hexagonal_packing(6, 6, 0.5)] * 4,
                   ContactParams(kn=50.0, kt=35.0, phi_deg=25.0, cn=1.0, ct=1.0),
                   SolverSettings(tol_eq=1e-10))
    hb.bond_initial_contacts()
    for _ in range(3):
        assert cell_solver.solve_step(hb, np.array([[2e-4, 1e-4], [1e-4, -1e-4]])).all_converged
        hb.commit()
    print(json.dumps({"arch": rt.resolved_arch, "rows": rows, "stress": stress,
                      "hex_stress": hb.stress()[0].tolist(), "tangent": consistent_tangent(hb)[0].tolist()}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", help="accelerator backend (default cuda)")
    ap.add_argument("--cells", type=int, nargs="+", default=[1, 64, 512, 4096])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.cells)
        return 0
    res = {}
    for arch in (args.arch, "cpu"):
        cells = args.cells if arch != "cpu" else [c for c in args.cells if c <= 512]
        r = subprocess.run([sys.executable, __file__, "--child", arch, "--cells",
                            *map(str, cells)], capture_output=True, text=True)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines:
            print(f"{arch}: failed (exit {r.returncode}): {r.stderr.strip()[-600:]}")
            return 1
        res[arch] = json.loads(lines[-1])
    print(f"machine: {platform.processor() or platform.machine()}, {platform.node()}")
    print(f"{'backend':>10} {'cells':>6} {'wall s':>9} {'us/disk':>9} {'newton':>7} ok")
    for arch in (args.arch, "cpu"):
        for row in res[arch]["rows"]:
            print(f"{res[arch]['arch']:>10} {row['cells']:>6} {row['wall_s']:9.4f} "
                  f"{row['us_per_disk']:9.3f} {row['newton']:7d} {row['ok']}")
    a, c = res[args.arch], res["cpu"]
    diffs = []
    for n, S in c["stress"].items():
        Sa = np.array(a["stress"][n])
        diffs.append(np.abs(Sa - np.array(S)).max() / np.abs(np.array(S)).max())
    for key in ("hex_stress", "tangent"):
        x, y = np.array(a[key]), np.array(c[key])
        diffs.append(np.abs(x - y).max() / np.abs(y).max())
    worst = max(diffs)
    ok = worst <= 1e-6 and all(r["ok"] for arch in res for r in res[arch]["rows"])
    print(f"largest relative difference {args.arch} vs cpu: {worst:.2e} "
          f"({'OK' if ok else 'FAIL'}, bound 1e-6)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
