"""Write the figures of a run folder again (curves, fields, probe cells) into OUT/figures."""

from __future__ import annotations


def add_arguments(p):
    p.add_argument("out", help="run folder written by 'taichi-gem run'")
    p.add_argument("--steps", type=int, nargs="+", metavar="N",
                   help="load steps to render (default: the scene's [run] render_steps, "
                        "else the last written step)")


def run(args) -> int:
    from taichi_gem.pictures.figures import make_figures

    paths = make_figures(args.out, steps=args.steps)
    print(f"plot: wrote {len(paths)} pictures to {paths[0].parent if paths else args.out}")
    return 0
