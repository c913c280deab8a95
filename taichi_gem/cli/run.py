"""Run a two-scale (FE2) scene: macro FEM with one granular cell per Gauss point.

``taichi-gem run SCENE.toml [--out DIR] [--resume] [--stop-after N] [--workers N
[--ray-address ADDR]]`` writes into DIR
(default ``out/<scene name>``): ``fields.pvd`` and ``gauss.pvd`` time series for ParaView,
``load_displacement.csv``, ``reactions.csv``, ``convergence.csv``, ``checkpoint.npz``,
``run.json`` and a copy of the scene. ``--resume`` continues from the checkpoint to the same
result as an uninterrupted run; ``--workers N`` shards the cells over N Ray actors, to the
same result (``docs/distributed.md``). See ``docs/fe2.md``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_arguments(p):
    p.add_argument("scene", help="scene TOML file (keys in docs/scene_keys.md)")
    p.add_argument("--out", help="output folder (default out/<scene name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.npz (the scene's mesh, cells, loads and "
                        "path must be unchanged)")
    p.add_argument("--stop-after", type=int, metavar="N",
                   help="stop (with a checkpoint) after N load steps of this invocation")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar on stderr (default: one tqdm line, updated per step)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="shard the cells over N Ray actors (a local Ray cluster, or the one "
                        "at --ray-address; needs pip install 'taichi-gem[distributed]'; "
                        "docs/distributed.md): the same result")
    p.add_argument("--ray-address", metavar="ADDR",
                   help="join the Ray cluster at ADDR (host:port, or auto) with --workers N")


def run(args) -> int:
    import taichi_gem  # the heavy imports wait for the command (--help stays quick)
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.io.scene import load_scene

    scene = load_scene(args.scene)
    if args.stop_after is not None and args.stop_after < 1:
        raise ValueError(f"--stop-after must be >= 1, got {args.stop_after}")
    out = Path(args.out) if args.out else Path("out") / Path(args.scene).stem
    rt = taichi_gem.init(arch=args.arch, precision=args.precision)
    workers = _workers(args)
    try:
        summary = run_scene(scene, out, resume=args.resume, stop_after=args.stop_after,
                            progress=not args.no_progress, runtime=rt, workers=workers)
    finally:
        if workers is not None:
            workers.close()
    head = (f"run: {Path(args.scene).name}: arch={rt.resolved_arch} precision={rt.precision}"
            + (f" workers={workers.n}" if workers is not None else "") + "; ")
    if summary.status == "failed":
        print(f"taichi-gem run: error: {summary.message}", file=sys.stderr)
        return 1
    if summary.status == "stopped":
        print(head + summary.message + f"; wrote {out}" + _flow_note(out) + _shard_note(out))
        return 0
    figs = out / "figures"
    print(head + f"{summary.steps_done} load steps to load factor {summary.load_factor:.6g}; "
          f"wrote {out}" + (f"; pictures in {figs}" if figs.is_dir() else "") + _flow_note(out)
          + _shard_note(out))
    return 0


def _workers(args):
    """The pool of ``--workers N`` (on ``--ray-address ADDR``), or None; nothing starts
    before the cells are built."""
    if args.workers is None:
        if args.ray_address is not None:
            raise ValueError("--ray-address needs --workers N (the actors to start on that "
                             "cluster)")
        return None
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    try:
        from taichi_gem.coupling.shards import Workers  # the optional dependency ray
    except ImportError as exc:
        raise ValueError(f"--workers needs Ray ({exc}): pip install 'taichi-gem[distributed]'") \
            from None
    return Workers(args.workers, args.ray_address)


def _shard_note(out: Path) -> str:
    """What a sharded run may owe to its workers stopping a failed trial apart ('' if
    nothing; docs/distributed.md)."""
    try:
        n = int(json.loads((out / "run.json").read_text()).get("trials_stopped_per_worker", 0))
    except (OSError, ValueError):
        return ""
    if not n:
        return ""
    return (f"; in {n} failed trials the workers may have stopped apart: the result may differ "
            "in its last bits from the single-process run (run.json trials_stopped_per_worker, "
            "docs/distributed.md)")


def _flow_note(out: Path) -> str:
    """What the result owes to the rescue's ``rescue_tol_stall`` ('' if nothing)."""
    try:
        info = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return ""
    n = int(info.get("flowed_cells", 0))
    if not n:
        return ""
    return (f"; {n} committed cell steps were accepted out of balance by the rescue, largest "
            f"disk residual {info.get('max_flow_residual', float('nan')):.3g} of the mean "
            "contact force (run.json flowed_cells)")
