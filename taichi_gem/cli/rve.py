"""Run one periodic cell along a proportional strain path (writes CURVE.csv)."""

from __future__ import annotations

import sys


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
                   help="equilibrium tolerance, relative to the mean contact force (default 1e-8)")


def run(args) -> int:
    import taichi_gem
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.rve import RveError, run_rve, write_curve, write_tangent

    direction = _triple(args.strain)
    params = ContactParams(kn=args.kn, kt=args.kt, phi_deg=args.phi, cn=args.cn, ct=args.ct)
    settings = SolverSettings(tol_eq=args.tol, tangent_rtol=1e-10)  # TANGENT.csv is a result
    packing = read_packing(args.packing, cell=args.cell)
    rt = taichi_gem.init(arch=args.arch, precision=args.precision)
    from tqdm import tqdm

    bar = tqdm(total=args.steps, desc="rve", unit="step", file=sys.stderr,
               disable=not sys.stderr.isatty())
    try:
        res = run_rve(packing, params, direction, args.xi, args.steps, settings,
                      want_tangent=bool(args.tangent), progress=lambda k: bar.update(1))
    except RveError as exc:
        raise ValueError(str(exc)) from None
    finally:
        bar.close()
    write_curve(args.out, res)
    if args.tangent:
        write_tangent(args.tangent, res.tangent)
    last = res.rows[-1]
    print(f"rve: {packing.n} disks, arch={rt.resolved_arch} precision={rt.precision}; "
          f"{args.steps} steps to xi={args.xi:g}; final S11={last[4]:.6g} S22={last[5]:.6g} "
          f"S12={last[6]:.6g} MPa; wrote {args.out}" + (f" and {args.tangent}" if args.tangent else ""))
    return 0
