"""Run time against error for a reduced biaxial FE2 run (issue 6, item 1: the FE2 part).

The README's reduced biaxial scene (1 x 2 Q4 elements = 8 Gauss points, 64-disk cells at
0.3 MPa: the 0.2 MPa cell of seed 1 compressed isotropically, as ``taichi-gem example
biaxial`` makes it) to 2.4 % axial strain, with one setting changed at a time from the
defaults: load steps, macro Newton tolerance rtol, cell equilibrium tolerance tol_eq, the
cells' inner Krylov tolerance pcg_rtol, and float32 (a separate process per run: Taichi's
precision is per process). Error = the largest deviation of the deviator stress
q = sigma_axial - p from a tight float64 reference (48 steps, rtol 1e-8, tol_eq 1e-10) at
the six axial strains 0.4, 0.8, ..., 2.4 % that every run visits, over max |q| of the
reference; the volumetric strain is compared the same way. Wall time = the load steps
(cell preparation, step 0 and kernel compilation excluded: the sum of ``wall_s`` of
steps >= 1 in convergence.csv). Prints the table and the Pareto front, and writes
benchmarks/out/pareto_fe2.png and the raw histories to benchmarks/out/pareto_fe2.json.

    python benchmarks/bench_pareto_fe2.py [--quick] [--only "tol_eq 1e-05,float32 tol_eq 1e-5"]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "out"
PRESSURE = 0.3
COARSEST = 6  # every run's step count is a multiple of this


def _packing() -> str:
    from taichi_gem.cli.example import _packing_for

    return _packing_for(PRESSURE, OUT / "pareto_fe2_packings", lambda m: None, 64)


def _child(spec):
    import taichi_gem
    from taichi_gem.cli.example import biaxial_scene
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.pictures.figures import _read_csv, specimen_curves
    from taichi_gem.io.scene import parse_scene

    taichi_gem.init("cpu", spec["precision"])
    data = biaxial_scene(PRESSURE, _packing(), False, size=(1, 2, spec["steps"]))
    data.pop("probe", None)
    data["run"].update(figures=False, output_every=10_000, checkpoint_every=10_000)
    data["solver"].update(spec.get("solver", {}))
    data["cells"].update(spec.get("cells", {}))
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_scene(parse_scene(data, "pareto-fe2", Path.cwd()), tmp, progress=False)
        conv = _read_csv(Path(tmp) / "convergence.csv")
        c = specimen_curves(tmp)
        keep = conv["step"] >= 1
        out = {"status": summary.status, "message": summary.message,
               "wall": float(conv["wall_s"][keep].sum()),
               "newton": int(conv["newton_iterations"][keep].sum()),
               "bisections": int(conv["bisections"][keep].sum()),
               "eps": c["eps_axial"].tolist(), "q": c["q"].tolist(),
               "vol": c["eps_vol"].tolist()}
    print(json.dumps(out))


def _sample(r, steps):
    """q and eps_vol at the COARSEST common load steps (rows 0, k, 2k, ...)."""
    k = steps // COARSEST
    return np.asarray(r["q"])[::k], np.asarray(r["vol"])[::k]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer settings")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--only", help="comma-separated setting names to run (the reference "
                    "and the default always run)")
    ap.add_argument("--prepare", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.prepare:
        import taichi_gem

        taichi_gem.init("cpu")
        _packing()
        return 0
    if args.child:
        _child(json.loads(args.child))
        return 0
    runs = [("reference", 48, {"rtol": 1e-8}, {"tol_eq": 1e-10}, "float64"),
            ("default", 12, {}, {}, "float64")]
    for n in (6, 24):
        runs.append((f"{n} steps", n, {}, {}, "float64"))
    for rt in (1e-4,) if args.quick else (1e-3, 1e-4, 1e-8):
        runs.append((f"rtol {rt:g}", 12, {"rtol": rt}, {}, "float64"))
    for tol in (1e-5,) if args.quick else (1e-4, 1e-5, 1e-6):
        runs.append((f"tol_eq {tol:g}", 12, {}, {"tol_eq": tol}, "float64"))
    for pr in () if args.quick else (0.1, 0.6):
        runs.append((f"pcg_rtol {pr:g}", 12, {}, {"pcg_rtol": pr}, "float64"))
    runs.append(("float32 tol_eq 1e-5", 12, {}, {"tol_eq": 1e-5}, "float32"))
    runs.append(("6 steps, rtol 1e-4, tol_eq 1e-5", 6, {"rtol": 1e-4}, {"tol_eq": 1e-5},
                 "float64"))
    if args.only:
        keep = {"reference", "default", *[n.strip() for n in args.only.split(",")]}
        runs = [r for r in runs if r[0] in keep]
    # the cell (generated and compressed once, cached) before any timed run
    subprocess.run([sys.executable, __file__, "--prepare"], check=True)
    out = []
    for name, steps, solver, cells, prec in runs:
        spec = json.dumps({"steps": steps, "solver": solver, "cells": cells, "precision": prec})
        r = subprocess.run([sys.executable, __file__, "--child", spec], capture_output=True,
                           text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not line:
            print(f"{name}: child failed: {r.stderr.strip().splitlines()[-1:]}", flush=True)
            continue
        res = json.loads(line[0])
        out.append((name, steps, res))
        print(f"  ran {name}: {res['status']} {res['wall']:.1f} s", flush=True)
    OUT.mkdir(exist_ok=True)
    (OUT / "pareto_fe2.json").write_text(json.dumps(
        [{"name": n, "steps": s, **r} for n, s, r in out]))  # the raw histories
    ref = next(r for n, s, r in out if n == "reference")
    q_ref, v_ref = _sample(ref, 48)
    qs, vs = np.abs(q_ref).max(), np.abs(v_ref).max()
    rows = []
    for name, steps, r in out:
        if r["status"] != "finished":
            rows.append((name, r["wall"], np.inf, np.inf, r["newton"], r["bisections"]))
            continue
        q, v = _sample(r, steps)
        rows.append((name, r["wall"], np.abs(q - q_ref).max() / qs,
                     np.abs(v - v_ref).max() / vs, r["newton"], r["bisections"]))
    front = [a for a in rows if a[0] != "reference" and np.isfinite(a[2]) and not any(
        b[1] < a[1] and b[2] < a[2] for b in rows if b[0] != "reference")]
    print(f"\nreduced biaxial FE2 (1 x 2 Q4, 8 cells of 64 disks, {PRESSURE} MPa) to 2.4 %; "
          f"peak q of the reference {q_ref.max():.4f} MPa")
    print(f"{'setting':34s} {'wall s':>8s} {'q error':>10s} {'vol error':>10s} "
          f"{'newton':>7s} {'bisect':>7s} {'front':>6s}")
    for a in rows:
        print(f"{a[0]:34s} {a[1]:8.1f} {a[2]:10.2e} {a[3]:10.2e} {a[4]:7d} {a[5]:7d} "
              f"{'*' if a in front else '':>6s}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return 0
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for a in rows:
        if a[0] == "reference" or not np.isfinite(a[2]):
            continue
        ax.loglog(a[1], max(a[2], 1e-9), "o", color="C3" if a in front else "C0")
        ax.annotate(a[0], (a[1], max(a[2], 1e-9)), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.axhline(1e-2, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("wall time of the load steps, s")
    ax.set_ylabel("max |q - q_ref| / max |q_ref|")
    ax.set_title("reduced biaxial FE2: run time against error (red: Pareto front)")
    OUT.mkdir(exist_ok=True)
    fig.tight_layout()
    fig.savefig(OUT / "pareto_fe2.png", dpi=120)
    print(f"wrote {OUT / 'pareto_fe2.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
