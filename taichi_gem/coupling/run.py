"""The run of a scene into its folder: the load path, its outputs, checkpoints and resume.

:func:`run_scene` holds the folder's lock (:func:`taichi_gem.io.lock.folder_lock`) and runs a
:class:`SceneRun`: the initial equilibrium (load step 0), then one coupled load step after
another (:func:`taichi_gem.coupling.fe2.advance`), each followed by its rows in the
histories (:mod:`taichi_gem.io.history`), its fields when due (``output_every``), the probe
cells and a checkpoint (``checkpoint_every``, and mid-step every ``checkpoint_minutes``).
A resumed run reads the checkpoint and continues to the same result as an uninterrupted
one; ``run.json`` says how far a run (or a killed one) got. Files: docs/fe2.md.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from taichi_gem.coupling.fe2 import (TRIAL_COLUMNS, CoupledError, advance, equilibrate_initial,
                                     step_record)
from taichi_gem.coupling.problem import build_problem
from taichi_gem.coupling.unloading import UnloadingError, next_factor
from taichi_gem.io.checkpoint import check_backend, load_checkpoint, save_checkpoint
from taichi_gem.io.history import (LOAD_COLUMNS, History, load_row, reaction_rows,
                                   substep_log, trial_log, write_histories)
from taichi_gem.io.lock import folder_lock
from taichi_gem.io.output import SeriesWriter
from taichi_gem.io.probes import nearest_gauss_point, write_snapshot
from taichi_gem.runtime.backend import current_runtime

__all__ = ["RunSummary", "SceneRun", "run_scene", "resume_note", "update_status"]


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
    out = Path(out)
    with folder_lock(out, command=f"run {Path(scene.source).name}"):
        if workers is None:
            return SceneRun(scene, out, resume, runtime).run(stop_after, progress)
        from taichi_gem.coupling.shards import WorkerLost  # the optional dependency ray

        try:
            summary = SceneRun(scene, out, resume, runtime, workers).run(stop_after, progress)
        except WorkerLost as exc:
            msg = f"{exc}; {resume_note(out)}"
            update_status(out, status="failed", message=msg)
            raise WorkerLost(msg) from None
        update_status(out, trials_stopped_per_worker=workers.last_batch.stopped_apart)
        return summary


def resume_note(out: Path) -> str:
    """Where a run cut short (a worker lost) goes on from: its last checkpoint."""
    path = out / "checkpoint.npz"
    if not path.is_file():
        return "no checkpoint was written yet: run it again"
    ck = load_checkpoint(path)
    at = (f"inside load step {ck.step + 1}" if ck.meta.get("partial")
          else f"after load step {ck.step}")
    return f"the last checkpoint is {path} ({at}): continue with --resume (any --workers)"


def update_status(out: Path, **keys) -> None:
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


def load_set(scene) -> str | None:
    """The node set whose reaction is the run's load parameter: ``[path] unload``, else the
    first set with a non-zero prescribed displacement (None: load control only)."""
    if scene.path.unload is not None:
        return scene.path.unload
    return next((bc.set for bc in scene.displacements if bc.value_mm != 0), None)


# the sums of a load step that a mid-step checkpoint carries (``partial``)
STEP_SUMS = ("substeps", "bisections", "iterations", "wall_s", "cell_s", "rescues")


class SceneRun:
    """One run of a scene in the folder ``out``, whose lock this process holds.

    Building it reads the checkpoint first when resuming (before the slow cell
    preparation), builds the problem (:func:`~taichi_gem.coupling.problem.build_problem`),
    the series writer, the probes, the row logs and the run's description (``run.json``);
    :meth:`run` then walks the load path.

    Attributes
    ----------
    problem : Problem
    hist : History
        The rows of the three histories so far (a checkpoint holds them).
    info : dict
        The run's description, the head of ``run.json`` and of the checkpoint's meta.
    carried : float or None
        ``carry_substep``: the length of the first sub-step of the next load step.
    in_step : int
        The load step the cell trials belong to (``trials.csv``).
    """

    def __init__(self, scene, out: Path, resume: bool, runtime=None, workers=None):
        self.scene, self.out, self.resume = scene, out, resume
        self.runtime = runtime if runtime is not None else current_runtime()
        sv = scene.solver
        self.newton = dict(rtol=sv.rtol, utol=sv.utol, max_iter=sv.max_iter,
                           backtracks=sv.backtracks, max_strain_growth=sv.max_strain_growth,
                           strain_tol=sv.strain_tol)
        self.ckpt_path = out / "checkpoint.npz"
        self.ck = None
        if resume:
            self.ck = ck = load_checkpoint(self.ckpt_path)  # before the cell preparation
            if ck.meta.get("fingerprint") != scene.fingerprint:
                raise ValueError(f"{self.ckpt_path}: the checkpoint belongs to another scene "
                                 "(its mesh, cells, loads or path differ); run without --resume")
            if self.runtime is not None:
                check_backend(ck, self.ckpt_path, self.runtime.precision,
                              self.runtime.resolved_arch)
        self.problem = problem = build_problem(scene, workers)
        self.material = problem.material
        out.mkdir(parents=True, exist_ok=True)
        self.writer = SeriesWriter(out, problem.mesh, problem.quad, gauss=scene.run.gauss_output)
        gxy = problem.quad.x.reshape(-1, 2)
        self.probes = {p.name: nearest_gauss_point(gxy, p.x_mm, p.y_mm) for p in scene.probes}
        self.info = self._describe(gxy, workers)
        self.last_write = time.monotonic()
        self.carried = None
        self.in_step = self.ck.step + 1 if resume else 0
        kept = self.ck.meta.get("log_rows", {}) if resume else {}  # rows the checkpoint saw
        self.trial_rows, trials = trial_log(out / "trials.csv", TRIAL_COLUMNS, resume,
                                            kept.get("trials"))
        self.material.trial_log = lambda rec: trials(self.in_step, rec)
        self.substep_rows, self.substep_log = substep_log(out / "substeps.csv", resume,
                                                          problem, kept.get("substeps"))
        self.hist = History([], [], [], [])

    def _describe(self, gxy, workers) -> dict:
        """The head of ``run.json``: scene, sizes, probes, pictures, specimen, backend."""
        scene, mesh, rs = self.scene, self.problem.mesh, self.scene.run
        info = {"scene": str(Path(scene.source).resolve()), "fingerprint": scene.fingerprint,
                "n_gp": int(mesh.n_gp), "n_disks": int(self.material.batch.n),
                "load_steps": len(self.problem.factors) - 1, "unload": scene.path.unload,
                "probes": {k: {"gp": g, "x_mm": float(gxy[g, 0]), "y_mm": float(gxy[g, 1])}
                           for k, g in self.probes.items()},
                "title": rs.title, "render_steps": list(rs.render_steps), "magnify": rs.magnify,
                "render_fields": list(rs.render_fields), "load_set": load_set(scene)}
        if workers is not None:
            info["workers"] = workers.n
        top_y = any(bc.set == "top" and bc.component == 1 and bc.value_mm != 0
                    for bc in scene.displacements)
        if top_y and all(s_ in mesh.node_sets for s_ in ("top", "bottom", "left", "right")):
            lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
            side = [ld.p_MPa for ld in scene.loads if ld.kind == "pressure"
                    and ld.set in ("left", "right") and ld.follow == "constant"]
            info["specimen"] = {"width_mm": float(hi[0] - lo[0]),
                                "height_mm": float(hi[1] - lo[1]),
                                "lateral_MPa": float(side[0]) if side else 0.0}
        if self.runtime is not None:
            info.update(arch=self.runtime.arch, resolved_arch=self.runtime.resolved_arch,
                        precision=self.runtime.precision)
        return info

    # ------------------------------------------------------------------ the path
    def next_target(self, k) -> float | None:
        """Load factor of step k, or None when the path is done (UnloadingError)."""
        factors, unload = self.problem.factors, self.scene.path.unload
        if k < len(factors):
            return float(factors[k])
        if unload is None:
            return None
        rows = np.asarray(self.hist.load, dtype=np.float64)
        c = len(LOAD_COLUMNS) + 4 * self.problem.sets.index(unload) + 2
        return next_factor(rows[:, 1], rows[:, c:c + 2], len(factors) - 1,
                           self.scene.path.unload_steps, self.scene.path.zero_load_tol)

    def is_last(self, k) -> bool:
        """Whether load step k ends the path."""
        try:
            return self.next_target(k + 1) is None
        except UnloadingError:
            return True  # the next call to next_target reports it

    # ------------------------------------------------------------------ outputs
    def commit_outputs(self, k, lam, result, state, rec) -> bool:
        """Append the histories, write the step if due; True when it was the last step."""
        problem, hist, rs = self.problem, self.hist, self.scene.run
        hist.load.append(load_row(problem, k, lam, state.u, result.reactions))
        hist.react.extend(reaction_rows(problem, k, lam, result.reactions))
        hist.conv.append([rec.step, rec.load_factor, rec.substeps, rec.bisections,
                          rec.iterations, rec.residual, rec.reference, rec.cell_iterations,
                          rec.wall_s, rec.cell_s, rec.rescues])
        last = self.is_last(k)
        if k % rs.output_every == 0 or last:
            counts = self.material.batch.contact_counts()
            self.writer.write(k, state.u, state.strain, state.stress,
                              {"contacts": counts[:, 0], "sliding": counts[:, 1],
                               "broken_bonds": counts[:, 2]})
            hist.written = list(self.writer.steps)
            for name, g in self.probes.items():
                write_snapshot(self.out / "probes" / name / f"step_{k:05d}.npz",
                               self.material.cell_snapshot(g), gp=g, step=k, load_factor=lam)
        write_histories(self.out, problem, hist)
        return last

    def on_substep(self, k, subs):
        """``on_substep`` of load step k: keep the sub-step and log its row."""
        def record(f, res):
            subs.append(res)
            self.substep_log(k, f, res)
        return record

    def checkpoint(self, k, lam, state, partial=None) -> None:
        """The committed state after load step k, or (``partial``) inside load step k + 1."""
        meta = dict(self.info, log_rows={"trials": self.trial_rows.rows,
                                         "substeps": self.substep_rows.rows})
        if self.carried is not None:
            meta["carry"] = self.carried
        save_checkpoint(self.ckpt_path, step=k, load_factor=lam, state=state,
                        cells=self.material.state_dict(), history=self.hist.arrays(),
                        meta=meta if partial is None else dict(meta, partial=partial))
        self.last_write = time.monotonic()

    def mid_step(self, k, lam, target, t0, c0, r0, subs, before):
        """``on_progress`` of load step k (from ``lam`` to ``target``): a checkpoint of
        the committed sub-step when ``checkpoint_minutes`` have passed since the last one."""
        material = self.material

        def on_progress(f, st, size, cuts):
            if time.monotonic() - self.last_write < 60.0 * self.scene.run.checkpoint_minutes:
                return
            partial = {"load_factor": float(f), "target": float(target), "size": float(size),
                       "stage": int(getattr(material, "rescue_stage", -1)),
                       "substeps": before["substeps"] + len(subs),
                       "bisections": before["bisections"] + int(cuts),
                       "iterations": before["iterations"] + sum(r.iterations for r in subs),
                       "wall_s": before["wall_s"] + time.perf_counter() - t0,
                       "cell_s": before["cell_s"] + material.stats.cell_s - c0,
                       "rescues": before["rescues"] + material.stats.rescues - r0}
            self.checkpoint(k - 1, lam, st, partial)
            self.status("running", k - 1, lam, f"in load step {k} at load factor {f:.6g} "
                                                "(checkpointed)")
        return on_progress

    def status(self, st, k, lam, msg="") -> None:
        """Write ``run.json``: the description, the status and the cells' statistics."""
        stats = self.material.stats
        doc = dict(self.info, status=st, last_step=int(k), load_factor=float(lam), message=msg,
                   loose_cell_solves=int(stats.loose_cells),
                   flowed_cells=int(stats.flowed_cells),
                   max_flow_residual=float(stats.max_flow_residual),
                   rescues=int(stats.rescues),
                   tangent_fallbacks=int(stats.tangent_fallbacks),
                   tangent_direct=int(stats.tangent_direct),
                   substepped_cells=int(stats.substepped_cells),
                   updated=time.strftime("%Y-%m-%dT%H:%M:%S"))
        (self.out / "run.json").write_text(json.dumps(doc, indent=2) + "\n")

    # ------------------------------------------------------------------ the run
    def start(self):
        """The state the path starts from: the checkpoint's, or the initial equilibrium
        (load step 0, written and checkpointed). Returns ``(state, k0, lam, partial)``,
        ``partial`` the mid-step checkpoint's dict (None at a load step's end)."""
        p, sv = self.problem, self.scene.solver
        if self.resume:
            ck = self.ck
            self.material.load_state(ck.cells)
            partial = ck.meta.get("partial")  # a load step checkpointed mid-way
            self.carried = ck.meta.get("carry") if sv.carry_substep else None
            self.hist = History.from_arrays(ck.history)
            self.writer.restore(self.hist.written)
            write_histories(self.out, p, self.hist)
            return ck.state, ck.step, ck.load_factor, partial
        src = Path(self.scene.source)
        if src.is_file() and src.resolve() != (self.out / "scene.toml").resolve():
            shutil.copyfile(src, self.out / "scene.toml")
        t0 = time.perf_counter()
        state, res0, _ = equilibrate_initial(p.mesh, self.material, p.loading, quad=p.quad,
                                             imbalance_tol=sv.initial_imbalance, **self.newton)
        rec = step_record(0, 0.0, [res0], 0, self.material, time.perf_counter() - t0,
                          self.material.stats.cell_s)
        self.commit_outputs(0, 0.0, res0, state, rec)
        self.checkpoint(0, 0.0, state)
        return state, 0, 0.0, None

    def load_step(self, k, state, lam, target, partial):
        """Load step k from the committed ``(state, lam)`` to ``target`` (from where a
        mid-step checkpoint ``partial`` left it). Returns ``(state, record, result)``.

        Raises
        ------
        CoupledError
            The step failed at the bisection floor.
        """
        p, sv, material = self.problem, self.scene.solver, self.material
        t0 = time.perf_counter()
        subs = []
        before = dict.fromkeys(STEP_SUMS, 0)
        start, first = lam, self.carried
        if partial is not None:  # resume inside load step k where the checkpoint was
            if not np.isclose(partial["target"], target, rtol=1e-12, atol=0.0):
                raise ValueError(f"{self.ckpt_path}: the checkpoint is inside a load step to "
                                 f"{partial['target']:.6g}, the scene's step {k} goes to "
                                 f"{target:.6g}; run without --resume")
            before = {key: partial[key] for key in before}
            start, first = float(partial["load_factor"]), float(partial["size"])
            material.escalate_to(int(partial["stage"]))
        c0, r0 = material.stats.cell_s, material.stats.rescues  # after the re-escalation
        pr = advance(p.mesh, material, p.loading, state, start, target, quad=p.quad,
                     max_bisections=sv.max_bisections, grow=sv.grow, step=k,
                     follow=sv.path_following, on_substep=self.on_substep(k, subs),
                     origin=lam, first_size=first,
                     on_progress=self.mid_step(k, lam, target, t0, c0, r0, subs, before),
                     **self.newton)
        if sv.carry_substep:  # where the sub-steps had got to, as inside a load step
            self.carried = pr.next_size
        rec = step_record(k, target, subs, pr.bisections, material, time.perf_counter() - t0,
                          material.stats.cell_s - c0, rescues=material.stats.rescues - r0)
        rec = replace(rec, substeps=rec.substeps + before["substeps"],
                      bisections=rec.bisections + before["bisections"],
                      iterations=rec.iterations + before["iterations"],
                      wall_s=rec.wall_s + before["wall_s"],
                      cell_s=rec.cell_s + before["cell_s"],
                      rescues=rec.rescues + before["rescues"])
        return pr.state, rec, pr

    def run(self, stop_after: int | None = None, progress: bool | None = None) -> RunSummary:
        """Walk the load path (see :func:`run_scene`)."""
        scene, rs = self.scene, self.scene.run
        state, k0, lam, partial = self.start()
        self.status("running", k0, lam)
        unload = scene.path.unload
        n_total = len(self.problem.factors) - 1 + (scene.path.unload_steps if unload else 0)
        bar = tqdm(total=n_total, initial=k0, desc=rs.title or Path(scene.source).stem,
                   unit="step", file=sys.stderr,
                   disable=(not sys.stderr.isatty()) if progress is None else not progress,
                   dynamic_ncols=True)
        done, k = 0, k0
        try:
            while True:
                try:
                    target = self.next_target(k + 1)
                except UnloadingError as exc:
                    self.status("failed", k, lam, str(exc))
                    return RunSummary("failed", done, k, lam, str(exc), self.out)
                if target is None:
                    break
                k += 1
                self.in_step = k
                try:
                    state, rec, pr = self.load_step(k, state, lam, target, partial)
                except CoupledError as exc:
                    self.status("failed", k - 1, lam, str(exc))
                    return RunSummary("failed", done, k - 1, lam, str(exc), self.out)
                partial, lam = None, target
                last = self.commit_outputs(k, lam, pr.results[-1], state, rec)
                done += 1
                stop = stop_after is not None and done >= stop_after
                if k % rs.checkpoint_every == 0 or last or stop:
                    self.checkpoint(k, lam, state)
                if not last:
                    self.status("running", k, lam)  # how far a run (or a killed one) got
                bar.set_postfix_str(f"step {k} lambda={lam:.4g} newton={rec.iterations} "
                                    f"|R|={rec.residual:.2e}N sub={rec.substeps} "
                                    f"cells={rec.cell_s:.1f}s", refresh=False)
                bar.update(1)
                if stop and not last:
                    msg = f"stopped after {done} load steps at step {k}; continue with --resume"
                    self.status("stopped", k, lam, msg)
                    return RunSummary("stopped", done, k, lam, msg, self.out)
        finally:
            bar.close()
        self.status("finished", k, lam)
        if rs.figures:
            from taichi_gem.pictures.figures import make_figures  # matplotlib, at the end

            make_figures(self.out)
        return RunSummary("finished", done, k, lam, "", self.out)
