"""Generate a periodic disk packing at a target pressure, or re-equilibrate a sub-cell of one.

Examples::

    taichi-gem pack --n 1600 --pressure 0.2 --kn 50 --seed 1 --out ref.csv
    taichi-gem pack --from ref.csv --lambda 0.4 --aspect 1 --pressure 0.2 --kn 50 --out a040.csv
    taichi-gem pack --n 200 --sizes grading.csv --out rve.csv

The packing is written with ``write_packing`` (``# cell L1 L2``, ``# key value`` metadata,
then ``x,y,r`` in mm); the report goes to stdout and a progress bar to stderr (when it is a
terminal). The same arguments give a byte-identical file.
"""

from __future__ import annotations

import math
import sys



def add_arguments(parser) -> None:
    """Flags of ``taichi-gem pack`` (``--arch`` and ``--precision`` come from cli.py)."""
    src = parser.add_argument_group("what to make (one of)")
    src.add_argument("--n", type=int, default=None, help="number of disks of a new packing (>= 2)")
    src.add_argument("--from", dest="source", default=None, metavar="FILE",
                     help="reference packing CSV to cut a sub-cell from")
    parser.add_argument("--lambda", dest="lam", type=float, default=None,
                        help="sub-cell characteristic length (L1+L2)/(L1_0+L2_0), in (0, 1] (with --from)")
    parser.add_argument("--aspect", type=float, default=1.0,
                        help="cell aspect L2/L1 (default 1; 2 = Series B, taller than wide)")
    parser.add_argument("--origin", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                        help="lower-left corner of the sub-cell window in the reference, mm (default 0 0)")
    parser.add_argument("--cell", type=float, nargs=2, default=None, metavar=("L1", "L2"),
                        help="cell lengths (mm) of a --from file that has no '# cell' line")
    parser.add_argument("--pressure", type=float, default=0.2, help="isotropic pressure p, MPa (default 0.2)")
    parser.add_argument("--kn", type=float, default=50.0, help="normal contact stiffness, N/mm (default 50)")
    parser.add_argument("--seed", type=int, default=None, help="random seed of a new packing (default 1)")
    parser.add_argument("--sizes", default=None, metavar="FILE.csv",
                        help="cumulative size curve (columns diameter_mm, percent_passing); "
                             "default: log-uniform 0.7-1.4 mm")
    parser.add_argument("--out", default=None, metavar="FILE", help="output packing CSV (required)")
    tol = parser.add_argument_group("stopping criteria")
    tol.add_argument("--tol-pressure", type=float, default=1e-4,
                     help="max |Sigma_aa + p|/p (default 1e-4)")
    tol.add_argument("--tol-force", type=float, default=1e-4,
                     help="unbalanced force ratio (default 1e-4)")
    tol.add_argument("--tol-shear", type=float, default=1e-2, help="|Sigma12|/p (default 1e-2)")
    tol.add_argument("--tol-aspect", type=float, default=2e-2,
                     help="relative deviation of L2/L1 from --aspect (default 2e-2)")
    tol.add_argument("--tol-void", type=float, default=2e-2,
                     help="sub-cells: relative deviation of the void ratio from the reference's (default 2e-2)")
    tol.add_argument("--max-iter", type=int, default=300_000, help="FIRE iterations per cell (default 300000)")
    tol.add_argument("--max-attempts", type=int, default=200,
                     help="re-jamming attempts per cell (default 200)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (there is none when stderr is not a terminal)")


def _validate(args) -> None:
    """One-line ValueErrors for bad flag combinations and values (before Taichi starts)."""
    from taichi_gem.packing.generate import MAX_DISKS, MAX_ITERATIONS

    if not args.out:
        raise ValueError("--out FILE is required")
    if (args.n is None) == (args.source is None):
        raise ValueError("give exactly one of --n N (new packing) or --from FILE (sub-cell)")
    if args.n is not None:
        if not 2 <= args.n <= MAX_DISKS:
            raise ValueError(f"--n must be >= 2 and <= {MAX_DISKS} (the kernels' 32-bit "
                             f"indices), got {args.n}")
        if args.lam is not None:
            raise ValueError("--lambda needs --from FILE (it cuts a sub-cell)")
    else:
        if args.lam is None:
            raise ValueError("--from needs --lambda (the sub-cell's characteristic length)")
        if not (math.isfinite(args.lam) and 0.0 < args.lam <= 1.0):
            raise ValueError(f"--lambda must lie in (0, 1], got {args.lam:g}")
        if args.sizes is not None:
            raise ValueError("--sizes applies to --n (a sub-cell keeps the reference's disks)")
        if args.seed is not None:
            raise ValueError("--seed applies to --n (a sub-cell is cut deterministically)")
    for flag, value, unit in (("--pressure", args.pressure, " MPa"), ("--kn", args.kn, " N/mm"),
                              ("--aspect", args.aspect, "")):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag} must be positive, got {value:g}{unit}")
    if args.seed is not None and args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    for flag in ("tol_pressure", "tol_force"):
        v = getattr(args, flag)
        if not (0.0 < v < 1.0):
            raise ValueError(f"--{flag.replace('_', '-')} must lie in (0, 1), got {v:g}")
    for flag in ("tol_shear", "tol_aspect", "tol_void"):
        if not getattr(args, flag) > 0:
            raise ValueError(f"--{flag.replace('_', '-')} must be positive, got {getattr(args, flag):g}")
    if args.max_iter < 1 or args.max_attempts < 1:
        raise ValueError("--max-iter and --max-attempts must be >= 1")
    if args.max_iter > MAX_ITERATIONS:
        raise ValueError(f"--max-iter must be <= {MAX_ITERATIONS} (32-bit iteration counts), "
                         f"got {args.max_iter}")


def run(args) -> int:
    """Make the packing, write it, print the report."""
    _validate(args)
    import taichi_gem
    from taichi_gem.packing import generate as gen
    from taichi_gem.packing.disks import read_packing, write_packing
    from taichi_gem.packing.grading import Grading

    common = dict(tol_pressure=args.tol_pressure, tol_force=args.tol_force,
                  tol_shear=args.tol_shear, tol_aspect=args.tol_aspect, max_iter=args.max_iter,
                  max_attempts=args.max_attempts,
                  progress=sys.stderr.isatty() and not args.no_progress)
    # read the inputs before Taichi starts, so that a bad file fails fast
    if args.source is not None:
        reference = read_packing(args.source, cell=args.cell)
    grading = Grading.from_csv(args.sizes) if args.sizes is not None else None
    rt = taichi_gem.init(arch=args.arch, precision=args.precision)
    if args.source is None:
        seed = 1 if args.seed is None else args.seed
        packing, report = gen.generate(args.n, args.pressure, args.kn, seed, grading,
                                       args.aspect, **common)
        extra = {}
    else:
        packing, report = gen.subcell(reference, args.lam, args.aspect, args.pressure, args.kn,
                                      origin=tuple(args.origin), tol_void=args.tol_void, **common)
        extra = {"reference": args.source}
    meta = report.as_meta()
    meta.update(extra)
    meta.update({"generator": f"taichi-gem {taichi_gem.__version__} pack",
                 "arch": rt.arch, "precision": rt.precision})
    path = write_packing(args.out, packing, **meta)
    print(report.summary())
    print(f"wrote {path}", file=sys.stdout)
    return 0
