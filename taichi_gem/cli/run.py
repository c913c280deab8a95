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
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

LOAD_COLUMNS = ("step", "load_factor")
CONV_COLUMNS = ("step", "load_factor", "substeps", "bisections", "newton_iterations",
                "residual_N", "reference_N", "cell_iterations", "wall_s", "cell_s", "rescues")
REACTION_COLUMNS = ("step", "load_factor", "node", "x_mm", "y_mm", "Rx_N", "Ry_N")
# substeps.csv, after the load step and the load factor: 1 for a sub-step under indirect
# displacement control (path following: its load factor came out of it), 0 otherwise
SUBSTEP_COLUMNS = ("controlled", "newton_iterations", "residual_N", "reference_N")


def add_arguments(p):
    p.add_argument("scene", help="scene TOML file (keys in docs/fe2.md)")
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


# --------------------------------------------------------------------------- problem
@dataclass(frozen=True, eq=False)
class Problem:
    """A scene made concrete: mesh, quadrature, cells, and the loading function."""

    scene: object
    mesh: object
    quad: object
    material: object
    loading: Callable
    sets: tuple  # node-set names reported in load_displacement.csv
    factors: tuple


def _packing(spec):
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import hexagonal_packing, read_packing

    if spec.packing == "default":
        return read_packing(default_packing_path())
    if spec.packing == "hexagonal":
        return hexagonal_packing(spec.hex_nx, spec.hex_ny, spec.hex_radius_mm)
    return read_packing(spec.path, cell=spec.cell_mm)


def build_problem(scene, workers=None) -> Problem:
    """Mesh, cells (prepared: equilibrated, bonded) and loads of a scene; the cells in the
    Ray actors of ``workers`` (a :class:`taichi_gem.coupling.shards.Workers`) if given.

    Raises
    ------
    ValueError
        A set name the mesh lacks, a bad mesh or packing file (one line).
    """
    from taichi_gem.macro import Dirichlet, Loads, Pressure, Traction, quadrature, read_mesh, rectangle
    from taichi_gem.coupling.fe2 import StressTraction, make_cells
    from taichi_gem.cell.params import ContactParams, SolverSettings

    src, ms, cs = scene.source, scene.mesh, scene.cells
    if ms.kind == "rectangle":
        mesh = rectangle(ms.width_mm, ms.height_mm, ms.nx, ms.ny, origin=ms.origin_mm)
    else:
        mesh = read_mesh(ms.file)
    for i, bc in enumerate(scene.displacements):
        if bc.set not in mesh.node_sets:
            raise ValueError(f"{src}: [[displacement]] #{i + 1} set = {bc.set!r}: the mesh has "
                             f"no node set of that name (it has {sorted(mesh.node_sets)})")
    for ld in scene.loads:
        n = [x for x in scene.loads if x.kind == ld.kind].index(ld) + 1
        if ld.set not in mesh.edge_sets:
            raise ValueError(f"{src}: [[{ld.kind}]] #{n} set = {ld.set!r}: the mesh has no "
                             f"edge set of that name (it has {sorted(mesh.edge_sets)})")
        inner = mesh.interior_edges(ld.set)
        if inner.size:
            raise ValueError(f"{src}: [[{ld.kind}]] #{n} set = {ld.set!r}: {inner.size} of the "
                             f"{len(mesh.edge_sets[ld.set])} edges of physical group {ld.set!r} "
                             "lie inside the mesh (shared by two elements); loads act on the "
                             "boundary only")
    un = scene.path.unload
    if un is not None and not any(bc.set == un and bc.value_mm != 0 for bc in scene.displacements):
        raise ValueError(f"{src}: [path] unload = {un!r}: needs a [[displacement]] on that node "
                         "set with value_mm != 0 (its reaction is the load brought back to zero)")
    quad = quadrature(mesh)
    params = ContactParams(kn=cs.kn_N_per_mm, kt=cs.kt_N_per_mm, phi_deg=cs.phi_deg,
                           cn=cs.cn_MPa, ct=cs.ct_MPa)
    settings = SolverSettings(tol_eq=cs.tol_eq, tol_stall=cs.tol_stall,
                              max_newton=cs.max_newton, pcg_rtol=cs.pcg_rtol,
                              tangent_rtol=cs.tangent_rtol, tangent_lu=cs.tangent_lu,
                              max_substeps=scene.solver.cell_substeps,
                              max_restarts=scene.solver.cell_restarts)
    material = make_cells(_packing(cs), mesh.n_gp, params, settings, bonds=cs.bonds,
                          bond_spread=cs.bond_spread, seed=cs.seed,
                          rescue_restarts=scene.solver.rescue_restarts,
                          rescue_substeps=scene.solver.rescue_substeps,
                          rescue_tol_stall=scene.solver.rescue_tol_stall, workers=workers)
    sigma0 = material.stress0.mean(axis=0)

    def loading(lam: float):
        lam = float(lam)
        dirichlet = [Dirichlet(bc.set, bc.component, lam * bc.value_mm)
                     for bc in scene.displacements]
        forces = []
        for ld in scene.loads:
            f = 1.0 if ld.follow == "constant" else lam
            if ld.kind == "pressure":
                forces.append(Pressure(ld.set, f * ld.p_MPa))
            elif ld.kind == "traction":
                forces.append(Traction(ld.set, f * np.asarray(ld.t_MPa)))
            else:
                forces.append(StressTraction(ld.set, sigma0))
        return Loads(tuple(dirichlet), tuple(forces))

    names = []
    sides = [s for s in ("top", "bottom", "left", "right") if s in mesh.node_sets]
    for s in [bc.set for bc in scene.displacements] + [ld.set for ld in scene.loads] + sides:
        if s not in names and (s in mesh.node_sets or s in mesh.edge_sets):
            names.append(s)
    return Problem(scene, mesh, quad, material, loading, tuple(names), scene.path.factors)


# --------------------------------------------------------------------------- histories
def load_columns(sets) -> tuple:
    cols = list(LOAD_COLUMNS)
    for s in sets:
        cols += [f"{s}_ux_mm", f"{s}_uy_mm", f"{s}_Rx_N", f"{s}_Ry_N"]
    return tuple(cols)


def _load_row(problem, step, lam, u, reactions):
    row = [int(step), float(lam)]
    U = u.reshape(-1, 2)
    R = reactions.reshape(-1, 2)
    for s in problem.sets:
        nodes = problem.mesh.nodes_of(s)
        row += [float(U[nodes, 0].mean()), float(U[nodes, 1].mean()),
                float(R[nodes, 0].sum()), float(R[nodes, 1].sum())]
    return row


def _reaction_rows(problem, step, lam, reactions):
    from taichi_gem.macro import constrained_dofs

    R = reactions.reshape(-1, 2)
    dofs, _ = constrained_dofs(problem.mesh, problem.loading(lam).dirichlet)
    nodes = np.unique(dofs // 2)
    x = problem.mesh.nodes
    return [[int(step), float(lam), int(a), float(x[a, 0]), float(x[a, 1]), float(R[a, 0]),
             float(R[a, 1])] for a in nodes]


@dataclass
class History:
    """Rows of the three CSV files and the steps written to the time series."""

    load: list
    conv: list
    react: list
    written: list

    def arrays(self) -> dict:
        def arr(rows, width):
            return np.array(rows, dtype=np.float64).reshape(-1, width)

        return {"load": arr(self.load, len(self.load[0]) if self.load else 0),
                "conv": arr(self.conv, len(CONV_COLUMNS)),
                "react": arr(self.react, len(REACTION_COLUMNS)),
                "written": np.array(self.written, dtype=np.int64)}

    @classmethod
    def from_arrays(cls, d: dict) -> "History":
        def rows(a, ints):
            out = []
            for r in np.asarray(a):
                out.append([int(v) if i in ints else float(v) for i, v in enumerate(r)])
            return out

        conv = np.asarray(d["conv"])
        if conv.ndim == 2 and conv.shape[1] < len(CONV_COLUMNS):  # a run from before "rescues"
            conv = np.pad(conv, ((0, 0), (0, len(CONV_COLUMNS) - conv.shape[1])))
        return cls(rows(d["load"], {0}), rows(conv, {0, 2, 3, 4, 7, 10}),
                   rows(d["react"], {0, 2}), [int(s) for s in d["written"]])


def _write_histories(out: Path, problem, hist: History) -> None:
    from taichi_gem.io.output import write_csv

    write_csv(out / "load_displacement.csv", load_columns(problem.sets), hist.load)
    write_csv(out / "convergence.csv", CONV_COLUMNS, hist.conv)
    write_csv(out / "reactions.csv", REACTION_COLUMNS, hist.react)


# --------------------------------------------------------------------------- the run
def _trial_log(path: Path, append: bool, keep: int | None = None):
    """``trials.csv`` (``load_step`` + :data:`taichi_gem.coupling.fe2.TRIAL_COLUMNS`, one
    row per cell trial, flushed at once: a log of the work, kept across --resume up to
    the checkpoint's ``keep`` rows; the rows of a run from before a column was added get
    it as nan). Returns the :class:`~taichi_gem.io.output.RowLog` and its writer."""
    from taichi_gem.coupling.fe2 import TRIAL_COLUMNS
    from taichi_gem.io.output import RowLog

    head = ",".join(("load_step",) + TRIAL_COLUMNS)
    if append and path.is_file():
        old = path.read_text().splitlines()
        if old and old[0] != head and head.startswith(old[0] + ","):
            pad = ",nan" * (head.count(",") - old[0].count(","))
            path.write_text("\n".join([head] + [r + pad for r in old[1:] if r]) + "\n")
    log = RowLog(path, head, resume=append, keep=keep)

    def write(step: int, rec: dict) -> None:
        log.append([str(step)] + [f"{rec[c]:.6g}" if isinstance(rec[c], float) else str(rec[c])
                                  for c in TRIAL_COLUMNS])

    return log, write


def _substep_log(path: Path, append: bool, problem, keep: int | None = None):
    """``substeps.csv``: one row per committed sub-step, written as it commits
    (``load_step, load_factor``, :data:`SUBSTEP_COLUMNS`, then the mean displacement and
    summed reaction of every node set as in ``load_displacement.csv``): the path between
    the load steps, e.g. where path following took the load factor back. Kept across
    --resume, like ``trials.csv``. Returns the RowLog and its writer."""
    from taichi_gem.io.output import RowLog

    cols = ("load_step", "load_factor") + SUBSTEP_COLUMNS + load_columns(problem.sets)[2:]
    log = RowLog(path, ",".join(cols), resume=append, keep=keep)

    def write(step: int, lam: float, res) -> None:
        row = _load_row(problem, step, lam, res.state.u, res.reactions)
        vals = row[:2] + [int(res.controlled), int(res.iterations),
                          float(res.residual), float(res.reference)] + row[2:]
        log.append([repr(v) if isinstance(v, float) else str(v) for v in vals])

    return log, write


def _load_set(scene) -> str | None:
    """The node set whose reaction is the run's load parameter: ``[path] unload``, else the
    first set with a non-zero prescribed displacement (None: load control only)."""
    if scene.path.unload is not None:
        return scene.path.unload
    return next((bc.set for bc in scene.displacements if bc.value_mm != 0), None)


@dataclass(frozen=True)
class RunSummary:
    """What :func:`run_scene` did: status is ``finished``, ``stopped`` or ``failed``."""

    status: str
    steps_done: int
    last_step: int
    load_factor: float
    message: str
    out: Path


def run_scene(scene, out, *, resume: bool = False, stop_after: int | None = None,
              progress: bool | None = None, runtime=None, workers=None) -> RunSummary:
    """Run (or resume) a scene into the folder ``out`` (see the module docstring), holding
    the folder's lock (:func:`taichi_gem.io.lock.folder_lock`) all along.

    Parameters
    ----------
    scene : Scene
    out : path
    resume : bool
        Continue from ``out/checkpoint.npz``.
    stop_after : int, optional
        Stop after this many load steps, with a checkpoint.
    progress : bool or None
        tqdm bar on stderr; None: only when stderr is a terminal.
    runtime : taichi_gem.runtime.backend.Runtime, optional
        Recorded in ``run.json`` and the checkpoint (default: the one in force); a
        checkpoint of another precision or backend is not resumed.
    workers : taichi_gem.coupling.shards.Workers, optional
        Shard the cells over its Ray actors (the same result; a checkpoint of any number of
        workers resumes with any other).

    Returns
    -------
    RunSummary
        A coupled step that fails at the bisection floor gives status ``failed`` with the
        one-line reason (the last checkpoint is kept).

    Raises
    ------
    taichi_gem.io.lock.FolderBusy
        Another live run holds ``out``.
    ValueError
        A checkpoint of another scene, precision or backend with ``resume``; bad input.
    taichi_gem.coupling.shards.WorkerLost
        A worker died: one line naming it and the last checkpoint (``run.json`` says
        ``failed``).
    """
    from taichi_gem.io.lock import folder_lock

    with folder_lock(out, command=f"run {Path(scene.source).name}"):
        if workers is None:
            return _run_scene_locked(scene, Path(out), resume, stop_after, progress, runtime)
        from taichi_gem.coupling.shards import WorkerLost  # the optional dependency ray

        try:
            summary = _run_scene_locked(scene, Path(out), resume, stop_after, progress,
                                        runtime, workers)
        except WorkerLost as exc:
            msg = f"{exc}; {_resume_note(Path(out))}"
            _update_status(Path(out), status="failed", message=msg)
            raise WorkerLost(msg) from None
        _update_status(Path(out), trials_stopped_per_worker=workers.last_batch.stopped_apart)
        return summary


def _resume_note(out: Path) -> str:
    """Where a run cut short (a worker lost) goes on from: its last checkpoint."""
    from taichi_gem.io.checkpoint import load_checkpoint

    path = out / "checkpoint.npz"
    if not path.is_file():
        return "no checkpoint was written yet: run it again"
    ck = load_checkpoint(path)
    at = (f"inside load step {ck.step + 1}" if ck.meta.get("partial")
          else f"after load step {ck.step}")
    return f"the last checkpoint is {path} ({at}): continue with --resume (any --workers)"


def _update_status(out: Path, **keys) -> None:
    """``run.json`` (if written) with ``keys`` set: ``status`` and ``message`` of a run
    whose worker died; ``trials_stopped_per_worker``, the failed trials of a sharded run
    whose workers may have stopped apart (``ShardedBatch.stopped_apart``,
    docs/distributed.md)."""
    path = out / "run.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    doc.update(keys, updated=time.strftime("%Y-%m-%dT%H:%M:%S"))
    path.write_text(json.dumps(doc, indent=2) + "\n")


def _run_scene_locked(scene, out: Path, resume, stop_after, progress, runtime,
                      workers=None) -> RunSummary:
    """:func:`run_scene` in the folder ``out``, whose lock this process holds."""
    from tqdm import tqdm

    from taichi_gem.io.checkpoint import check_backend, load_checkpoint, save_checkpoint
    from taichi_gem.coupling.fe2 import CoupledError, advance, equilibrate_initial, step_record
    from taichi_gem.runtime.backend import current_runtime
    from taichi_gem.io.output import SeriesWriter
    from taichi_gem.io.probes import nearest_gauss_point, write_snapshot
    from taichi_gem.coupling.unloading import UnloadingError, next_factor

    runtime = runtime if runtime is not None else current_runtime()
    sv, rs = scene.solver, scene.run
    newton = dict(rtol=sv.rtol, utol=sv.utol, max_iter=sv.max_iter, backtracks=sv.backtracks,
                  max_strain_growth=sv.max_strain_growth, strain_tol=sv.strain_tol)
    ckpt_path = out / "checkpoint.npz"
    if resume:
        ck = load_checkpoint(ckpt_path)  # before the (slow) cell preparation
        if ck.meta.get("fingerprint") != scene.fingerprint:
            raise ValueError(f"{ckpt_path}: the checkpoint belongs to another scene (its mesh, "
                             "cells, loads or path differ); run without --resume")
        if runtime is not None:
            check_backend(ck, ckpt_path, runtime.precision, runtime.resolved_arch)
    problem = build_problem(scene, workers)
    mesh, quad, material, loading = problem.mesh, problem.quad, problem.material, problem.loading
    factors = problem.factors
    unload = scene.path.unload
    out.mkdir(parents=True, exist_ok=True)
    writer = SeriesWriter(out, mesh, quad, gauss=rs.gauss_output)
    gxy = quad.x.reshape(-1, 2)
    probes = {p.name: nearest_gauss_point(gxy, p.x_mm, p.y_mm) for p in scene.probes}
    info = {"scene": str(Path(scene.source).resolve()), "fingerprint": scene.fingerprint,
            "n_gp": int(mesh.n_gp), "n_disks": int(material.batch.n),
            "load_steps": len(factors) - 1, "unload": unload,
            "probes": {k: {"gp": g, "x_mm": float(gxy[g, 0]), "y_mm": float(gxy[g, 1])}
                       for k, g in probes.items()},
            "title": rs.title, "render_steps": list(rs.render_steps), "magnify": rs.magnify,
            "render_fields": list(rs.render_fields), "load_set": _load_set(scene)}
    if workers is not None:
        info["workers"] = workers.n
    top_y = any(bc.set == "top" and bc.component == 1 and bc.value_mm != 0
                for bc in scene.displacements)
    if top_y and all(s_ in mesh.node_sets for s_ in ("top", "bottom", "left", "right")):
        lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
        side = [ld.p_MPa for ld in scene.loads
                if ld.kind == "pressure" and ld.set in ("left", "right") and ld.follow == "constant"]
        info["specimen"] = {"width_mm": float(hi[0] - lo[0]), "height_mm": float(hi[1] - lo[1]),
                            "lateral_MPa": float(side[0]) if side else 0.0}
    if runtime is not None:
        info.update(arch=runtime.arch, resolved_arch=runtime.resolved_arch,
                    precision=runtime.precision)

    def next_target(k, hist):
        """Load factor of step k, or None when the path is done (UnloadingError)."""
        if k < len(factors):
            return float(factors[k])
        if unload is None:
            return None
        rows = np.asarray(hist.load, dtype=np.float64)
        c = len(LOAD_COLUMNS) + 4 * problem.sets.index(unload) + 2
        return next_factor(rows[:, 1], rows[:, c:c + 2], len(factors) - 1,
                           scene.path.unload_steps, scene.path.zero_load_tol)

    def is_last(k, hist):
        try:
            return next_target(k + 1, hist) is None
        except UnloadingError:
            return True  # the next call to next_target reports it

    def commit_outputs(k, lam, result, state, rec, hist):
        """Append the histories, write the step if due; True when it was the last step."""
        hist.load.append(_load_row(problem, k, lam, state.u, result.reactions))
        hist.react.extend(_reaction_rows(problem, k, lam, result.reactions))
        hist.conv.append([rec.step, rec.load_factor, rec.substeps, rec.bisections,
                          rec.iterations, rec.residual, rec.reference, rec.cell_iterations,
                          rec.wall_s, rec.cell_s, rec.rescues])
        last = is_last(k, hist)
        if k % rs.output_every == 0 or last:
            counts = material.batch.contact_counts()
            writer.write(k, state.u, state.strain, state.stress,
                         {"contacts": counts[:, 0], "sliding": counts[:, 1],
                          "broken_bonds": counts[:, 2]})
            hist.written = list(writer.steps)
            for name, g in probes.items():
                write_snapshot(out / "probes" / name / f"step_{k:05d}.npz",
                               material.cell_snapshot(g), gp=g, step=k, load_factor=lam)
        _write_histories(out, problem, hist)
        return last

    last_write = [time.monotonic()]
    carried = [None]  # carry_substep: the first sub-step of the next load step (load factor)
    in_step = [ck.step + 1 if resume else 0]  # the load step the trials belong to
    kept = ck.meta.get("log_rows", {}) if resume else {}  # rows the checkpoint had seen
    trial_rows, trials = _trial_log(out / "trials.csv", resume, kept.get("trials"))
    material.trial_log = lambda rec: trials(in_step[0], rec)
    substep_rows, substep_log = _substep_log(out / "substeps.csv", resume, problem,
                                             kept.get("substeps"))

    def on_substep(k, subs):
        def record(f, res):
            subs.append(res)
            substep_log(k, f, res)
        return record

    def checkpoint(k, lam, state, hist, partial=None):
        """The committed state after load step k, or (``partial``) inside load step k + 1."""
        meta = dict(info, log_rows={"trials": trial_rows.rows, "substeps": substep_rows.rows})
        if carried[0] is not None:
            meta["carry"] = carried[0]
        save_checkpoint(ckpt_path, step=k, load_factor=lam, state=state,
                        cells=material.state_dict(), history=hist.arrays(),
                        meta=meta if partial is None else dict(meta, partial=partial))
        last_write[0] = time.monotonic()

    def mid_step(k, lam, target, hist, t0, c0, r0, subs, before):
        """``on_progress`` of load step k (from ``lam`` to ``target``): a checkpoint of
        the committed sub-step when ``checkpoint_minutes`` have passed since the last one."""
        def on_progress(f, st, size, cuts):
            if time.monotonic() - last_write[0] < 60.0 * rs.checkpoint_minutes:
                return
            partial = {"load_factor": float(f), "target": float(target), "size": float(size),
                       "stage": int(getattr(material, "rescue_stage", -1)),
                       "substeps": before["substeps"] + len(subs),
                       "bisections": before["bisections"] + int(cuts),
                       "iterations": before["iterations"] + sum(r.iterations for r in subs),
                       "wall_s": before["wall_s"] + time.perf_counter() - t0,
                       "cell_s": before["cell_s"] + material.stats.cell_s - c0,
                       "rescues": before["rescues"] + material.stats.rescues - r0}
            checkpoint(k - 1, lam, st, hist, partial)
            status("running", k - 1, lam, f"in load step {k} at load factor {f:.6g} "
                                           "(checkpointed)")
        return on_progress

    def status(st, k, lam, msg=""):
        doc = dict(info, status=st, last_step=int(k), load_factor=float(lam), message=msg,
                   loose_cell_solves=int(material.stats.loose_cells),
                   flowed_cells=int(material.stats.flowed_cells),
                   max_flow_residual=float(material.stats.max_flow_residual),
                   rescues=int(material.stats.rescues),
                   tangent_fallbacks=int(material.stats.tangent_fallbacks),
                   tangent_direct=int(material.stats.tangent_direct),
                   substepped_cells=int(material.stats.substepped_cells),
                   updated=time.strftime("%Y-%m-%dT%H:%M:%S"))
        (out / "run.json").write_text(json.dumps(doc, indent=2) + "\n")

    partial = None
    if resume:
        material.load_state(ck.cells)
        state, k0, lam = ck.state, ck.step, ck.load_factor
        partial = ck.meta.get("partial")  # a load step checkpointed mid-way
        carried[0] = ck.meta.get("carry") if sv.carry_substep else None
        hist = History.from_arrays(ck.history)
        writer.restore(hist.written)
        _write_histories(out, problem, hist)
    else:
        src = Path(scene.source)
        if src.is_file() and src.resolve() != (out / "scene.toml").resolve():
            shutil.copyfile(src, out / "scene.toml")
        hist = History([], [], [], [])
        t0 = time.perf_counter()
        state, res0, _ = equilibrate_initial(mesh, material, loading, quad=quad,
                                             imbalance_tol=sv.initial_imbalance, **newton)
        rec = step_record(0, 0.0, [res0], 0, material, time.perf_counter() - t0,
                          material.stats.cell_s)
        commit_outputs(0, 0.0, res0, state, rec, hist)
        checkpoint(0, 0.0, state, hist)
        k0, lam = 0, 0.0
    status("running", k0, lam)
    n_total = len(factors) - 1 + (scene.path.unload_steps if unload else 0)  # planned
    bar = tqdm(total=n_total, initial=k0, desc=rs.title or Path(scene.source).stem,
               unit="step", file=sys.stderr, disable=(not sys.stderr.isatty()) if progress is None
               else not progress, dynamic_ncols=True)
    done, k = 0, k0
    try:
        while True:
            try:
                target = next_target(k + 1, hist)
            except UnloadingError as exc:
                status("failed", k, lam, str(exc))
                return RunSummary("failed", done, k, lam, str(exc), out)
            if target is None:
                break
            k += 1
            in_step[0] = k
            t0 = time.perf_counter()
            subs = []
            before = dict.fromkeys(("substeps", "bisections", "iterations", "wall_s", "cell_s",
                                    "rescues"), 0)
            start, first = lam, carried[0]
            if partial is not None:  # resume inside load step k where the checkpoint was
                if not np.isclose(partial["target"], target, rtol=1e-12, atol=0.0):
                    raise ValueError(f"{ckpt_path}: the checkpoint is inside a load step to "
                                     f"{partial['target']:.6g}, the scene's step {k} goes to "
                                     f"{target:.6g}; run without --resume")
                before = {key: partial[key] for key in before}
                start, first = float(partial["load_factor"]), float(partial["size"])
                material.escalate_to(int(partial["stage"]))
                partial = None
            c0, r0 = material.stats.cell_s, material.stats.rescues  # after the re-escalation
            try:
                pr = advance(mesh, material, loading, state, start, target, quad=quad,
                             max_bisections=sv.max_bisections, grow=sv.grow, step=k,
                             follow=sv.path_following, on_substep=on_substep(k, subs),
                             origin=lam, first_size=first,
                             on_progress=mid_step(k, lam, target, hist, t0, c0, r0, subs,
                                                  before), **newton)
            except CoupledError as exc:
                status("failed", k - 1, lam, str(exc))
                return RunSummary("failed", done, k - 1, lam, str(exc), out)
            state, lam = pr.state, target
            if sv.carry_substep:  # where the sub-steps had got to, as inside a load step
                carried[0] = pr.next_size
            rec = step_record(k, lam, subs, pr.bisections, material,
                              time.perf_counter() - t0, material.stats.cell_s - c0,
                              rescues=material.stats.rescues - r0)
            rec = replace(rec, substeps=rec.substeps + before["substeps"],
                          bisections=rec.bisections + before["bisections"],
                          iterations=rec.iterations + before["iterations"],
                          wall_s=rec.wall_s + before["wall_s"],
                          cell_s=rec.cell_s + before["cell_s"],
                          rescues=rec.rescues + before["rescues"])
            last = commit_outputs(k, lam, pr.results[-1], state, rec, hist)
            done += 1
            stop = stop_after is not None and done >= stop_after
            if k % rs.checkpoint_every == 0 or last or stop:
                checkpoint(k, lam, state, hist)
            if not last:
                status("running", k, lam)  # run.json tells how far a run (or a killed one) got
            bar.set_postfix_str(f"step {k} lambda={lam:.4g} newton={rec.iterations} "
                                f"|R|={rec.residual:.2e}N sub={rec.substeps} "
                                f"cells={rec.cell_s:.1f}s", refresh=False)
            bar.update(1)
            if stop and not last:
                msg = f"stopped after {done} load steps at step {k}; continue with --resume"
                status("stopped", k, lam, msg)
                return RunSummary("stopped", done, k, lam, msg, out)
    finally:
        bar.close()
    status("finished", k, lam)
    if rs.figures:
        from taichi_gem.pictures.figures import make_figures

        make_figures(out)
    return RunSummary("finished", done, k, lam, "", out)


def run(args) -> int:
    import taichi_gem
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
