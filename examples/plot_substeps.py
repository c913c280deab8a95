"""The committed sub-steps of one load step of a biaxial run, from its ``substeps.csv``.

Two panels: the load factor of each committed sub-step (displacement-controlled ones in
blue, path-following ones in red: where the load factor goes back, the structure snapped
back), and the deviator q = -R_y(top) / width - p_lateral against the axial strain
-u_y(top) / height, from the specimen in the run's ``run.json``. Used for the snap-back
picture of the full 0.2 MPa run in docs/examples.md::

    python examples/plot_substeps.py RUN_DIR --step 20 --out substeps_step20.png
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a run folder (with substeps.csv and run.json)")
    p.add_argument("--step", type=int, required=True, help="the load step to plot")
    p.add_argument("--out", type=Path, default=None,
                   help="PNG to write (default RUN/figures/substeps_step<N>.png)")
    a = p.parse_args(argv)
    try:
        rows = [r for r in csv.DictReader(open(a.run / "substeps.csv"))
                if int(r["load_step"]) == a.step]
        info = json.loads((a.run / "run.json").read_text())
        spec = info["specimen"]
    except (OSError, KeyError, ValueError) as exc:
        print(f"plot_substeps: {a.run}: {type(exc).__name__}: {exc} (needs substeps.csv and "
              "a run.json with a specimen)", file=sys.stderr)
        return 2
    if not rows:
        print(f"plot_substeps: {a.run / 'substeps.csv'}: no sub-step of load step {a.step}",
              file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lam = [float(r["load_factor"]) for r in rows]
    ctl = [r["controlled"] == "1" for r in rows]
    eps = [-100.0 * float(r["top_uy_mm"]) / spec["height_mm"] for r in rows]  # %
    q = [-float(r["top_Ry_N"]) / spec["width_mm"] - spec["lateral_MPa"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, (x, y) in zip(ax, ((range(len(lam)), lam), (eps, q))):
        x = list(x)
        axis.plot(x, y, "-", color="0.6", lw=0.8)
        for on, colour, label in ((False, "C0", "displacement control"),
                                  (True, "C3", "path following (controlled)")):
            pts = [(u, v) for u, v, c in zip(x, y, ctl) if c == on]
            if pts:
                axis.scatter(*zip(*pts), s=12, color=colour, label=label)
    ax[0].set_xlabel(f"committed sub-step of load step {a.step}")
    ax[0].set_ylabel("load factor")
    ax[0].legend(fontsize=8)
    ax[1].set_xlabel("axial strain (%)")
    ax[1].set_ylabel("q (MPa)")
    title = info.get("title") or a.run.name
    fig.suptitle(f"{title}: the sub-steps of load step {a.step}", fontsize=10)
    fig.tight_layout()
    out = a.out or a.run / "figures" / f"substeps_step{a.step}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"plot_substeps: {len(rows)} sub-steps ({sum(ctl)} controlled) -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
