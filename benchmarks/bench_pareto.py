"""Run time against error for one cell along a strain path (issue 6, item 1: the cell part).

The shipped 200-disk cell (kn 50, kt 35, phi 25) compressed under E_V = xi diag(-1, 0) to
|xi| = 1 %, with one setting changed at a time from the defaults: equilibrium tolerance
tol_eq, number of load steps, inner Krylov tolerance pcg_rtol, and float32 (a separate
process: Taichi's precision is per process). Error = the largest deviation of the stress
path from a tight float64 reference (tol_eq 1e-10, 160 steps), taken at the ten points
|xi| = 0.1 %, 0.2 %, ..., 1 % that every run visits, over max |S11| of the reference.
Wall time = the loading (the initial equilibrium and kernel compilation excluded).
Prints the table and the Pareto front (no other run both faster and more accurate), and
writes benchmarks/out/pareto_cell.png when matplotlib is there.

``--sizes``: the cell-size axis instead. Series A sub-cells (lambda = 0.2 ... 1) cut from
the shipped 1600-disk A100 cell and re-equilibrated at 0.2 MPa (as in the qualification
study, docs/validation.md; cached in benchmarks/out/pareto_cells/, generation not timed),
each along the same path with the default settings; error = the largest deviation of the
stress path from A100's, over max |S11| of A100: the representativeness error a cell size
costs, against its run time.

    python benchmarks/bench_pareto.py [--quick] [--sizes]
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

XI_END = -0.01
DIRECTION = (1.0, 0.0, 0.0)


LAMBDAS = (0.2, 0.3, 0.4, 0.6, 0.8, 1.0)
CELLS = Path(__file__).resolve().parent / "out" / "pareto_cells"


def _cell(lam):
    """The shipped 200-disk cell (lam None), or the Series A sub-cell of A100 at lam."""
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import read_packing, write_packing

    if lam is None:
        return read_packing(generate.default_packing_path())
    ref = read_packing(generate.reference_packing_path())
    if lam >= 1.0:
        return ref
    path = CELLS / f"A{round(100 * lam):03d}.csv"
    if not path.is_file():
        (pk, report), = generate.subcell_batch(ref, [generate.SubcellSpec(lam, 1.0)],
                                               pressure=0.2, kn=50.0)
        CELLS.mkdir(parents=True, exist_ok=True)
        write_packing(path, pk, **report.as_meta())
    return read_packing(path)


def _run(steps, settings_kw, precision="float64", lam=None):
    """(wall s, (11, 3) stresses at |xi| = 0, 0.1 %, ..., 1 %, failed?)"""
    import taichi_gem
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.rve import RveError, run_rve

    taichi_gem.init("cpu", precision)
    pk = _cell(lam)
    law = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    st = SolverSettings(**settings_kw)
    run_rve(pk, law, DIRECTION, XI_END / steps, 1, st)  # compile and warm up
    t0 = time.perf_counter()
    try:
        res = run_rve(pk, law, DIRECTION, XI_END, steps, st)
    except RveError:
        return time.perf_counter() - t0, None
    wall = time.perf_counter() - t0
    rows = res.rows[:: steps // 10][:, 4:7]
    return wall, rows


def _child(spec):
    wall, rows = _run(spec["steps"], spec["settings"], spec["precision"], spec.get("lam"))
    print(json.dumps({"wall": wall, "rows": None if rows is None else rows.tolist()}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer settings")
    ap.add_argument("--sizes", action="store_true", help="the cell-size (lambda) axis")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(json.loads(args.child))
        return 0
    if args.sizes:
        return _sizes()
    runs = [("reference", 160, {"tol_eq": 1e-10}, "float64"),
            ("default", 40, {}, "float64")]
    for tol in (1e-4, 1e-6) if args.quick else (1e-3, 1e-4, 1e-5, 1e-6, 1e-7):
        runs.append((f"tol_eq {tol:g}", 40, {"tol_eq": tol}, "float64"))
    for n in (10, 20, 80) if args.quick else (10, 20, 80, 160):
        runs.append((f"{n} steps", n, {}, "float64"))
    for pr in () if args.quick else (0.1, 0.6):
        runs.append((f"pcg_rtol {pr:g}", 40, {"pcg_rtol": pr}, "float64"))
    runs.append(("float32 tol 1e-4", 40, {"tol_eq": 1e-4}, "float32"))
    runs.append(("float32 tol 1e-4, 10 steps", 10, {"tol_eq": 1e-4}, "float32"))
    out = []
    for name, steps, kw, prec in runs:
        spec = json.dumps({"steps": steps, "settings": kw, "precision": prec})
        r = subprocess.run([sys.executable, __file__, "--child", spec], capture_output=True,
                           text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not line:
            print(f"{name}: failed: {r.stderr.strip()[-300:]}")
            continue
        d = json.loads(line[-1])
        out.append((name, d["wall"], None if d["rows"] is None else np.array(d["rows"])))
    ref = out[0][2]
    scale = np.abs(ref[:, 0]).max()
    table = []
    for name, wall, rows in out:
        err = np.nan if rows is None else float(np.abs(rows - ref).max() / scale)
        table.append((name, wall, err))
    front = [n for n, w, e in table if np.isfinite(e) and not any(
        (w2 <= w and e2 < e) or (w2 < w and e2 <= e) for _, w2, e2 in table if np.isfinite(e2))]
    print(f"{'setting':<28} {'wall s':>8} {'stress error':>13}  Pareto")
    for name, wall, err in table:
        print(f"{name:<28} {wall:8.3f} {err:13.2e}  {'*' if name in front else ''}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return 0
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, wall, err in table[1:]:
        if np.isfinite(err):
            ax.loglog(wall, max(err, 1e-12), "o", color="C3" if name in front else "C0")
            ax.annotate(name, (wall, max(err, 1e-12)), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
    ax.axhline(1e-2, ls=":", color="grey", label="1 % stress error")
    ax.set(xlabel="wall time of the path (s)", ylabel="stress-path error (of max |S11|)",
           title="one 200-disk cell to 1 % (red: Pareto front)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = Path(__file__).resolve().parent / "out" / "pareto_cell.png"
    p.parent.mkdir(exist_ok=True)
    fig.savefig(p, dpi=110)
    print(f"wrote {p}")
    return 0


def _sizes():
    """The cell-size table (see the module docstring)."""
    out = {}
    for lam in LAMBDAS[::-1]:  # A100 first: the reference
        spec = json.dumps({"steps": 40, "settings": {}, "precision": "float64", "lam": lam})
        r = subprocess.run([sys.executable, __file__, "--child", spec], capture_output=True,
                           text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not line or json.loads(line[-1])["rows"] is None:
            print(f"lambda {lam}: failed: {r.stderr.strip()[-300:]}")
            continue
        d = json.loads(line[-1])
        out[lam] = (d["wall"], np.array(d["rows"]))
        print(f"  ran lambda {lam}: {d['wall']:.2f} s", flush=True)
    ref = out[1.0][1]
    scale = np.abs(ref[:, 0]).max()
    n = {lam: _cell(lam).n for lam in out}
    print(f"{'model':<8} {'disks':>6} {'wall s':>8} {'s/disk':>9} {'error vs A100':>14}")
    for lam in LAMBDAS:
        if lam in out:
            wall, rows = out[lam]
            err = float(np.abs(rows - ref).max() / scale)
            print(f"A{round(100 * lam):03d}    {n[lam]:6d} {wall:8.2f} {wall / n[lam]:9.2e} "
                  f"{err:14.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
