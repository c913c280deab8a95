"""The paper-size biaxial scene (512 Gauss points x 200-disk cells) as shipped: wall time of
its first load steps and the distribution of the cells' work per trial.

Runs ``taichi-gem run`` on ``examples/biaxial.toml`` (or ``--scene``) with ``--stop-after
--steps`` and prints, per load step, the wall time and the trials; then, over all trials,
the median, 95th percentile and maximum over the cells of the Newton iterations and of the
matrix-vector products (two per BiCGSTAB iteration) of each trial's equilibrium solve, and
the time split between equilibrium solves and tangents. It only reads what every version
of the code gives (``CellMaterial.last_report``, ``trials.csv``, ``convergence.csv``), so
the same script measures an older commit from a worktree of it:

    python benchmarks/bench_biaxial.py --steps 6 [--pressure 0.2] [--out DIR] [--json F]
                                       [--off predictor warm_tangent cycle] [--tangent-rtol R]
    PYTHONPATH=/path/to/worktree python benchmarks/bench_biaxial.py --steps 6

Not a timed test: the machines drift, so compare two commits side by side in one sitting.
"""

import argparse
import csv
import json
import platform
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import run_report  # noqa: E402  (the table of a run folder)


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _no_predictor(*args, **kwargs):
    return None


def _cold_tangent(b, op, rhs, warm, a):
    return None, np.ones(b.C)


# lever -> (modules, attribute names, value when off): today's layout first, then that of
# older commits (a worktree run with PYTHONPATH), so one script measures both
LEVERS = {
    "predictor": (("taichi_gem.cell.solver", "taichi_gem.solver"), ("predictor_of",),
                  _no_predictor),
    "warm_tangent": (("taichi_gem.cell.tangent", "taichi_gem.solver"),
                     ("warm_start", "_warm_start"), _cold_tangent),
    "cycle": (("taichi_gem.cell.solver", "taichi_gem.solver"), ("CYCLE_ESCAPES",), 10**9),
    "lazy_tangent": (("taichi_gem.macro.newton",), ("LAZY_TANGENTS",), False),
}


def _module(*names):
    """The first of ``names`` that imports (the layouts of today and of older commits)."""
    import importlib

    for name in names:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError:
            continue
    raise ModuleNotFoundError(names[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=None, help="scene file (default: the shipped biaxial)")
    ap.add_argument("--steps", type=int, default=6, help="load steps to run (of the scene's)")
    ap.add_argument("--pressure", type=float, default=None,
                    help="confining pressure, MPa (default: the scene's; another one needs "
                         "a packing prepared at it, see taichi-gem example biaxial)")
    ap.add_argument("--packing", default=None, help="packing CSV instead of the scene's")
    ap.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    ap.add_argument("--off", nargs="*", default=[], choices=sorted(LEVERS),
                    help="switch these cell-solver levers off (measure each on and off)")
    ap.add_argument("--tangent-rtol", type=float, default=None,
                    help="[cells] tangent_rtol instead of the scene's")
    args = ap.parse_args(argv)

    import taichi_gem

    fe2 = _module("taichi_gem.coupling.fe2", "taichi_gem.fe2")
    taichi_gem.init(arch="cpu", precision="float64")
    run_scene = _module("taichi_gem.coupling.run", "taichi_gem.cli.run", "taichi_gem.cmd_run").run_scene
    parse_scene = _module("taichi_gem.io.scene", "taichi_gem.scene").parse_scene

    here = Path(taichi_gem.__file__).resolve().parent
    scene_file = Path(args.scene) if args.scene else here / "data" / "scenes" / "biaxial.toml"
    data = tomllib.loads(scene_file.read_text())
    if args.pressure is not None:
        for ld in data.get("pressure", []):
            ld["p_MPa"] = float(args.pressure)
    if args.packing is not None:
        data["cells"]["packing"] = str(Path(args.packing).resolve())
    data["run"].pop("render_steps", None)  # no pictures
    if args.tangent_rtol is not None:
        data["cells"]["tangent_rtol"] = args.tangent_rtol
    for name in args.off:
        mods, attrs, value = LEVERS[name]
        mod = _module(*mods)
        setattr(mod, next(a for a in attrs if hasattr(mod, a)), value)
    scene = parse_scene(data, str(scene_file), scene_file.parent)

    trials = []  # per trial: (iterations (C,), krylov (C,)) of the equilibrium solve
    solve = "trial_stress" if hasattr(fe2.CellMaterial, "trial_stress") else "_trial"
    orig = getattr(fe2.CellMaterial, solve)

    def recording(self, E_step):
        try:
            return orig(self, E_step)
        finally:
            rep = self.last_report
            if rep is not None:
                trials.append((np.asarray(rep.iterations).copy(),
                               np.asarray(rep.krylov_iterations).copy()))

    setattr(fe2.CellMaterial, solve, recording)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_biaxial_"))
    t0 = time.perf_counter()
    summary = run_scene(scene, out, stop_after=args.steps, progress=False)
    wall = time.perf_counter() - t0
    setattr(fe2.CellMaterial, solve, orig)

    conv = list(csv.DictReader((out / "convergence.csv").open()))
    run = json.loads((out / "run.json").read_text())
    print(f"# bench_biaxial: {scene_file.name}, {run['n_gp']} Gauss points, "
          f"{run['n_disks']} disks; {args.steps} load steps; {summary.status}; "
          f"off: {', '.join(args.off) or 'none'}; loose cell solves "
          f"{run.get('loose_cell_solves')}")
    print(f"# {_cpu()}, {platform.python_version()}, taichi_gem from {here}")
    run_report.main([str(out)])  # the per-step table and the per-trial distributions
    per_step = [dict(step=int(r["step"]), wall_s=float(r["wall_s"])) for r in conv]
    it = np.concatenate([t[0] for t in trials]) if trials else np.zeros(0)
    mv = 2 * np.concatenate([t[1] for t in trials]) if trials else np.zeros(0)
    # per trial, the slowest cell sets the batch's wall time
    it_max = np.array([t[0].max(initial=0) for t in trials])
    mv_max = np.array([2 * t[1].max(initial=0) for t in trials])

    def dist(a):
        return (float(np.median(a)), float(np.percentile(a, 95)), float(a.max()))

    stats = {"cell_iterations": dist(it), "cell_matvecs": dist(mv),
             "trial_max_iterations": dist(it_max), "trial_max_matvecs": dist(mv_max)}
    steps_s = sum(s["wall_s"] for s in per_step if s["step"] > 0)
    print(f"\nwall {wall:.1f} s end to end (steps 1-{args.steps}: {steps_s:.1f} s; step 0 "
          f"{per_step[0]['wall_s']:.1f} s); {len(trials)} trials")
    print("| per cell and trial (pooled) | median | 95th pct | max |")
    print("|---|---|---|---|")
    for k, (a, b, c) in stats.items():
        print(f"| {k.replace('_', ' ')} | {a:.0f} | {b:.0f} | {c:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"wall_s": wall, "steps_s": steps_s, "per_step": per_step, "stats": stats,
             "cpu": _cpu(), "trials": len(trials), "status": summary.status}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
