"""The FE2 coupling: a :class:`~taichi_gem.cell.batch.CellBatch` as the macro material point.

One periodic cell per Gauss point (cell ``4*e + g`` is Gauss point ``g`` of element ``e``),
all in one batch. Paper section 3.3, steps (I)-(IV): the macro Newton (``macro.solve_step``)
asks :meth:`CellMaterial.trial` for the homogenised stress (34) and the consistent tangent
of every cell under the strain increment of the load step; the cells are re-solved from
their last committed state with that *total* step strain at every macro iteration (never
accumulating); a load step is committed only when the macro residual and every cell have
converged; a step in which any cell fails is cut in half (``macro.solve_path``) down to a
floor.

Units N, mm, MPa; tension-positive; Voigt ``[11, 22, 12]`` with engineering shear.
See ``docs/fe2.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from taichi_gem.macro import (
    Loads,
    MaterialFailure,
    Quadrature,
    State,
    StepResult,
    assemble_internal_force,
    constrained_dofs,
    external_force,
    initial_state,
    quadrature,
    solve_path,
    solve_step,
)
from taichi_gem.runtime.errors import ERR_ABANDONED, ERR_KRYLOV, ERR_LOOSE, describe
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.batch import CellBatch
from taichi_gem.cell.contacts import voigt_to_tensor
from taichi_gem.cell.tangent import consistent_tangent
from taichi_gem.io.probes import cell_snapshot

__all__ = [
    "CellMaterial",
    "CellStats",
    "CoupledError",
    "StressTraction",
    "StepRecord",
    "step_record",
    "trial_record",
    "force_floor",
    "make_cells",
    "initial_imbalance",
    "equilibrate_initial",
    "advance",
    "run_path",
]

class CoupledError(RuntimeError):
    """A coupled load step failed even at the bisection floor (one-line message)."""


def _failed_and_abandoned(rep) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the cells of a report that failed on their own, and the (C,) mask of
    those abandoned unsolved (``ERR_ABANDONED``: a trial past its allowance, give_up)."""
    left = ~rep.converged & ((rep.error & ERR_ABANDONED) != 0)
    return np.flatnonzero(~rep.converged & ~left), left


def gauss_label(gp: int) -> str:
    """``'gp 5 (element 1, point 1)'`` for Gauss point ``4*e + g``."""
    return f"gp {gp} (element {gp // 4}, point {gp % 4})"


@dataclass
class CellStats:
    """Running totals of the cell work (for the progress line and the benchmark).

    Attributes
    ----------
    trials : int
        Calls of :meth:`CellMaterial.trial`.
    solve_s, tangent_s : float
        Wall time in the equilibrium solves and in the tangent solves, s.
    max_iterations : int
        Largest cell equilibrium iteration count of the last trial.
    failures : int
        Trials that raised :class:`~macro.MaterialFailure`.
    last_failure : str
        Message of the last failure ('' if none).
    tangent_warnings : int
        Trials in which some cell's tangent solve stopped short of its tolerance (the
        tangent is then approximate: Newton slows down but the residual stays exact).
    tangent_fallbacks : int
        Cell tangents (summed over trials) replaced by the cell's committed tangent because
        their condensation solves ended above ``TANGENT_FALLBACK_RELRES`` (or broke down,
        or gave a non-finite value).
    tangent_direct : int
        Cell tangents (summed over trials) whose condensation solves missed the Krylov
        tolerance and were done by a sparse LU of the cell's K_T instead
        (``CellBatch.tangent_direct``, :func:`taichi_gem.cell.tangent.consistent_tangent`).
    loose_cells : int
        Cell solves (summed over trials) accepted at ``tol_stall`` after a stall
        (error bit ``ERR_LOOSE``; see :class:`~taichi_gem.cell.params.SolverSettings`).
    rescues : int
        Times :meth:`CellMaterial.escalate` switched the equilibrium restarts on because a
        macro sub-step had failed at the bisection floor.
    substepped_cells : int
        Cell solves (summed over trials) that cut their step strain into sub-steps
        (``SolverSettings.max_substeps``) after failing at the whole step.
    flowed_cells : int
        Cells of *committed* trials accepted out of balance by the last rescue stage
        (:attr:`CellMaterial.rescue_tol_stall`: a stalled cell whose largest disk residual
        lies above the cells' own ``tol_stall`` but within the rescue's), summed over the
        committed steps: the cell-steps of the result that are not equilibria to
        ``tol_stall``.
    max_flow_residual : float
        The largest disk residual over the mean contact force of those cells (0 if none):
        the stated equilibrium error of the result.
    """

    trials: int = 0
    solve_s: float = 0.0
    tangent_s: float = 0.0
    max_iterations: int = 0
    failures: int = 0
    last_failure: str = ""
    tangent_warnings: int = 0
    tangent_fallbacks: int = 0
    tangent_direct: int = 0
    loose_cells: int = 0
    rescues: int = 0
    substepped_cells: int = 0
    flowed_cells: int = 0
    max_flow_residual: float = 0.0

    @property
    def cell_s(self) -> float:
        """Total time in the cells, s."""
        return self.solve_s + self.tangent_s


# One record per CellMaterial.trial (``trials.csv`` of a run): its number, wall time (s),
# largest step-strain component, whether it gave a state of every cell, the cells that
# failed on their own, were abandoned unsolved, cut their step into sub-steps or were
# accepted loose, the largest cell iteration count, the first failed Gauss point (-1), that
# cell's residual (largest disk residual over its mean contact force; nan if none failed)
# and the largest residual of the cells accepted loose (0 if none); then the cells' Newton
# iterations and matrix-vector products (two per BiCGSTAB iteration of the equilibrium
# solves, sub-steps included) as median and 95th percentile over the cells, the largest
# matrix-vector count, and the seconds of the trial spent in the tangent.
TRIAL_COLUMNS = ("trial", "wall_s", "max_step_strain", "ok", "failed_cells",
                 "abandoned_cells", "substepped_cells", "loose_cells", "max_cell_iterations",
                 "first_failed_gp", "first_failed_residual", "max_loose_residual",
                 "median_cell_iterations", "p95_cell_iterations", "median_cell_matvecs",
                 "p95_cell_matvecs", "max_cell_matvecs", "tangent_s")

# A cell tangent whose condensation solves end above this relative residual is not used
# (CellMaterial.trial falls back to the committed one). Below it the tangent is still a
# good Newton matrix even if it missed tangent_rtol (ERR_KRYLOV, e.g. relres 1e-6), and
# better than the committed one, which lags a whole step.
TANGENT_FALLBACK_RELRES = 1e-3


def trial_record(rep, trial: int, wall_s: float, E_step, ok: bool, tangent_s: float) -> dict:
    """The :data:`TRIAL_COLUMNS` record of one cell trial: its number, wall time (s),
    largest step-strain component, whether it gave every cell a state, and from the cells'
    report ``rep`` the failed, abandoned, sub-stepped and loose cells, the first failure,
    and the cells' Newton iterations and matrix-vector products (median, 95th percentile,
    largest), then the seconds of its tangent (0: none computed)."""
    failed, left = _failed_and_abandoned(rep)
    subs = rep.substeps if rep.substeps is not None else np.ones(len(rep.converged))
    mv = 2 * np.asarray(rep.krylov_iterations)
    loose = (rep.error & ERR_LOOSE) != 0
    return {
        "trial": trial, "wall_s": wall_s,
        "max_step_strain": float(np.abs(E_step).max(initial=0.0)), "ok": int(ok),
        "failed_cells": int(failed.size), "abandoned_cells": int(np.count_nonzero(left)),
        "substepped_cells": int(np.count_nonzero(subs > 1)),
        "loose_cells": int(np.count_nonzero(loose)),
        "max_cell_iterations": int(np.max(rep.iterations, initial=0)),
        "first_failed_gp": int(failed[0]) if failed.size else -1,
        "first_failed_residual": float(rep.residual[failed[0]]) if failed.size else np.nan,
        "max_loose_residual": float(np.max(rep.residual[loose], initial=0.0)),
        "median_cell_iterations": float(np.median(rep.iterations)),
        "p95_cell_iterations": float(np.percentile(rep.iterations, 95)),
        "median_cell_matvecs": float(np.median(mv)),
        "p95_cell_matvecs": float(np.percentile(mv, 95)),
        "max_cell_matvecs": int(np.max(mv, initial=0)),
        "tangent_s": tangent_s}


class CellMaterial:
    """The macro :class:`~macro.MaterialPoint` protocol over a batch of cells.

    Parameters
    ----------
    batch : CellBatch
        One cell per Gauss point, in Gauss-point order (``n_gp = batch.C``).
    prepare : bool
        Equilibrate every cell at zero strain and commit (default). A packing prepared at a
        confining pressure p then gives its initial stress ``Sigma0 ~ -p I`` at E = 0.
        Pass False when the batch is already committed (e.g. restored from a checkpoint).
    rescue_restarts : int
        Equilibrium restarts (``SolverSettings.max_restarts``) that :meth:`escalate` grants
        the cells when a macro sub-step has failed at the bisection floor (0: none).
    rescue_substeps : int
        Cell sub-steps (``SolverSettings.max_substeps``) that :meth:`escalate` grants
        (1: none). With both at their "none" the rescue is off.
    rescue_tol_stall : float
        The last stage of the rescue (0: none): a stalled cell is accepted when its largest
        disk residual is within this fraction of its mean contact force
        (``SolverSettings.tol_stall`` raised to it), flagged ``ERR_LOOSE`` and counted in
        :attr:`CellStats.flowed_cells` / ``max_flow_residual`` once committed. For a cell
        that has no equilibrium within reach of its committed state at any strain step
        (a force chain collapsing in a shear band): it is let flow, out of balance by at
        most this much, instead of ending the run.

    Attributes
    ----------
    n_gp : int
    stress0 : (n_gp, 3) array
        Stress of the prepared cells at E = 0, MPa (tension-positive, Voigt).
    committed_stress : (n_gp, 3) array
        Stress of the last committed state, MPa.
    committed_tangent : (n_gp, 3, 3) array or None
        Tangent of the last committed state, MPa (None before the first commit): the
        fallback of a cell whose tangent solve fails in a trial.
    last_report : StepReport or None
        The cell report of the last trial.
    trial_log : callable or None
        ``trial_log(record)`` after every :meth:`trial`, the record a dict of
        :data:`TRIAL_COLUMNS` (None: no log).
    stats : CellStats

    Raises
    ------
    ValueError
        If a cell does not reach equilibrium at zero strain (names the Gauss points).
    """

    def __init__(self, batch, *, prepare: bool = True, rescue_restarts: int = 10,
                 rescue_substeps: int = 8, rescue_tol_stall: float = 0.0):
        self.batch = batch
        self.n_gp = int(batch.C)
        self.rescue_restarts = int(rescue_restarts)
        self.rescue_substeps = int(rescue_substeps)
        self.rescue_tol_stall = float(rescue_tol_stall)
        self._stage = -1  # the rescue stage in force (escalate)
        self.stats = CellStats()
        self.last_report = None
        self._trial_stress: np.ndarray | None = None
        self.trial_log = None  # callable(record) after every trial (see trial)
        self._last_tangent_s = 0.0  # the last trial's tangent time (trial log)
        self._trial_tangent: np.ndarray | None = None
        self._last_tangent: np.ndarray | None = None  # the last tangent computed
        self._pending = None  # (E_step, t0) of the trial whose record is not logged yet
        self.committed_tangent: np.ndarray | None = None
        if prepare:
            rep = self.solve_cells(np.zeros((2, 2)))
            if not rep.all_converged:
                bad = np.flatnonzero(~rep.converged)
                raise ValueError(
                    f"{bad.size} of {self.n_gp} cells do not reach equilibrium at zero strain "
                    f"(first: {gauss_label(int(bad[0]))}, residual {rep.residual[bad[0]]:.3g}): "
                    "not an equilibrated packing"
                )
            batch.commit()
        self.stress0 = batch.stress_voigt()
        self.committed_stress = self.stress0.copy()

    # ----------------------------------------------------------------- protocol
    def trial(self, E_step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Re-solve every cell from its committed state under the step strain ``E_step``
        and compute their tangent: :meth:`trial_stress` then :meth:`trial_tangent`."""
        stress = self.trial_stress(E_step)
        return stress, self.trial_tangent()

    def trial_stress(self, E_step: np.ndarray) -> np.ndarray:
        """Re-solve every cell from its committed state under the step strain ``E_step``,
        without the tangent (the lazy half of the protocol, :mod:`taichi_gem.macro.newton`).

        Parameters
        ----------
        E_step : (n_gp, 3) array
            Strain increment of the load step (Voigt, engineering shear), from the
            committed state: the total increment, never a Newton correction.

        Returns
        -------
        stress : (n_gp, 3) array
            Homogenised stress (34), MPa, tension-positive.

        Raises
        ------
        MaterialFailure
            When any cell does not reach equilibrium (or gives a non-finite stress); the
            message names the Gauss points, residuals and error bits.

        A :data:`TRIAL_COLUMNS` record of the trial goes to :attr:`trial_log` (if set) once
        the trial is over: at its tangent, or at the next trial, commit or revert.
        """
        self._flush_log()
        E_step = np.asarray(E_step, dtype=np.float64)
        if E_step.shape != (self.n_gp, 3):
            raise ValueError(f"E_step must have shape {(self.n_gp, 3)}, got {E_step.shape}")
        b = self.batch
        self.stats.trials += 1
        t0 = time.perf_counter()
        self._last_tangent_s = 0.0
        self._trial_stress = self._trial_tangent = None
        rep = self.solve_cells(voigt_to_tensor(E_step), give_up=0)  # one failure fails the trial
        self.stats.solve_s += time.perf_counter() - t0
        self.last_report = rep
        self._pending = (E_step, t0)
        self.stats.max_iterations = int(np.max(rep.iterations, initial=0))
        if rep.substeps is not None:
            self.stats.substepped_cells += int(np.count_nonzero(rep.substeps > 1))
        if not rep.all_converged:
            self._fail(self._failure_message(rep, E_step))
        self.stats.loose_cells += int(np.count_nonzero(rep.error & ERR_LOOSE))
        stress = b.stress_voigt()
        if not np.all(np.isfinite(stress)):
            gp = int(np.flatnonzero(~np.isfinite(stress).all(1))[0])
            self._fail(f"non-finite stress at {gauss_label(gp)}")
        self._trial_stress = stress
        return stress

    def trial_tangent(self) -> np.ndarray:
        """(n_gp, 3, 3) consistent tangent dSigma/dE of the last :meth:`trial_stress`, MPa,
        by static condensation; a cell whose condensation solves fail gets its committed
        tangent (``TANGENT_FALLBACK_RELRES``).

        Raises
        ------
        MaterialFailure
            When a tangent is non-finite and there is no committed one to fall back on.
        """
        if self._trial_stress is None:
            raise RuntimeError("trial_tangent needs a trial_stress that succeeded")
        b = self.batch
        t1 = time.perf_counter()
        tangent = self.cells_tangent()
        self._last_tangent_s = time.perf_counter() - t1
        self.stats.tangent_s += self._last_tangent_s
        if np.any(b.err_np & ERR_KRYLOV):
            self.stats.tangent_warnings += 1
        self.stats.tangent_direct += int(np.count_nonzero(b.tangent_direct))
        failed = (~(b.tangent_relres <= TANGENT_FALLBACK_RELRES)
                  | ~np.isfinite(tangent).all((1, 2)))
        if failed.any() and self.committed_tangent is not None:
            # a condensation solve that did not converge (float32, a near-mechanism) can
            # return anything, up to 1e16 (measured): a quasi-Newton iteration with the
            # cell's committed tangent instead; the stress, hence the residual, is exact
            tangent = np.where(failed[:, None, None], self.committed_tangent, tangent)
            self.stats.tangent_fallbacks += int(np.count_nonzero(failed))
        if not np.all(np.isfinite(tangent)):
            gp = int(np.flatnonzero(~np.isfinite(tangent).all((1, 2)))[0])
            self._fail(f"non-finite stress or tangent at {gauss_label(gp)}")
        self._trial_tangent = self._last_tangent = tangent
        self._flush_log()
        return tangent

    def _fail(self, message: str) -> None:
        """Count a failed trial, log it and raise :class:`MaterialFailure`."""
        self.stats.failures += 1
        self.stats.last_failure = message
        self._flush_log(ok=False)
        raise MaterialFailure(message)

    def _flush_log(self, ok: bool = True) -> None:
        """Hand the pending trial's record to :attr:`trial_log` (if any)."""
        if self._pending is None:
            return
        E_step, t0 = self._pending
        self._pending = None
        self._log_trial(E_step, t0, ok)

    def _log_trial(self, E_step, t0, ok: bool) -> None:
        if self.trial_log is None or self.last_report is None:
            return
        self.trial_log(trial_record(self.last_report, self.stats.trials,
                                    time.perf_counter() - t0, E_step, ok,
                                    self._last_tangent_s))

    def solve_cells(self, dE, give_up=None):
        """The cells' equilibrium under the step strain ``dE`` (:func:`taichi_gem.cell.solver.solve_step`) with
        the retries of the rescue stage in force (:attr:`retry_policy`); the one place a
        trial solves them (:class:`~taichi_gem.coupling.shards.ShardedMaterial`
        fans it out to its workers)."""
        return cell_solver.solve_step(self.batch, dE, give_up=give_up,
                                      retry=self.retry_policy)

    def cells_tangent(self) -> np.ndarray:
        """(n_gp, 3, 3) consistent tangent of the cells' converged trial, MPa
        (:func:`taichi_gem.cell.tangent.consistent_tangent`)."""
        return consistent_tangent(self.batch)

    def cell_snapshot(self, gp: int) -> dict:
        """The state of the cell of Gauss point ``gp``
        (:func:`taichi_gem.io.probes.cell_snapshot`)."""
        return cell_snapshot(self.batch, gp)

    def commit(self) -> None:
        """Commit every cell's last trial (records broken bonds). A trial committed
        without its tangent (:meth:`trial_stress` alone) keeps the last tangent computed
        as the committed one (the fallback of a failed cell tangent)."""
        self._flush_log()
        self.batch.commit()
        if self._trial_stress is not None:
            self.committed_stress = self._trial_stress
            self.committed_tangent = (self._trial_tangent if self._trial_tangent is not None
                                      else self._last_tangent)
            self._count_flowed(self.last_report)
        self._trial_stress = self._trial_tangent = None
        self._last_tangent = self.committed_tangent

    def revert(self) -> None:
        """Discard every cell's trial (and the tangents computed since the last commit)."""
        self._flush_log()
        self.batch.revert()
        self._trial_stress = self._trial_tangent = None
        self._last_tangent = self.committed_tangent

    def _count_flowed(self, rep) -> None:
        """Add the cells of the committed trial ``rep`` accepted above the cells' own
        ``tol_stall`` (by the rescue's) to :attr:`CellStats.flowed_cells`."""
        flowed = ((rep.error & ERR_LOOSE) != 0) & (rep.residual > self.own_settings.tol_stall)
        self.stats.flowed_cells += int(np.count_nonzero(flowed))
        self.stats.max_flow_residual = max(self.stats.max_flow_residual,
                                           float(np.max(rep.residual[flowed], initial=0.0)))

    @property
    def own_settings(self):
        """The batch's solver settings (the rescue never changes them: it passes raised
        retries to the trials, :attr:`retry_policy`)."""
        return self.batch.settings

    # ----------------------------------------------------------------- rescue
    def _stages(self) -> tuple:
        """The retries of the batch settings and of the three rescue stages."""
        base = cell_solver.RetryPolicy.of(self.batch.settings)
        sub = replace(base, max_substeps=max(base.max_substeps, self.rescue_substeps))
        rst = replace(sub, max_restarts=max(base.max_restarts, self.rescue_restarts))
        flow = replace(rst, tol_stall=max(base.tol_stall, self.rescue_tol_stall))
        return base, sub, rst, flow

    @property
    def retry_policy(self):
        """The :class:`~taichi_gem.cell.solver.RetryPolicy` a trial passes to the cells:
        the batch settings' outside the rescue, the stage's (:meth:`escalate`) inside it."""
        return self._stages()[self._stage + 1]

    def escalate(self) -> bool:
        """The last resort of a macro sub-step at the bisection floor (``on_floor`` of
        :func:`macro.solve_path`), in stages for the rest of the load step, each called by
        a failure at the floor: first every cell gets ``rescue_substeps`` sub-steps (a cell
        that fails its step is re-solved alone along it in smaller steps: the path through
        a bond cascade, without the over-breaking of restarts), then ``rescue_restarts``
        equilibrium restarts as well (in sub-steps at the floor size: a cell whose
        arrangement collapses, e.g. a buckling force chain at a tiny strain, is followed
        through the collapse), then ``rescue_tol_stall`` as well (a stalled cell within
        that residual is accepted out of balance: it flows). A stage that grants nothing
        new (1 sub-step, 0 restarts, a tolerance not above ``tol_stall``) is skipped. The
        stage is a policy the trials pass to the cells (:attr:`retry_policy`); the batch
        settings stay the user's.

        Both are off in ordinary sub-steps because a sub-stepped or restarted trial costs
        more solves, and bisection gets through most stalls more cheaply
        (docs/cell_solver.md). Call :meth:`relax` at the end of the load step.

        Returns
        -------
        bool
            True if a stage was switched on now; False when there is none left: the
            sub-step must then fail.
        """
        stages = self._stages()
        for k in range(self._stage + 1, len(stages) - 1):
            if stages[k + 1] in (stages[0], stages[self._stage + 1]):
                continue  # this stage grants nothing new
            self._stage = k
            self.stats.rescues += 1
            return True
        return False

    @property
    def rescue_stage(self) -> int:
        """The :meth:`escalate` stage in force: -1 none, 0 sub-steps, 1 restarts too,
        2 the rescue's ``tol_stall`` too."""
        return self._stage

    def escalate_to(self, stage: int) -> None:
        """Escalate until :attr:`rescue_stage` is at least ``stage`` (a load step resumed
        mid-way, in the rescue it had reached)."""
        while self._stage < int(stage) and self.escalate():
            pass

    def relax(self) -> None:
        """End the rescue (no-op if not escalated): the trials get the settings' retries."""
        self._stage = -1

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """Committed state of every cell (``CellBatch.state_dict``) plus the stresses."""
        out = dict(self.batch.state_dict())
        out["fe2_stress0"] = self.stress0.copy()
        out["fe2_committed_stress"] = self.committed_stress.copy()
        if self.committed_tangent is not None:
            out["fe2_committed_tangent"] = self.committed_tangent.copy()
        out["fe2_flow"] = np.array([self.stats.flowed_cells, self.stats.max_flow_residual])
        return out

    def load_state(self, state: dict) -> None:
        """Restore a :meth:`state_dict` into a batch built from the same packings."""
        d = dict(state)
        self.stress0 = np.array(d.pop("fe2_stress0"), dtype=np.float64)
        self.committed_stress = np.array(d.pop("fe2_committed_stress"), dtype=np.float64)
        tangent = d.pop("fe2_committed_tangent", None)  # absent in older checkpoints
        self.committed_tangent = None if tangent is None else np.array(tangent, np.float64)
        flow = d.pop("fe2_flow", None)  # absent in older checkpoints
        if flow is not None:  # what the result's committed steps owe to the rescue's tol
            self.stats.flowed_cells = int(flow[0])
            self.stats.max_flow_residual = float(flow[1])
        self.batch.load_state(d)
        self._trial_stress = self._trial_tangent = None
        self._last_tangent = self.committed_tangent

    # ----------------------------------------------------------------- helpers
    def _failure_message(self, rep, E_step, show: int = 4) -> str:
        bad, left = _failed_and_abandoned(rep)
        parts = [f"{gauss_label(int(c))}: residual {rep.residual[c]:.3g} after "
                 f"{int(rep.iterations[c])} iterations, bits {describe(rep.error[c])}"
                 for c in bad[:show]]
        more = f"; and {bad.size - show} more" if bad.size > show else ""
        n_left = int(np.count_nonzero(left))
        if n_left:
            more += f" ({n_left} more abandoned unsolved)"
        return (f"cells at {bad.size} of {self.n_gp} Gauss points did not reach equilibrium "
                f"(|E_step| up to {np.abs(E_step).max():.3g}): " + "; ".join(parts) + more)


def make_cells(packings, n_gp: int, params, settings, *, bonds: str = "none",
               bond_spread: float = 0.0, seed: int = 0,
               rescue_restarts: int = 10, rescue_substeps: int = 8,
               rescue_tol_stall: float = 0.0, workers=None) -> CellMaterial:
    """Build the batch of one cell per Gauss point and prepare it (equilibrate, bond).

    Parameters
    ----------
    packings : Packing or sequence of Packing
        One packing for every Gauss point, or one per Gauss point.
    n_gp : int
    params : ContactParams
    settings : SolverSettings
    bonds : {"none", "initial", "initial_stress_free"}
        ``initial``: bond every touching pair of the equilibrated cell with the strengths of
        ``params`` (overlap zero at contact: the cell keeps its prestress);
        ``initial_stress_free``: the same with the overlap at bonding as the bond's zero,
        so the cell becomes stress free (the bending example's "prepared at 0.1 MPa, then
        that stress removed").
    bond_spread : float
        Random strength factors uniform in ``[1 - s, 1 + s]`` per contact (0: all equal).
    seed : int
        Seed of those factors.
    rescue_restarts, rescue_substeps : int
    rescue_tol_stall : float
        :attr:`CellMaterial.rescue_restarts`, ``rescue_substeps``, ``rescue_tol_stall``
        (granted at the bisection floor).
    workers : taichi_gem.coupling.shards.Workers, optional
        Where the cells live: None, in this process (a ``CellBatch``); a pool of Ray
        workers, sharded over them (its ``batch`` and ``material``: a ``ShardedMaterial``,
        the same numbers).

    Returns
    -------
    CellMaterial
        Prepared and committed.
    """

    if not isinstance(packings, (list, tuple)):
        packings = [packings] * n_gp
    if len(packings) != n_gp:
        raise ValueError(f"{len(packings)} packings for {n_gp} Gauss points")
    if bonds not in ("none", "initial", "initial_stress_free"):
        raise ValueError(f"bonds must be none, initial or initial_stress_free, got {bonds!r}")
    want_bonds = bonds != "none"
    if want_bonds and not params.cohesive:
        raise ValueError("bonds requested but the bond strengths cn_MPa and ct_MPa are both 0")
    new_batch, new_material = ((CellBatch, CellMaterial) if workers is None
                               else (workers.batch, workers.material))
    batch = new_batch(list(packings), params, settings, bonds=want_bonds or None)
    rescue = dict(rescue_restarts=rescue_restarts, rescue_substeps=rescue_substeps,
                  rescue_tol_stall=rescue_tol_stall)
    material = new_material(batch, prepare=True, **rescue)
    if want_bonds:
        factors = None
        if bond_spread > 0:
            rng = np.random.default_rng(seed)
            factors = rng.uniform(1 - bond_spread, 1 + bond_spread, batch.n * batch.M)
        batch.bond_initial_contacts(factors=factors,
                                    zero_at_bonding=(bonds == "initial_stress_free"))
        material = new_material(batch, prepare=True, **rescue)
    return material


# --------------------------------------------------------------------------- loads
@dataclass(frozen=True, eq=False)
class StressTraction:
    """The traction ``Sigma . n`` of a constant stress on an edge set (duck-types a load).

    With ``Sigma`` the cells' initial stress, this is the boundary traction that keeps a
    prestressed specimen in equilibrium at step 0.

    Attributes
    ----------
    edges : str or (k, 2) int array
    sigma : (3,) array
        Voigt stress [S11, S22, S12], MPa, tension-positive.
    """

    edges: object
    sigma: np.ndarray

    def scaled(self, factor: float) -> "StressTraction":
        return StressTraction(self.edges, factor * np.asarray(self.sigma, dtype=np.float64))

    def traction(self, x: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """``Sigma n`` at points ``x`` (q, 2) with outward normals (q, 2), MPa."""
        s = np.asarray(self.sigma, dtype=np.float64)
        S = np.array([[s[0], s[2]], [s[2], s[1]]])
        return normal @ S.T


def initial_imbalance(mesh, quad: Quadrature, state: State, loads: Loads,
                      thickness: float = 1.0) -> tuple[float, float]:
    """Out-of-balance force of a state under the loads, and the reference force.

    Returns
    -------
    residual : float
        ``|R_f|`` with ``R = f_int(Sigma) - f_ext`` on the free dofs, N.
    reference : float
        ``|f_ext + r|`` (r the reactions at the constrained dofs), N; at least 1e-300.
    """
    fixed, _ = constrained_dofs(mesh, loads.dirichlet)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    f_ext = external_force(mesh, quad, loads, thickness)
    R = assemble_internal_force(quad, state.stress, thickness) - f_ext
    r = np.zeros_like(R)
    r[fixed] = R[fixed]
    return float(np.linalg.norm(R[free])), max(float(np.linalg.norm(f_ext + r)), 1e-300)


# --------------------------------------------------------------------------- driving
@dataclass(frozen=True)
class StepRecord:
    """One committed load step of the path (the unit of output and checkpoints).

    Attributes
    ----------
    step : int
        Load step number (0 is the initial equilibrium).
    load_factor : float
    substeps : int
        Committed sub-steps (1 without bisection).
    bisections : int
    iterations : int
        Macro Newton iterations summed over the sub-steps.
    residual : float
        Final macro residual |R_f|, N.
    reference : float
        Its reference force, N.
    cell_iterations : int
        Largest cell equilibrium iteration count in the final trial.
    wall_s, cell_s : float
        Wall time of the step and the part spent in the cells, s.
    rescues : int
        Sub-steps of this step that needed the rescue at the bisection floor
        (:meth:`CellMaterial.escalate`).
    """

    step: int
    load_factor: float
    substeps: int
    bisections: int
    iterations: int
    residual: float
    reference: float
    cell_iterations: int
    wall_s: float
    cell_s: float
    rescues: int = 0


def equilibrate_initial(mesh, material, loading: Callable[[float], Loads], *,
                        quad: Quadrature | None = None, imbalance_tol: float = 0.05,
                        thickness: float = 1.0, **newton) -> tuple[State, StepResult, float]:
    """Step 0: the prepared cells' stress against the loads at load factor 0.

    The committed state ``u = 0, Sigma = Sigma0`` is checked first: its out-of-balance
    force must not exceed ``imbalance_tol`` of the reference force (this catches a
    prestressed specimen without the matching confining pressure); then one Newton step at
    load factor 0 removes the remainder (e.g. the small deviatoric part of a real packing's
    stress) and is committed.

    Returns
    -------
    state : State
        Committed state after step 0.
    result : StepResult
    imbalance : float
        Relative out-of-balance force before step 0.

    Raises
    ------
    ValueError
        If the initial imbalance is too large (one line, with the numbers).
    CoupledError
        If step 0 does not converge.
    """
    quad = quadrature(mesh) if quad is None else quad
    newton = with_force_floor(mesh, material, newton)
    state = initial_state(mesh, material, quad)
    loads = loading(0.0)
    res, ref = initial_imbalance(mesh, quad, state, loads, thickness)
    mean_f = float(np.abs(external_force(mesh, quad, loads, thickness)).sum())
    scale = max(ref, mean_f, imbalance_floor(mesh, material), 1e-300)
    rel = res / scale if res > 1e-12 * max(scale, 1.0) else 0.0
    if rel > imbalance_tol:
        s0 = np.mean(getattr(material, "stress0", state.stress), axis=0)
        raise ValueError(
            f"the initial stress is not in equilibrium with the loads at load factor 0: "
            f"|R| = {res:.4g} N is {rel:.3g} of the reference {scale:.4g} N (allowed "
            f"{imbalance_tol:g}); mean cell stress Sigma0 = [{s0[0]:.4g}, {s0[1]:.4g}, "
            f"{s0[2]:.4g}] MPa: apply the matching confining pressure (or a cell_traction) "
            f"on the free boundaries"
        )
    rtol, atol = newton.get("rtol", 1e-8), newton.get("atol", 1e-12)
    if res <= rtol * max(ref, atol):  # already in equilibrium: nothing to solve
        fixed, _ = constrained_dofs(mesh, loads.dirichlet)
        f_ext = external_force(mesh, quad, loads, thickness)
        r = np.zeros(mesh.n_dofs)
        r[fixed] = (assemble_internal_force(quad, state.stress, thickness) - f_ext)[fixed]
        return state, StepResult(True, state, r, f_ext, 0, (res,), max(ref, atol),
                                 "initial state in equilibrium", 0.0), rel
    result = solve_step(mesh, material, state, loads, quad=quad, thickness=thickness, **newton)
    if not result.converged:
        material.revert()
        raise CoupledError(f"step 0 (initial equilibrium) did not converge: {result.message}")
    material.commit()
    return result.state, replace(result, load_factor=0.0), rel


def advance(mesh, material, loading: Callable[[float], Loads], state: State, start: float,
            target: float, *, quad: Quadrature | None = None, max_bisections: int = 6,
            grow: float = 2.0, on_substep=None, step: int | None = None, follow: int = 0,
            origin: float | None = None, first_size: float | None = None, on_progress=None,
            **newton):
    """One load step ``start -> target`` with automatic bisection (``macro.solve_path``).

    Parameters
    ----------
    max_bisections : int
        Floor of the sub-step: ``|target - start| / 2**max_bisections``. A sub-step that
        fails there gets one more try with the material's rescue
        (:meth:`CellMaterial.escalate`: equilibrium restarts in the cells, for the rest of
        this load step) before the step fails.
    on_substep : callable, optional
        ``on_substep(load_factor, StepResult)`` after every committed sub-step.
    step : int, optional
        Load step number, for the error message.
    follow : int
        Path following past a snap-back (``macro.solve_path``, :mod:`taichi_gem.macro.control`): at
        the floor, up to this many sub-steps under indirect displacement control of the
        Gauss point that softened most, before the rescue. 0: off.
    origin : float, optional
        Load factor where the load step began (default ``start``): the floor is measured on
        ``|target - origin|``, so a step resumed at ``start`` mid-way keeps its floor.
    first_size, on_progress
        Where to resume a load step and how to learn where to (``macro.solve_path``):
        ``on_progress(load_factor, state, next_size, bisections)`` after every committed
        sub-step short of ``target``.
    **newton
        ``rtol``, ``utol``, ``atol``, ``uatol``, ``max_iter``, ``thickness``.

    Returns
    -------
    PathResult
        ``results[-1]`` is the final sub-step; ``substeps`` every committed sub-step;
        ``state`` the committed state at ``target``.

    Raises
    ------
    CoupledError
        One line: the load step, the load factor reached, the floor, the last residual and
        why (for a cell failure: which Gauss points).
    """
    quad = quadrature(mesh) if quad is None else quad
    newton = with_force_floor(mesh, material, newton)
    span = float(target) - float(start if origin is None else origin)
    floor = abs(span) / 2.0 ** int(max_bisections) if span != 0 else None
    try:
        return solve_path(mesh, material, loading, [float(target)], state=state,
                          start=float(start), min_step=floor, grow=grow, callback=on_substep,
                          on_floor=getattr(material, "escalate", None), quad=quad,
                          follow=follow, first_size=first_size, on_progress=on_progress,
                          **newton)
    except RuntimeError as exc:
        msg = str(exc)
        at = msg.find("failed at")
        where = f"load step {step} " if step is not None else "load step "
        raise CoupledError(f"{where}({float(start):.6g} -> {float(target):.6g}) "
                           f"{msg[at:] if at >= 0 else msg}") from None
    finally:
        if hasattr(material, "relax"):
            material.relax()  # the rescue lasts one load step


def run_path(mesh, material, loading: Callable[[float], Loads], factors: Sequence[float], *,
             state: State | None = None, first_step: int = 1, start: float = 0.0,
             quad: Quadrature | None = None, max_bisections: int = 6, grow: float = 2.0,
             imbalance_tol: float = 0.05, on_step=None,
             **newton) -> tuple[State, list[StepRecord]]:
    """Walk load factors ``factors[first_step:]``, one :func:`advance` per entry.

    ``factors[0]`` is the initial state's load factor; ``state`` (default: step 0 by
    :func:`equilibrate_initial`) is the committed state at ``factors[first_step - 1]`` (or
    ``start``). ``on_step(record, result, state)`` is called after every committed load
    step (write output, checkpoints, progress). ``imbalance_tol`` is passed to
    :func:`equilibrate_initial`, the other keywords to :func:`advance`.

    Returns
    -------
    state : State
        Final committed state.
    records : list of StepRecord
        One per load step run here.
    """
    quad = quadrature(mesh) if quad is None else quad
    newton = with_force_floor(mesh, material, newton)
    records = []
    if state is None:
        t0 = time.perf_counter()
        c0 = _cell_time(material)
        state, res0, _ = equilibrate_initial(mesh, material, loading, quad=quad,
                                             imbalance_tol=imbalance_tol, **newton)
        rec = step_record(0, 0.0, [res0], 0, material, time.perf_counter() - t0,
                          _cell_time(material) - c0)
        records.append(rec)
        if on_step is not None:
            on_step(rec, res0, state)
        lam = float(factors[0])
    else:
        lam = float(factors[first_step - 1]) if first_step > 0 else float(start)
    for k in range(first_step, len(factors)):
        t0 = time.perf_counter()
        c0, r0 = _cell_time(material), _rescues(material)
        subs = []
        pr = advance(mesh, material, loading, state, lam, factors[k], quad=quad,
                     max_bisections=max_bisections, grow=grow, step=k,
                     on_substep=lambda f, r: subs.append(r), **newton)
        state, lam = pr.state, float(factors[k])
        rec = step_record(k, lam, subs, pr.bisections, material, time.perf_counter() - t0,
                          _cell_time(material) - c0, _rescues(material) - r0)
        records.append(rec)
        if on_step is not None:
            on_step(rec, pr.results[-1], state)
    return state, records


def force_floor(mesh, material) -> float:
    """Absolute residual floor of the macro Newton, N: ``100 eps kn_max L`` with ``L`` the
    mesh size (the rounding noise of cell forces, summed over the mesh), so that a
    stress-free, unloaded state counts as converged; 0 for a material without cells."""
    batch = getattr(material, "batch", None)
    if batch is None:
        return 0.0
    eps = float(np.finfo(batch.npf).eps)
    return 100 * eps * float(np.max(batch.kn_np)) * float(np.ptp(mesh.nodes, axis=0).max())


IMBALANCE_STRAIN = 1e-6  # the stress floor of the step-0 check, as a strain times kn


def imbalance_floor(mesh, material) -> float:
    """Force scale below which a step-0 imbalance is not a missing load, N: the boundary
    force ``1e-6 kn_max L`` of a stress of 1e-6 times the contact stiffness (N/mm of
    thickness, i.e. MPa mm) over the mesh size L. A stress-free bonded cell (the bending
    example) keeps a rounding stress of ~1e-6 of its preparation pressure: far below this;
    a prestress of 0.2 MPa without its confining pressure is far above."""
    batch = getattr(material, "batch", None)
    if batch is None:
        return 0.0
    return IMBALANCE_STRAIN * float(np.max(batch.kn_np)) * float(np.ptp(mesh.nodes, axis=0).max())


def displacement_floor(mesh, material) -> float:
    """Absolute displacement floor of the macro Newton, mm: ``100 eps L``, the
    displacement that the cells' force floor (:func:`force_floor`) leaves unresolved
    (a stress noise of ~100 eps kn is a strain noise of ~100 eps); never below
    macro's default ``1e-12 L``. It matters in float32 (1.2e-5 L): there the relative
    correction test alone can never be met at a step that stays near u = 0 (measured:
    step 0 of the reduced biaxial iterated to ``max_iter``); 0 without cells."""
    batch = getattr(material, "batch", None)
    if batch is None:
        return 0.0
    L = float(np.ptp(mesh.nodes, axis=0).max())
    return max(100 * float(np.finfo(batch.npf).eps), 1e-12) * L


def with_force_floor(mesh, material, newton: dict) -> dict:
    """``newton`` with ``atol`` set so that ``rtol * atol`` is :func:`force_floor` and
    ``uatol`` to :func:`displacement_floor` (unless given). ``macro.solve_step`` accepts
    ``|R| <= rtol * max(ref, atol)`` and ``|du| <= max(utol * |u|, uatol)``."""
    newton = dict(newton)
    if newton.get("atol") is None:
        floor = force_floor(mesh, material)
        if floor > 0:
            newton["atol"] = floor / newton.get("rtol", 1e-8)
        else:
            newton.pop("atol", None)
    if newton.get("uatol") is None:
        floor = displacement_floor(mesh, material)
        if floor > 0:
            newton["uatol"] = floor
        else:
            newton.pop("uatol", None)
    return newton


def _cell_time(material) -> float:
    stats = getattr(material, "stats", None)
    return stats.cell_s if stats is not None else 0.0


def _rescues(material) -> int:
    stats = getattr(material, "stats", None)
    return stats.rescues if stats is not None else 0


def step_record(k, lam, subs, bisections, material, wall, cell, rescues=0) -> StepRecord:
    """A :class:`StepRecord` from the committed sub-step results ``subs`` of load step k."""
    last = subs[-1]
    stats = getattr(material, "stats", None)
    return StepRecord(
        step=int(k), load_factor=float(lam), substeps=len(subs), bisections=int(bisections),
        iterations=int(sum(r.iterations for r in subs)), residual=float(last.residual),
        reference=float(last.reference),
        cell_iterations=int(stats.max_iterations) if stats is not None else 0,
        wall_s=float(wall), cell_s=float(cell), rescues=int(rescues),
    )
