"""Run one of the paper's examples end to end and write its pictures.

``taichi-gem example biaxial [--full] [--pressures 0.2,0.3,0.4] [--out DIR]`` runs the
biaxial test of paper 4.2 (scene ``taichi_gem/data/scenes/biaxial.toml``, also
``examples/biaxial.toml``) once per confining pressure, each in ``DIR/p<pressure>/`` with
its figures, and draws the three specimen curves on one figure (Fig. 10) into
``DIR/figures/``. Without ``--full`` the mesh is reduced to 1 x 2 elements (8 Gauss
points), the cells to 64 disks and the path to 12 load steps, a few minutes on two cores;
``--full`` is the scene as written (8 x 16 elements, 512 Gauss points, 200-disk cells, 24
steps). The cell at 0.3 and 0.4 MPa is the 0.2 MPa cell compressed isotropically to that
pressure (same assembly), cached in ``DIR/packings/``.

``taichi-gem example bending [--full] [--out DIR]`` runs the cohesive beam of paper 4.3
(scene ``taichi_gem/data/scenes/bending.toml``, also ``examples/bending.toml``): loading
by a displacement of the right face, then unloading to zero load; the figures (load
curve, Fig. 17; deviatoric strain and stress, Fig. 18; crack maps at A and B, Fig. 19) go
to ``DIR/figures/``. Without ``--full`` the mesh is reduced to 4 x 1 elements (16 Gauss
points), about a minute on two cores.

A run that was interrupted resumes from its checkpoint; a finished one is not run again.
The example holds the lock of DIR (and each run that of its folder) while it runs: a
second example into the same DIR is refused (:mod:`taichi_gem.io.lock`).
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

from taichi_gem.io.lock import folder_lock

EXAMPLES = ("biaxial", "bending")
# a few minutes for three pressures; with few Gauss points a stalled cell is cheaper to
# bisect with the whole mesh than to sub-step in every trial (docs/cell_solver.md); the
# macro tolerance and backtracking stay as they were measured for it (the full scene's
# rtol 3e-4 and backtracks 3 are for the 512-point mesh, see biaxial.toml)
REDUCED = {"nx": 1, "ny": 2, "steps": 12, "disks": 64, "rtol": 1e-6}
REDUCED_BENDING = {"nx": 4, "ny": 1}  # the load steps stay: the curve needs them


def scene_path(name: str) -> Path:
    """The packaged scene file of an example."""
    return Path(__file__).resolve().parents[1] / "data" / "scenes" / f"{name}.toml"


def add_arguments(p):
    p.add_argument("name", choices=EXAMPLES, help="which example")
    p.add_argument("--full", action="store_true",
                   help="the paper's size (biaxial: 8 x 16 elements, 24 steps instead of the "
                        "reduced 1 x 2 elements, 12 steps; bending: 8 x 2 elements instead "
                        "of 4 x 1)")
    p.add_argument("--pressures", default=None,
                   help="biaxial only: confining pressures, MPa, comma-separated (default "
                        "0.2,0.3,0.4)")
    p.add_argument("--disks", type=int, default=None,
                   help="biaxial only: disks per cell (default 64 reduced, 200 with --full: "
                        "the shipped cell; other sizes are generated from seed 1)")
    p.add_argument("--out", default=None, help="output folder (default out/<name>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _pressures(text):
    try:
        ps = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--pressures must be numbers in MPa separated by commas, got {text!r}") \
            from None
    if not ps or any(not p > 0 for p in ps):
        raise ValueError(f"--pressures must be positive (MPa), got {text!r}")
    return ps


def biaxial_scene(pressure: float, packing: str, full: bool, size=None) -> dict:
    """The biaxial scene as a dict: confining pressure (MPa) on both sides, the packing
    file (or "default"), full or reduced size; ``size`` = (nx, ny, steps) overrides."""
    data = tomllib.loads(scene_path("biaxial").read_text())
    data["cells"]["packing"] = packing
    for ld in data["pressure"]:
        ld["p_MPa"] = float(pressure)
    data["run"]["title"] = f"biaxial {pressure:g} MPa" + ("" if full else " (reduced)")
    if size is None and not full:
        size = (REDUCED["nx"], REDUCED["ny"], REDUCED["steps"])
    if not full:
        data["solver"]["rtol"] = REDUCED["rtol"]
    if size is not None:
        n_full = data["path"]["steps"]
        data["mesh"]["nx"], data["mesh"]["ny"], data["path"]["steps"] = (int(v) for v in size)
        scale = data["path"]["steps"] / n_full
        data["run"]["render_steps"] = sorted({max(1, round(s * scale))
                                              for s in data["run"]["render_steps"]})
    return data


def _packing_for(pressure: float, folder: Path, log, n_disks: int = 200) -> str:
    """The cell of the example at a confining pressure (MPa): "default" for the shipped
    cell (200 disks, 0.2 MPa); otherwise the 0.2 MPa cell of n_disks (the shipped one, or
    one generated from seed 1) brought to the pressure by a frictionless isotropic
    compression (:func:`taichi_gem.cell.rve.compress_isotropically`), cached in
    ``folder``. Every pressure thus has the same assembly and fabric, the confinement is
    the only difference (fresh random cells per pressure differed in peak deviator more
    than the pressure made them: 0.59 / 0.56 / 0.84 MPa at 0.2 / 0.3 / 0.4 with 64 disks)."""
    from taichi_gem.packing import generate
    from taichi_gem.packing.disks import read_packing, write_packing
    from taichi_gem.cell.params import ContactParams
    from taichi_gem.cell.rve import compress_isotropically

    if abs(pressure - 0.2) < 1e-12 and n_disks == 200:
        return "default"
    path = folder / f"rve{n_disks}_p{pressure:g}.csv"
    if path.is_file():
        read_packing(path)  # a damaged cache fails here, with its name
        return str(path.resolve())
    folder.mkdir(parents=True, exist_ok=True)
    if n_disks == 200:
        base = read_packing(generate.default_packing_path())
    else:
        base_path = folder / f"rve{n_disks}_p0.2.csv"
        if base_path.is_file():
            base = read_packing(base_path)
        else:
            log(f"generating a {n_disks}-disk cell at 0.2 MPa (seed 1) -> {base_path}")
            base, report = generate.generate(n_disks, 0.2, 50.0, seed=1)
            meta = report.as_meta()
            meta["generator"] = "taichi-gem example"
            write_packing(base_path, base, **meta)
            base = read_packing(base_path)
        if abs(pressure - 0.2) < 1e-12:
            return str(base_path.resolve())
    log(f"compressing the {n_disks}-disk 0.2 MPa cell isotropically to {pressure:g} MPa "
        f"-> {path}")
    # frictionless, like the generator: friction starts from zero tangential forces
    pk, rep = compress_isotropically(base, pressure, ContactParams(kn=50.0, kt=35.0,
                                                                   phi_deg=0.0))
    keep = ("sizes", "n", "kn_N_per_mm", "seed", "generator", "pressure_MPa", "prepared")
    meta = {k: pk.meta[k] for k in keep if k in pk.meta}  # the base's other measures are stale
    meta["deviator_over_p"] = f"{rep['deviator']:.3g}"
    write_packing(path, type(pk)(pk.x, pk.r, pk.cell, meta))
    return str(path.resolve())


def run_biaxial(out, pressures, full=False, progress=None, log=print, n_disks=None,
                size=None) -> list[Path]:
    """Run the biaxial example for each pressure; returns the run folders.

    ``n_disks``: disks per cell (default 200 with ``full``, else 64; 200 is the shipped
    cell at 0.2 MPa); ``size``: (nx, ny, load steps) instead of the full or reduced size.
    """
    if n_disks is None:
        n_disks = 200 if full else REDUCED["disks"]
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.pictures.figures import plot_specimen_curves, specimen_curves
    from taichi_gem.io.scene import parse_scene

    out = Path(out)
    folders, curves = [], []
    for p in pressures:
        packing = _packing_for(p, out / "packings", log, n_disks)
        data = biaxial_scene(p, packing, full, size)
        run_dir = out / f"p{p:g}"
        scene = parse_scene(data, f"biaxial ({p:g} MPa)", Path.cwd())
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "scene.json").write_text(json.dumps(data, indent=2) + "\n")
        status = _status(run_dir)
        if status != "finished":
            resume = (run_dir / "checkpoint.npz").is_file()
            log(f"biaxial {p:g} MPa: {'resuming' if resume else 'running'} into {run_dir}")
            summary = run_scene(scene, run_dir, resume=resume, progress=progress)
            if summary.status != "finished":
                raise RuntimeError(f"biaxial {p:g} MPa: {summary.message}")
        else:
            log(f"biaxial {p:g} MPa: finished earlier in {run_dir}")
        folders.append(run_dir)
        curves.append((f"{p:g} MPa", specimen_curves(run_dir)))
    plot_specimen_curves(curves, out / "figures" / "fig10_specimen_curves.png")
    return folders


def bending_scene(full: bool, size=None) -> dict:
    """The bending scene as a dict (packing path absolute); reduced to 4 x 1 elements
    unless ``full``; ``size`` = (nx, ny) overrides."""
    data = tomllib.loads(scene_path("bending").read_text())
    data["cells"]["packing"] = str((scene_path("bending").parent
                                    / data["cells"]["packing"]).resolve())
    if size is None and not full:
        size = (REDUCED_BENDING["nx"], REDUCED_BENDING["ny"])
    if size is not None:
        data["mesh"]["nx"], data["mesh"]["ny"] = (int(v) for v in size)
        data["run"]["title"] = "bending (reduced)"
    return data


def run_bending(out, full=False, progress=None, log=print, size=None) -> Path:
    """Run the bending example (loading, then unloading to zero load) into ``out``;
    resumes an interrupted run, skips a finished one. Returns the run folder."""
    from taichi_gem.coupling.run import run_scene
    from taichi_gem.io.scene import parse_scene

    out = Path(out)
    data = bending_scene(full, size)
    scene = parse_scene(data, "bending", Path.cwd())
    out.mkdir(parents=True, exist_ok=True)
    (out / "scene.json").write_text(json.dumps(data, indent=2) + "\n")
    if _status(out) == "finished":
        log(f"bending: finished earlier in {out}")
        return out
    resume = (out / "checkpoint.npz").is_file()
    log(f"bending: {'resuming' if resume else 'running'} into {out}")
    summary = run_scene(scene, out, resume=resume, progress=progress)
    if summary.status != "finished":
        raise RuntimeError(f"bending: {summary.message}")
    return out


def _status(run_dir: Path) -> str:
    try:
        return json.loads((run_dir / "run.json").read_text()).get("status", "")
    except (OSError, ValueError):
        return ""


def run(args) -> int:
    import taichi_gem

    out = Path(args.out) if args.out else Path("out") / args.name
    if args.name == "bending":
        for opt, v in (("--pressures", args.pressures), ("--disks", args.disks)):
            if v is not None:
                raise ValueError(f"{opt} is for the biaxial example only")
        taichi_gem.init(arch=args.arch, precision=args.precision)
        try:
            with folder_lock(out, command="example bending"):
                folder = run_bending(out, full=args.full, progress=not args.no_progress)
        except RuntimeError as exc:
            print(f"taichi-gem example: error: {exc}", file=sys.stderr)
            return 1
        print(f"example bending: wrote {folder}; pictures in {folder / 'figures'}")
        return 0
    pressures = _pressures(args.pressures or "0.2,0.3,0.4")
    n_disks = args.disks if args.disks is not None else (200 if args.full else REDUCED["disks"])
    if n_disks < 2:
        raise ValueError(f"--disks must be >= 2, got {n_disks}")
    taichi_gem.init(arch=args.arch, precision=args.precision)
    try:
        with folder_lock(out, command="example biaxial"):
            folders = run_biaxial(out, pressures, full=args.full,
                                  progress=not args.no_progress, n_disks=n_disks)
    except RuntimeError as exc:
        print(f"taichi-gem example: error: {exc}", file=sys.stderr)
        return 1
    print(f"example {args.name}: {len(folders)} runs in {out}; pictures in {out / 'figures'} "
          f"(Fig. 10) and " + ", ".join(str(f / "figures") for f in folders))
    return 0
