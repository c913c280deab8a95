"""Equilibrium of a batch of cells under a macroscopic strain step.

The step map (paper 3.3, (III)(i)-(vi)): for a step strain dE from the committed state,
find fluctuations du such that every disk satisfies (40). Each outer iteration
(i) evaluates trial contact forces by the return mapping of the contact law,
(ii) forms the out-of-balance force of every disk, (iii) stops the cells whose largest
residual is below ``tol_eq`` times their mean contact force, and (iv) takes a
pseudo-transient Newton step for the others: (K_T + sigma kn I) d = residual by batched
BiCGSTAB (K_T the exact Jacobian; inexact, block-Jacobi preconditioned), with a
backtracking line search on the residual 2-norm. A step that does not lower it is undone
and sigma grows tenfold (a shorter, more dissipative pseudo-time step); one that does
shrinks sigma by the ratio of the norms (switched evolution relaxation), so the iteration
becomes Newton's (quadratic) as the cell approaches equilibrium. After four rejections in
a row a step is taken regardless (escapes a local minimum of the norm that is not an
equilibrium). A cell that still makes no progress is relaxed by pseudo-dynamics
(:mod:`taichi_gem.cell.relax`, FIRE) and the Newton iteration resumes.

The consistent tangent of the converged state is :mod:`taichi_gem.cell.tangent`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taichi_gem.cell import compact
from taichi_gem.cell.contacts import (cell_scalar, compute_stress, lists_stale,
                                      prepare_operators, rebuild_neighbours, residual_ratios,
                                      set_step, update_contacts)
from taichi_gem.cell.kernels import contact as kc
from taichi_gem.cell.kernels import krylov as kk
from taichi_gem.cell.kernels import state as kst
from taichi_gem.cell.krylov import StiffnessOperator, bicgstab
from taichi_gem.cell.relax import relax
from taichi_gem.runtime import errors


STALL_WINDOW = 25  # outer iterations without tenfold progress before a cell relaxes or gives up
# ... or this many, for a cell that has escaped (ESCAPE_AFTER rejected steps in a row) at
# least CYCLE_ESCAPES times since its last relaxation: cycling between contact states,
# which the relaxation ends at once (docs/decisions/cell-newton-stragglers.md)
CYCLE_WINDOW = 6
CYCLE_ESCAPES = 2
PTC_GROW = 10.0  # shift growth after a step that did not lower the residual
ESCAPE_AFTER = 4  # consecutive rejected steps before one is taken regardless
PTC_MAX = 1e3  # largest shift (x kn): steps of about residual / (1000 kn)
# rounding of one contact force from its branch vector, in units of eps kn 2 r_max: the
# allowance of a loaded cell whose 100 eps kn L would admit more than tol_stall of its mean
# contact force (float32; measured: float32 cells of 200-25,600 disks reach 1-2.2 units,
# docs/cell_solver.md "The float32 equilibrium floor")
CONTACT_ROUNDING = 10.0
# a cell is loaded when its mean contact force exceeds this times kn r_mean (an overlap of
# 1e-6 of the mean radius); below, its forces are balanced to 100 eps kn L (stress-free)
LOADED = 1e-6


@dataclass
class StepReport:
    """Per-cell outcome of one equilibrium solve (arrays of shape (C,))."""

    converged: np.ndarray
    iterations: np.ndarray
    krylov_iterations: np.ndarray
    residual: np.ndarray  # largest disk residual / mean contact force
    error: np.ndarray  # error bits (kernels_neighbors.ERR_*)
    rebuilds: int
    relaxation_steps: np.ndarray | None = None  # pseudo-dynamic (FIRE) steps per cell
    restarts: np.ndarray | None = None  # equilibrium restarts per cell (solve_step)
    substeps: np.ndarray | None = None  # sub-steps per cell (solve_step; 1: whole step)
    predicted: np.ndarray | None = None  # bool: started from the linearised predictor

    @property
    def all_converged(self) -> bool:
        return bool(np.all(self.converged))


# --------------------------------------------------------------------------- solve


@dataclass(frozen=True)
class RetryPolicy:
    """The cell level's retries of one solve: what a cell that fails its step may still
    do. Passed to :func:`solve_step` (the coupling's rescue raises them for one trial:
    :meth:`taichi_gem.coupling.fe2.CellMaterial.escalate`); default, the batch settings'.

    Attributes
    ----------
    max_substeps : int
        Sub-steps of its own, down to ``1 / max_substeps`` of the step (1: none).
    max_restarts : int
        Equilibrium restarts of a stalled cell (0: none).
    tol_stall : float
        A stalled cell is accepted (``ERR_LOOSE``) within this fraction of its mean
        contact force.
    """

    max_substeps: int
    max_restarts: int
    tol_stall: float

    @classmethod
    def of(cls, settings) -> "RetryPolicy":
        """The retries of a :class:`~taichi_gem.cell.params.SolverSettings`."""
        return cls(settings.max_substeps, settings.max_restarts, settings.tol_stall)


def rounding_allowance(batch, tol_stall: float | None = None) -> np.ndarray:
    """(C,) the force (N) the equilibrium test adds to tol_eq x the mean contact force.

    ``batch.force_noise`` = 100 eps kn L, the rounding of forces from positions that are
    fractions of a cell of size L (so that a stress-free cell converges too), except in a
    loaded cell (mean contact force above ``LOADED`` kn r_mean) where that would admit more
    than ``tol_stall`` of the mean contact force: there (float32: 100 eps kn L is 4-40 % of
    the mean force of the shipped cells at 0.2 MPa) the rounding of one contact force from
    its branch vector, ``CONTACT_ROUNDING`` eps kn 2 r_max, which Newton's fluctuations
    resolve. In float64 the exception needs a cell wider than 2e4 mean radii: the allowance
    is 100 eps kn L for every float64 cell. Uses the batch's last residual parts.
    """
    b = batch
    contact = CONTACT_ROUNDING * float(np.finfo(b.npf).eps) * b.kn_np * 2.0 * b.rmax_np
    loaded = b.fscale_np > LOADED * b.kn_np * b.rmean_np
    tol_stall = b.settings.tol_stall if tol_stall is None else tol_stall
    coarse = loaded & (b.force_noise > tol_stall * b.fscale_np)
    return np.where(coarse, contact, b.force_noise)


def tolerance_of(batch, report) -> np.ndarray:
    """(C,) the bound each cell's ``report.residual`` was held to (same scale: the largest
    disk residual over the mean contact force): tol_eq + :func:`rounding_allowance` over the
    mean contact force, or tol_stall for a cell accepted loose (``ERR_LOOSE``). Call right
    after a solve of the whole batch (it reads the batch's last residual parts)."""
    b = batch
    st = b.settings
    scale = np.where(b.fscale_np > 0, b.fscale_np, b.kn_np * b.rmean_np)
    held = (st.tol_eq * b.fscale_np + rounding_allowance(b)) / scale
    return np.where((report.error & errors.ERR_LOOSE) != 0, st.tol_stall, held)


def _damp(cells, sigma) -> None:
    """After a failed step: grow the pseudo-time shift (shorter, more dissipative step)."""
    sigma[cells] = np.minimum(sigma[cells] * PTC_GROW, PTC_MAX)


def equilibrate(batch, mask=None, max_relax=None, relax_steps=None,
                predictor=None, retry: RetryPolicy | None = None) -> StepReport:
    """Iterate the masked cells to equilibrium (40) at their current trial step strain.

    Starts from the current trial fluctuations du (zero after commit/revert; the last
    trial's du is a warm start when the step is re-solved). ``max_relax`` and
    ``relax_steps`` (ints or (C,) ints; default the settings') bound each cell's
    pseudo-dynamic relaxations and their pseudo-time steps; ``retry`` (default the
    settings') its ``tol_stall``. Never raises on non-convergence: the report says which
    cells failed and why.
    """
    b = batch
    st = b.settings
    tol_stall = (RetryPolicy.of(st) if retry is None else retry).tol_stall
    mask = b.mask(mask).astype(bool)
    C = b.C
    conv = np.zeros(C, dtype=bool)
    iters = np.zeros(C, dtype=np.int64)
    kry = np.zeros(C, dtype=np.int64)
    resid = np.full(C, np.nan)
    rebuilds0 = b.rebuilds
    stale = lists_stale(b, mask)
    if stale.any():
        rebuild_neighbours(b, stale)
    act = mask.copy()
    op_t = StiffnessOperator(b, "KT", st.reg)
    sigma = np.full(C, st.ptc_min)  # pseudo-time shift per cell (x kn)
    escape = np.zeros(C, dtype=bool)  # accept the next step even if the merit rises
    escapes = np.zeros(C, dtype=np.int64)  # escapes since the last relaxation
    rejected = np.zeros(C, dtype=np.int64)  # consecutive rejected steps
    relaxed = np.zeros(C, dtype=np.int64)  # pseudo-dynamic relaxations so far
    budget = np.broadcast_to(np.asarray(st.max_relax if max_relax is None else max_relax), (C,))
    relax_steps = st.relax_steps if relax_steps is None else relax_steps
    fire = np.zeros(C, dtype=np.int64)  # their pseudo-time steps
    history = []
    b.last_history = []  # (residual ratio, shift, active) per iteration
    x = b.work["x"]
    update_contacts(b, act)
    ratio, bad = residual_ratios(b, act)
    predicted = np.zeros(C, dtype=bool)
    if predictor is not None:
        predicted = _apply_predictor(b, act, predictor, ratio, bad)
    for it in range(st.max_newton + 1):
        # a non-finite residual is never done (its largest disk residual reads 0)
        done = act & ~bad & (b.resmax_np <= st.tol_eq * b.fscale_np
                             + rounding_allowance(b, tol_stall))
        resid[act] = ratio[act]
        history.append(np.where(act, ratio, np.nan))
        b.last_history.append((ratio.copy(), sigma.copy(), act.copy()))
        conv |= done
        if np.any(act & bad):
            b.err_np[act & bad] |= errors.ERR_NONFINITE
        act = act & ~done & ~bad
        if it >= 2 * CYCLE_WINDOW:
            # no tenfold progress over the last window: no equilibrium nearby (or a cycle)
            h = np.where(np.isnan(np.array(history)), np.inf, np.array(history))
            cyc = h[-CYCLE_WINDOW:].min(axis=0) > 0.1 * h[:-CYCLE_WINDOW].min(axis=0)
            stalled = act & cyc & (escapes >= CYCLE_ESCAPES)
            if it >= 2 * STALL_WINDOW:
                stalled |= act & (h[-STALL_WINDOW:].min(axis=0)
                                  > 0.1 * h[:-STALL_WINDOW].min(axis=0))
            # first fallback: relax the cell by pseudo-dynamics, then Newton again
            again = stalled & (relaxed < budget)
            if again.any():
                relaxed[again] += 1
                target = np.maximum(st.tol_eq, 1e-2 * np.where(np.isfinite(ratio), ratio, 1.0))
                fire[again] += relax(b, again, target, relax_steps)[again]
                r5, b5 = residual_ratios(b, again)
                ratio[again], bad[again] = r5[again], b5[again]
                sigma[again] = st.ptc_min
                rejected[again] = 0
                escapes[again] = 0
                for h in history:
                    h[again] = np.nan
                stalled &= ~again
            if stalled.any():
                # a stalled cell already in equilibrium to tol_stall is accepted, flagged
                loose = stalled & (ratio <= tol_stall)
                conv |= loose
                b.err_np[loose] |= errors.ERR_LOOSE
                b.err_np[stalled & ~loose] |= errors.ERR_STALLED
                act = act & ~stalled
        if not act.any() or it == st.max_newton:
            break
        iters[act] += 1
        # direction: (K_T + sigma kn I) d = residual, by BiCGSTAB
        prepare_operators(b, act, st.newton_slip_reg, sigma)
        kr = bicgstab(b, op_t, b.res, x, act, st.pcg_rtol, st.max_krylov)
        kry[act] += kr.iterations[act]
        go = act & kr.converged
        _damp(act & ~kr.converged, sigma)
        if not go.any():
            continue
        # step with a backtracking line search on the residual 2-norm
        b.copy(b.du, b.du_prev)
        b.set_active(go)
        kk.add_clamped(b.d_cell, b.active, b.r, st.max_step_fraction, x, b.du, b.serial)
        kk.remove_mean_translation(b.d0, b.nd, b.active, b.du, b.serial)
        merit = b.merit_np.copy()
        update_contacts(b, go)
        new, bad_new = residual_ratios(b, go)
        trying = go & ~bad_new & (b.merit_np > merit)
        for _ in range(st.line_search):
            if not trying.any():
                break
            b.set_active(trying)
            # du = du_prev + alpha * step  (step = du - du_prev of the full try)
            kk.lincomb(b.d_cell, b.active, cell_scalar(b, 0.5), b.du, cell_scalar(b, 0.5, "b"),
                       b.du_prev, b.du, b.serial)
            update_contacts(b, trying)
            r2, bad2 = residual_ratios(b, trying)
            new[trying] = r2[trying]
            bad_new[trying] = bad2[trying]
            trying = trying & ~bad2 & (b.merit_np > merit)
        # a step that did not lower the merit is undone and the shift grows (shorter,
        # more dissipative pseudo-time step); one that did shrinks it (SER)
        worse = go & (bad_new | ((b.merit_np > merit) & ~escape))
        if worse.any():
            _undo(b, worse, new, bad_new)
            _damp(worse, sigma)
        # even the shortest pseudo-time step fails at a local minimum of the merit that
        # is not an equilibrium: restart from Newton and take the next step regardless
        rejected[worse] += 1
        rejected[go & ~worse] = 0
        # a cell without a step this iteration (its Krylov solve failed) keeps its flag:
        # a cell's iteration must not depend on whether other cells of its batch stepped
        fresh = worse & (rejected >= ESCAPE_AFTER)
        escape = (escape & ~go) | fresh
        escapes[fresh] += 1
        sigma[fresh] = st.ptc_min
        rejected[fresh] = 0
        better = go & ~worse
        gain = b.merit_np[better] / np.maximum(merit[better], 1e-300)
        sigma[better] = np.maximum(sigma[better] * gain, st.ptc_min)
        ratio[go] = new[go]
        bad[go] = bad_new[go]
        stale = lists_stale(b, go)
        if stale.any():
            rebuild_neighbours(b, stale)
            update_contacts(b, stale)
            r4, b4 = residual_ratios(b, stale)
            ratio[stale], bad[stale] = r4[stale], b4[stale]
    last = act & ~conv & (ratio <= tol_stall)  # out of iterations, but within tol_stall
    conv |= last
    b.err_np[last] |= errors.ERR_LOOSE
    failed = mask & ~conv
    b.err_np[failed] |= errors.ERR_NOT_CONVERGED
    b.err_np |= b.host(b.err) & (errors.ERR_NO_MATE | errors.ERR_LOST_CONTACT)
    compute_stress(b, mask)
    return StepReport(conv, iters, kry, resid, b.err_np.copy(),
                      b.rebuilds - rebuilds0, fire, predicted=predicted)


def _undo(b, cells, ratio, bad) -> None:
    """du = du_prev for ``cells`` ((C,) bool), their contacts and ``ratio`` / ``bad``
    ((C,), updated in place for those cells) with it."""
    b.set_active(cells)
    kk.lincomb(b.d_cell, b.active, cell_scalar(b, 0.0), b.du, cell_scalar(b, 1.0, "b"), b.du_prev, b.du,
               b.serial)
    update_contacts(b, cells)
    r, bd = residual_ratios(b, cells)
    ratio[cells], bad[cells] = r[cells], bd[cells]


def _apply_predictor(b, act, predictor, ratio, bad) -> np.ndarray:
    """Start the cells of ``predictor`` = (cells (C,) bool, (n, 3) increments) at du +
    increment, where that lowers their residual 2-norm (else they keep du); ``ratio``
    and ``bad`` ((C,), of the plain start) are updated in place. Returns the (C,) bool
    of the cells that start predicted."""
    cells, inc = predictor
    use = act & cells & ~bad
    if not use.any():
        return use
    merit = b.merit_np.copy()
    b.copy(b.du, b.du_prev)
    du = b.host(b.du)
    rows = np.repeat(use, b.nd_np)
    du[rows] += inc[rows].astype(du.dtype)
    b.upload(b.du, du)
    b.set_active(use)
    kk.remove_mean_translation(b.d0, b.nd, b.active, b.du, b.serial)
    stale = lists_stale(b, use)
    if stale.any():
        rebuild_neighbours(b, stale)
    update_contacts(b, use)
    r1, b1 = residual_ratios(b, use)
    worse = use & (b1 | (b.merit_np > merit))
    if worse.any():
        _undo(b, worse, r1, b1)
    ratio[use], bad[use] = r1[use], b1[use]
    return use & ~worse


def _holding_bonds(b) -> np.ndarray:
    """(C,) bool: cells with a bond that holds in the committed state."""
    live = np.arange(b.M)[None, :] < b.host(b.e_cnt)[:, None]
    per_disk = np.any(live & (b.entries(b.bond0) == kc.BOND_HOLDS), axis=1)
    return np.logical_or.reduceat(per_disk, b.d0_np)


def predictor_of(b, dE, m):
    """The linearised fluctuation step du += X (dE - dE_trial) of the masked cells that
    have a sensitivity X (the tangent's condensation solves), as (cells, (n, 3)) or None.

    Not for cells with bonds that hold: the extrapolated start of a brittle cell near its
    strength leads the iteration to the branch where bonds have broken, an equilibrium the
    loading path has not reached yet (the reduced bending beam cracked a load step early,
    docs/decisions/cell-newton-stragglers.md)."""
    if b.sens_np is None:
        return None
    cells = m & b.sens_ok
    if b.features.bonds and cells.any():
        cells &= ~_holding_bonds(b)
    if not cells.any():
        return None
    d = np.asarray(dE, dtype=np.float64) - b.dE_np
    dv = np.stack([d[:, 0, 0], d[:, 1, 1], d[:, 0, 1] + d[:, 1, 0]], axis=1)  # Voigt, eng.
    dv[~cells] = 0.0
    per_disk = np.repeat(dv, b.nd_np, axis=0)  # (n, 3)
    return cells, np.einsum("nka,na->nk", b.sens_np, per_disk)


def solve_step(batch, dE, mask=None, give_up: int | None = None,
               retry: RetryPolicy | None = None) -> StepReport:
    """Set the step strain dE ((C,2,2) or (2,2), tensor components) and equilibrate.

    The retries below are those of ``retry`` (default the batch settings'; the coupling's
    rescue passes raised ones). A cell that stalls (Newton and the relaxation fallback both
    stuck, ERR_STALLED) is restarted up to ``retry.max_restarts`` times: its stalled trial becomes its
    reference for the rest of the step (``CellBatch.restart_from_trial``: tangential
    springs and bonds measured from the current arrangement, as an explicit DEM step would)
    and it is equilibrated again at zero further strain. A collapse that no single Newton
    solve finds (a near-jammed cell, a cell losing its last bonds) is followed this way in
    a few stages; revert still returns to the state committed before the step.

    A cell that fails is then solved again from its committed state along its step strain
    in sub-steps of its own, the others untouched (:func:`_substep_cells`: halves first, a
    failed sub-step halved down to ``1 / retry.max_substeps`` of the step): the local
    path through a collapse or a bond cascade is followed in smaller strain increments,
    with one return mapping of the contact law per sub-step. The path it took is kept
    (``batch.cell_path``) for every re-solve until the next commit or revert.
    ``StepReport.substeps`` gives each cell's number of sub-steps (1: the whole step at
    once). With sub-steps on, the restarts run only in sub-steps at the floor size: a
    restart keeps the breaks of an overshooting trial, sub-steps follow the path. A cell
    at zero step strain has nothing to cut: it gets its restarts at once.

    ``give_up`` (None: never) is how many cells the caller can lose: once more than that
    many have failed for good, the cells still sub-stepping are **abandoned**
    (``ERR_NOT_CONVERGED | ERR_ABANDONED``, their kept path as before this solve). A
    caller that fails the whole trial on that many failures (``CellMaterial.trial``)
    loses nothing, and a doomed trial stops early; a trial within the allowance is
    solved exactly as without it.
    """
    b = batch
    retry = RetryPolicy.of(b.settings) if retry is None else retry
    m = b.mask(mask).astype(bool)
    dE = np.broadcast_to(np.asarray(dE, dtype=np.float64), (b.C, 2, 2))
    still = np.all(dE == 0, axis=(1, 2))  # nothing to cut: restarts at once
    kept = np.isin(np.arange(b.C), list(b.cell_path)) & m & ~still
    whole = m & ~kept
    rep = _empty_report(b.C)
    cut = retry.max_substeps > 1
    if whole.any():
        _merge(rep, _solve_whole(b, dE, whole, still | (not cut), retry), whole)
    todo = (kept | (whole & ~rep.converged & cut)) & ~still
    todo &= (rep.error & errors.ERR_NONFINITE) == 0
    if todo.any():
        if give_up is not None:  # the failures already final count against the allowance
            give_up = int(give_up) - int(np.count_nonzero(m & ~rep.converged & ~todo))
        part = _substep_cells(b, dE, todo, give_up, retry)
        _merge(rep, part, todo)
        rep.substeps[todo] = part.substeps[todo]
    return rep


def segment_strain(dE, t0, t1) -> np.ndarray:
    """Step strain ((..., 2, 2), symmetric) of the part t0 -> t1 of a step dE (t0, t1
    scalars or (...,) fractions of the step).

    It takes the cell matrix from ``(I + t0 dE) H0`` to ``(I + t1 dE) H0``:
    ``d = (t1 - t0) dE (I + t0 dE)^-1``, symmetric as dE and its own polynomials commute;
    so the parts of a step compose to ``(I + dE) H0`` exactly (to roundoff).
    """
    dE = np.asarray(dE, dtype=np.float64)
    t0 = np.asarray(t0, dtype=np.float64)[..., None, None]
    t1 = np.asarray(t1, dtype=np.float64)[..., None, None]
    eye = np.broadcast_to(np.eye(2), dE.shape)
    d = ((t1 - t0) * dE) @ np.linalg.inv(eye + t0 * dE)
    return 0.5 * (d + np.swapaxes(d, -1, -2))


def substep_strains(dE, k: int) -> list[np.ndarray]:
    """The k equal sub-step strains of a step dE (:func:`segment_strain` of j-1/k -> j/k)."""
    return [segment_strain(dE, (j - 1) / k, j / k) for j in range(1, k + 1)]


def _empty_report(C: int) -> StepReport:
    z = np.zeros(C, dtype=np.int64)
    return StepReport(np.zeros(C, dtype=bool), z.copy(), z.copy(), np.full(C, np.nan),
                      z.copy(), 0, z.copy(), z.copy(), np.ones(C, dtype=np.int64),
                      np.zeros(C, dtype=bool))


_COUNTS = ("iterations", "krylov_iterations", "relaxation_steps", "restarts")


def _merge(rep: StepReport, part: StepReport, cells) -> None:
    """Copy the outcome of ``cells`` from ``part`` into ``rep`` (work counts summed)."""
    for k in ("converged", "residual", "error"):
        getattr(rep, k)[cells] = getattr(part, k)[cells]
    for k in _COUNTS:
        getattr(rep, k)[cells] += getattr(part, k)[cells]
    if part.predicted is not None:
        rep.predicted[cells] |= part.predicted[cells]
    rep.rebuilds += part.rebuilds


def _begin(batch, dE, m) -> None:
    """Set the step strain of the masked cells and clear their per-solve error bits."""
    set_step(batch, dE, m)
    sticky = errors.ERR_LOST_CONTACT | errors.ERR_NO_MATE  # per solve, not for ever
    batch.err_np[m] &= ~(errors.ERR_NOT_CONVERGED | errors.ERR_NONFINITE | errors.ERR_KRYLOV
                         | errors.ERR_STALLED | errors.ERR_LOOSE | sticky)
    err = batch.host(batch.err)
    if np.any(err[m] & sticky):
        err[m] &= ~sticky
        batch.err.from_numpy(err)


def _solve_whole(batch, dE, m, restarts, retry: RetryPolicy) -> StepReport:
    """The masked cells from their committed state under their whole step strain
    (``restarts``: (C,) bool, the cells allowed to restart)."""
    restored = np.isin(np.arange(batch.C), list(batch._pre_restart))
    batch.sens_ok &= ~restored  # their sensitivity belonged to a restarted reference
    batch._restore_cells(m)  # a re-solve starts from the committed state, not a restart
    pred = predictor_of(batch, np.broadcast_to(dE, (batch.C, 2, 2)), m)
    _begin(batch, dE, m)
    return _restart_stalled(batch, m, equilibrate(batch, m, predictor=pred, retry=retry),
                            restarts, retry)


def _restart_stalled(batch, m, rep: StepReport, restarts, retry: RetryPolicy) -> StepReport:
    """Up to ``retry.max_restarts`` equilibrium restarts of the stalled cells (of those
    in ``restarts``: a (C,) bool mask, or a bool for all)."""
    rep.restarts = np.zeros(batch.C, dtype=np.int64)
    allowed = np.broadcast_to(np.asarray(restarts, dtype=bool), (batch.C,))
    for _ in range(retry.max_restarts):
        stuck = m & allowed & ~rep.converged & ((rep.error & errors.ERR_STALLED) != 0) \
            & ((rep.error & errors.ERR_NONFINITE) == 0)
        if not stuck.any():
            break
        batch.restart_from_trial(stuck)
        batch.err_np[stuck] = 0
        again = equilibrate(batch, stuck, retry=retry)
        again.restarts = np.ones(batch.C, dtype=np.int64)
        _merge(rep, again, stuck)
    return rep


def _substep_cells(batch, dE, m, give_up: int | None, retry: RetryPolicy) -> StepReport:
    """The masked cells from their committed state along their step strain in sub-steps.

    Each cell goes its own way along the step, as fractions t of it: a kept path
    (``batch.cell_path``, from an earlier solve of this step) gives its breakpoints;
    otherwise it starts with half the step, and a sub-step size is doubled after two
    successes in a row. A sub-step that fails is cut in half and tried again from the
    same reference (the failed trial is thrown away), down to the floor of
    ``1 / retry.max_substeps`` of the step; only sub-steps at the floor may restart
    (``retry.max_restarts``: a restart keeps the extra breaks of an overshooting
    trial; docs/cell_solver.md), they get ``settings.floor_relax`` relaxations of up to
    ``floor_relax_steps`` pseudo-time steps (a collapse's last chance), and a cell that
    fails there is reported failed. Between
    sub-steps the converged trial becomes the reference of the rest of the step
    (``CellBatch.restart_from_trial``: one return mapping of friction and bonds per
    sub-step, as with committed steps). The trial state is the last sub-step's: stress
    and tangent (w.r.t. a further strain of the current cell matrix, the same to first
    order in dE) are those of the end of the step. ``substeps`` counts each cell's
    sub-steps on the path it kept. With ``give_up`` (see :func:`solve_step`), when more
    than that many cells have failed at the floor the others still going are abandoned.
    """
    b = batch
    b._restore_cells(m)
    b.sens_ok &= ~m  # the sub-steps fold their trials: new references
    b.set_active(m)
    kst.zero_trial(b.d_cell, b.active, b.du, b.serial)  # the whole step's du is no guess for a part
    if _worth_compacting(b, m):
        return _in_compact_batch(b, dE, m, give_up, retry)
    C, st = b.C, b.settings
    floor = 1.0 / retry.max_substeps
    rep = _empty_report(C)
    cells = [int(c) for c in np.flatnonzero(m)]
    plan = {c: list(b.cell_path.get(c, ())) for c in cells}  # breakpoints still to reach
    path = {c: [] for c in cells}
    t = np.zeros(C)
    h = np.full(C, 0.5)  # next sub-step size where no plan is left
    wins = np.zeros(C, dtype=np.int64)  # successes in a row at this size
    go = m.copy()
    lost_for_good, abandoned = 0, np.zeros(C, dtype=bool)
    while go.any():
        target = t.copy()
        for c in np.flatnonzero(go):
            target[c] = plan[c][0] if plan[c] else min(t[c] + h[c], 1.0)
        size = target - t
        at_floor = go & (size < 2.0 * floor * (1.0 - 1e-9))  # cannot be halved again
        _begin(b, segment_strain(dE, t, target), go)
        relaxations = np.where(at_floor, max(st.floor_relax, st.max_relax), st.max_relax)
        steps = np.where(at_floor, max(st.floor_relax_steps, st.relax_steps), st.relax_steps)
        part = _restart_stalled(b, go, equilibrate(b, go, relaxations, steps, retry=retry),
                                at_floor, retry)
        _merge(rep, part, go)
        won, lost = go & part.converged, go & ~part.converged
        for c in np.flatnonzero(won):
            if plan[c]:
                plan[c].pop(0)
            path[c].append(float(target[c]))
            wins[c] += 1
            if wins[c] >= 2:
                h[c], wins[c] = 2.0 * size[c], 0
            else:
                h[c] = size[c]
        t[won] = target[won]
        done = won & (t >= 1.0)
        on = won & ~done
        if on.any():
            b.restart_from_trial(on)
        out = lost & (at_floor | ((part.error & errors.ERR_NONFINITE) != 0))
        again = lost & ~out
        for c in np.flatnonzero(again):
            half = 0.5 * size[c]
            if plan[c]:
                plan[c].insert(0, t[c] + half)
            h[c], wins[c] = half, 0
        if again.any():
            b.set_active(again)
            kst.zero_trial(b.d_cell, b.active, b.du, b.serial)
        go = on | again
        lost_for_good += int(np.count_nonzero(out))
        if give_up is not None and lost_for_good > give_up and go.any():
            abandoned = go.copy()  # the trial is lost anyway: stop the rest
            rep.converged[go] = False
            rep.error[go] |= errors.ERR_NOT_CONVERGED | errors.ERR_ABANDONED
            break
    for c in cells:  # a failed cell keeps the part it got through: no whole-step retry
        if not abandoned[c]:
            b.cell_path[c] = path[c]
        rep.substeps[c] = max(len(path[c]), 1)
    return rep


def _worth_compacting(batch, m) -> bool:
    """Whether the masked cells hold at most ``settings.compact_fraction`` of the batch's
    disks (then their sub-step solves run in a compact batch of their own)."""
    frac = batch.settings.compact_fraction
    return frac > 0 and batch.C > 1 and int(batch.nd_np[m].sum()) <= frac * batch.n


def _in_compact_batch(batch, dE, m, give_up: int | None, retry: RetryPolicy) -> StepReport:
    """:func:`_substep_cells` of the masked cells, run in a batch of only them
    (:mod:`taichi_gem.cell.compact`: the same bits, without the other cells' loops and launches);
    the report is mapped back to the big batch's cells."""
    cells = np.flatnonzero(m)
    sub = compact.extract(batch, cells)
    part = _substep_cells(sub, np.asarray(dE)[cells], np.ones(sub.C, dtype=bool), give_up,
                          retry)
    compact.write_back(batch, sub, cells)
    rep = _empty_report(batch.C)
    for name in ("converged", "residual", "error", "substeps") + _COUNTS:
        getattr(rep, name)[cells] = getattr(part, name)
    rep.rebuilds = part.rebuilds
    return rep


