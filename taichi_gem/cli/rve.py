"""Run one periodic cell along a proportional strain path (writes CURVE.csv)."""

from __future__ import annotations

import sys

import numpy as np



def _triple(text):
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"--strain needs E11,E22,E12 (three comma-separated numbers), got {text!r}")
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--strain has a non-numeric component: {text!r}") from None


def add_arguments(p):
    p.add_argument("packing", help="packing CSV (DESIGN.md section 6)")
    p.add_argument("--cell", nargs=2, type=float, metavar=("L1", "L2"),
                   help="cell lengths in mm, if the file has no '# cell' line")
    p.add_argument("--kn", type=float, default=50.0, help="normal stiffness, N/mm (default 50)")
    p.add_argument("--kt", type=float, default=35.0, help="tangential stiffness, N/mm (default 35)")
    p.add_argument("--phi", type=float, default=25.0, help="friction angle, degrees (default 25)")
    p.add_argument("--cn", type=float, default=0.0, help="normal bond strength, MPa (default 0)")
    p.add_argument("--ct", type=float, default=0.0, help="tangential bond strength, MPa (default 0)")
    p.add_argument("--strain", required=True, help="strain direction E11,E22,E12 (tensor components)")
    p.add_argument("--to", dest="xi", type=float, required=True, help="final loading parameter xi")
    p.add_argument("--steps", type=int, default=10, help="number of equal steps (default 10)")
    p.add_argument("--out", required=True, help="output curve CSV")
    p.add_argument("--tangent", help="also write the initial 3x3 tangent (Voigt) to this CSV")
    p.add_argument("--tol", type=float, default=1e-8,
                   help="equilibrium tolerance, relative to the mean contact force (default 1e-8; "
                        "float32 cells are held to their rounding floor where that is larger)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (there is none when stderr is not a terminal)")


def run(args) -> int:
    import taichi_gem
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.rve import (COLUMNS, RveError, run_rve, strain_path, write_curve,
                                     write_tangent)

    direction = _triple(args.strain)
    params = ContactParams(kn=args.kn, kt=args.kt, phi_deg=args.phi, cn=args.cn, ct=args.ct)
    settings = SolverSettings(tol_eq=args.tol, tangent_rtol=1e-10)  # TANGENT.csv is a result
    packing = read_packing(args.packing, cell=args.cell)
    strain_path(packing, direction, args.xi, args.steps, settings)  # refused before Taichi
    rt = taichi_gem.init(arch=args.arch, precision=args.precision)
    bar = _Bar(args, packing.n)
    try:
        res = run_rve(packing, params, direction, args.xi, args.steps, settings,
                      want_tangent=bool(args.tangent), progress=bar.show)
    except RveError as exc:
        raise ValueError(str(exc)) from None
    finally:
        bar.close()
    write_curve(args.out, res)
    if args.tangent:
        write_tangent(args.tangent, res.tangent)
    last = res.rows[-1]
    r, t = res.rows[:, COLUMNS.index("residual")], res.rows[:, COLUMNS.index("tolerance")]
    worst = int(np.argmax(r / t))
    print(f"rve: {packing.n} disks, arch={rt.resolved_arch} precision={rt.precision}; "
          f"{args.steps} steps to xi={args.xi:g}; final S11={last[4]:.6g} S22={last[5]:.6g} "
          f"S12={last[6]:.6g} MPa; every residual within its tolerance (nearest: row {worst}, "
          f"{r[worst]:.2g} of {t[worst]:.2g}); wrote {args.out}"
          + (f" and {args.tangent}" if args.tangent else ""))
    return 0


class _Bar:
    """A tqdm line on stderr: the stage (initial state, then steps), the last row's
    iterations and residual; nothing when stderr is not a terminal or with --no-progress."""

    def __init__(self, args, n):
        from tqdm import tqdm

        self.n = n
        self.tqdm = tqdm(total=args.steps, desc=f"rve {n} disks: initial state", unit="step",
                         file=sys.stderr, dynamic_ncols=True,
                         disable=args.no_progress or not sys.stderr.isatty())

    def show(self, k, row):
        if k:
            self.tqdm.update(1)
        self.tqdm.set_description_str(f"rve {self.n} disks: steps", refresh=False)
        self.tqdm.set_postfix_str(f"step {k}: {int(row['iterations'])} iterations, "
                                  f"residual {row['residual']:.1e}")

    def close(self):
        self.tqdm.close()

