"""What a run folder of ``taichi-gem run`` spent, from its ``convergence.csv`` and
``trials.csv``: per load step the wall time, trials, sub-steps and macro Newton iterations,
and over all trials the distribution (median, 95th percentile, maximum over the trials) of
the cells' work per trial: the slowest cell's Newton iterations (it sets the batch's wall
time) and, where the log has them, the median and 95th-percentile cell's iterations and
matrix-vector products, and the tangent's share of the trial time.

    python benchmarks/run_report.py RUN_DIR [--steps A-B]

Works on logs of older versions too (columns they lack are left out).
"""

import argparse
import csv
import sys
from pathlib import Path

import numpy as np


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _num(rows, key) -> np.ndarray:
    return np.array([float(r[key]) for r in rows if r.get(key) not in (None, "", "nan")])


def dist(a: np.ndarray) -> str:
    if a.size == 0:
        return "- | - | -"
    return f"{np.median(a):.0f} | {np.percentile(a, 95):.0f} | {a.max():.0f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--steps", default=None, help="load steps A-B only (inclusive)")
    args = ap.parse_args(argv)
    conv, trials = _rows(args.run / "convergence.csv"), _rows(args.run / "trials.csv")
    lo, hi = 0, 10**9
    if args.steps:
        a, _, b = args.steps.partition("-")
        lo, hi = int(a), int(b or a)
    conv = [r for r in conv if lo <= int(r["step"]) <= hi]
    trials = [t for t in trials if lo <= int(t["load_step"]) <= hi]
    print(f"# {args.run}: load steps {conv[0]['step']}-{conv[-1]['step']}, "
          f"{len(trials)} trials, {sum(float(r['wall_s']) for r in conv):.0f} s of steps")
    print("| step | load factor | wall s | trials | sub-steps | macro Newton | slowest cell |")
    print("|---|---|---|---|---|---|---|")
    for r in conv:
        tr = [t for t in trials if t["load_step"] == r["step"]]
        slow = max((int(float(t["max_cell_iterations"])) for t in tr), default=0)
        print(f"| {r['step']} | {float(r['load_factor']):.4f} | {float(r['wall_s']):.1f} | "
              f"{len(tr)} | {r['substeps']} | {r['newton_iterations']} | {slow} |")
    print("\n| per trial | median | 95th pct | max |")
    print("|---|---|---|---|")
    for key, label in (("max_cell_iterations", "slowest cell's Newton iterations"),
                       ("p95_cell_iterations", "95th-percentile cell's iterations"),
                       ("median_cell_iterations", "median cell's iterations"),
                       ("max_cell_matvecs", "slowest cell's matvecs"),
                       ("p95_cell_matvecs", "95th-percentile cell's matvecs"),
                       ("median_cell_matvecs", "median cell's matvecs"),
                       ("wall_s", "trial wall s")):
        a = _num(trials, key)
        if a.size:
            print(f"| {label} | {dist(a)} |")
    tan, wall = _num(trials, "tangent_s"), _num(trials, "wall_s")
    if tan.size and tan.size == wall.size:
        print(f"\ntangent {tan.sum():.0f} s of {wall.sum():.0f} s of trials "
              f"({100 * tan.sum() / wall.sum():.0f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
