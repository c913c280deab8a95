"""Equilibrium of a batch of cells under a macroscopic strain step, and its tangent.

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

The consistent tangent C = dSigma/dE (Voigt, engineering shear) is obtained by static
condensation with the exact Jacobian of the step map: three batched solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taichi_gem.cell.kernels import contact as kc
from taichi_gem.cell.kernels import krylov as kk
from taichi_gem.cell.kernels import neighbors as kn_
from taichi_gem.cell.kernels import state as kst
from taichi_gem.cell.kernels import stiffness as ks
from taichi_gem.cell.krylov import StiffnessOperator, bicgstab, pcg
from taichi_gem.cell.relax import relax

VOIGT_UNITS = np.array(
    [[[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.5], [0.5, 0.0]]]
)


STALL_WINDOW = 25  # outer iterations without tenfold progress before a cell relaxes or gives up
# ... or this many, for a cell that has escaped (ESCAPE_AFTER rejected steps in a row) at
# least CYCLE_ESCAPES times since its last relaxation: cycling between contact states,
# which the relaxation ends at once (docs/decisions/cell-newton-stragglers.md)
CYCLE_WINDOW = 6
CYCLE_ESCAPES = 2
PTC_GROW = 10.0  # shift growth after a step that did not lower the residual
TANGENT_KRYLOV = 20  # the condensation solves (tight tolerance) get this many times max_krylov
# the condensation solves stop at no less than this many units of roundoff: in float32 a
# tangent_rtol of 1e-8 is below what the arithmetic resolves, and BiCGSTAB iterated on
# noise until a near-breakdown step overflowed (NaN columns of C, measured)
TANGENT_RTOL_EPS = 1000.0
ESCAPE_AFTER = 4  # consecutive rejected steps before one is taken regardless
PTC_MAX = 1e3  # largest shift (x kn): steps of about residual / (1000 kn)


class CellTooSmall(ValueError):
    """A cell narrower than one interaction range (2 r_max + skin)."""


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


def voigt_to_tensor(ev) -> np.ndarray:
    """(..., 3) Voigt strain [E11, E22, 2 E12] -> (..., 2, 2) symmetric tensor."""
    ev = np.asarray(ev, dtype=np.float64)
    out = np.zeros(ev.shape[:-1] + (2, 2))
    out[..., 0, 0] = ev[..., 0]
    out[..., 1, 1] = ev[..., 1]
    out[..., 0, 1] = out[..., 1, 0] = 0.5 * ev[..., 2]
    return out


def tensor_to_voigt_stress(S) -> np.ndarray:
    """(..., 2, 2) stress -> (..., 3) Voigt [S11, S22, S12] (symmetric part)."""
    S = np.asarray(S, dtype=np.float64)
    return np.stack([S[..., 0, 0], S[..., 1, 1], 0.5 * (S[..., 0, 1] + S[..., 1, 0])], axis=-1)


# --------------------------------------------------------------------------- lists
def trial_cell_matrices(batch) -> np.ndarray:
    """(C, 2, 2) trial cell matrices H' = (I + dE) H0, mm."""
    return np.einsum("cab,cbd->cad", np.eye(2) + batch.dE_np, batch.H0_np)


def rebuild_neighbours(batch, mask) -> None:
    """Rebuild the neighbour lists of the masked cells from their trial positions.

    Committed history (tangential forces, bonds) is carried over; the lists grow M
    (neighbour slots per disk) automatically on overflow.
    """
    b = batch
    mask = np.asarray(mask, dtype=bool)
    b.set_active(mask)
    kn_.effective_fractional(b.d_cell, b.s, b.du, b.H0, b.dE, b.active, b.s_eff, b.serial)
    Hp = trial_cell_matrices(b)
    area = np.abs(np.linalg.det(Hp))
    w1 = area / np.linalg.norm(Hp[:, :, 1], axis=1)  # distance between faces s1 = const
    w2 = area / np.linalg.norm(Hp[:, :, 0], axis=1)
    skin = b.settings.skin * b.rmean_np
    cutoff = 2.0 * b.rmax_np + skin
    small = mask & ((w1 < cutoff) | (w2 < cutoff))
    if small.any():
        c = int(np.argmax(small))
        raise CellTooSmall(
            f"cell {c} is too small for its disks: width {min(w1[c], w2[c]):.4g} mm "
            f"< 2 r_max + skin = {cutoff[c]:.4g} mm"
        )
    nbx = np.maximum(1, np.floor(w1 / cutoff)).astype(np.int64)
    nby = np.maximum(1, np.floor(w2 / cutoff)).astype(np.int64)
    # no more bins than about the disk count
    nbx = np.minimum(nbx, np.maximum(1, np.ceil(np.sqrt(b.nd_np) * 2))).astype(np.int32)
    nby = np.minimum(nby, np.maximum(1, np.ceil(np.sqrt(b.nd_np) * 2))).astype(np.int32)
    nbins = nbx * nby
    b0 = np.concatenate([[0], np.cumsum(nbins)[:-1]]).astype(np.int32)
    total = int(nbins.sum())
    if total > b.bin_capacity:
        import taichi as ti

        b.bin_capacity = total
        b.bin_cnt = ti.ndarray(ti.i32, shape=total)
        b.bin_start = ti.ndarray(ti.i32, shape=total)
        b.bin_fill = ti.ndarray(ti.i32, shape=total)
    b.upload(b.nbx, nbx)
    b.upload(b.nby, nby)
    b.upload(b.b0, b0)
    grown = False
    while True:
        old = _snapshot_entries(b)
        b.bin_cnt.fill(0)
        kn_.bin_count(b.d_cell, b.s_eff, b.active, b.nbx, b.nby, b.b0, b.bin_of, b.bin_cnt,
                      b.serial)
        kn_.bin_scan(b.b0, b.nbx, b.nby, b.active, b.bin_cnt, b.bin_start, b.bin_fill, b.d0,
                     b.serial)
        kn_.bin_fill_items(b.d_cell, b.active, b.bin_of, b.bin_start, b.bin_fill, b.items, b.serial)
        kn_.bin_sort(b.b0, b.nbx, b.nby, b.active, b.bin_cnt, b.bin_start, b.items, b.serial)
        kn_.find_neighbours(b.M, b.d_cell, b.r, b.s_eff, b.H0, b.dE, b.skin, b.active,
                            b.nbx, b.nby, b.b0, b.bin_of, b.bin_cnt, b.bin_start, b.items,
                            b.e_cnt, b.e_j, b.e_k, b.e_own, b.err, b.serial)
        err = b.host(b.err)
        if np.any(err[mask] & kn_.ERR_OVERFLOW):
            _grow_entries(b, old, int(np.ceil(b.M * 1.5)))
            grown = True
            b.err.from_numpy(err & ~kn_.ERR_OVERFLOW)
            continue
        break
    kn_.find_mates(b.M, b.d_cell, b.active, b.e_cnt, b.e_j, b.e_k, b.e_mate, b.err, b.serial)
    kn_.transfer_history(b.M, b.d_cell, b.active, *old, b.e_cnt, b.e_j, b.e_k, b.e_own,
                         b.T0, b.bond0, b.cnf, b.ctf, b.dref, b.err, b.serial)
    s_build = b.host(b.s_build)
    s_build[np.repeat(mask, b.nd_np)] = b.host(b.s_eff)[np.repeat(mask, b.nd_np)]
    b.s_build.from_numpy(s_build)
    b.H_build_np[mask] = Hp[mask]
    b.rebuilds += 1
    if grown and not mask.all():  # the others' trial forces went with the old arrays
        update_contacts(b, ~mask)


def _snapshot_entries(b):
    """Copies of the layout and committed history, for carrying history to a new list."""
    import taichi as ti

    if getattr(b, "_old", None) is None or b._old_M != b.M:
        E = b.n * b.M
        b._old = (
            ti.ndarray(ti.i32, shape=b.n), ti.ndarray(ti.i32, shape=E),
            ti.Vector.ndarray(2, ti.i32, shape=E), ti.ndarray(ti.i32, shape=E),
            ti.ndarray(b.f, shape=E), ti.ndarray(ti.i32, shape=E), ti.ndarray(b.f, shape=E),
            ti.ndarray(b.f, shape=E), ti.ndarray(b.f, shape=E),
        )
        b._old_M = b.M
    for dst, src in zip(b._old, (b.e_cnt, b.e_j, b.e_k, b.e_own, b.T0, b.bond0, b.cnf,
                                 b.ctf, b.dref)):
        b.copy(src, dst)
    return b._old


def _grow_entries(b, old, M_new):
    """Reallocate the entry arrays with M_new slots per disk, keeping the lists of ``old``
    (a :func:`_snapshot_entries`), their mates and committed history. The trial contact
    arrays are cleared: the caller recomputes them (``update_contacts``) for every cell
    that keeps its trial state."""
    M_old = b.M
    host = [b.host(a) for a in old]
    mates = b.host(b.e_mate)  # of the lists in ``old``: find_mates has not run since
    b._alloc_entries(M_new)

    def widen(a, fill=0):
        # slot-major: the first M_old planes of n entries are kept, the new ones empty
        out = np.full((M_new, b.n) + a.shape[1:], fill, dtype=a.dtype)
        out[:M_old] = a.reshape((M_old, b.n) + a.shape[1:])
        return out.reshape((M_new * b.n,) + a.shape[1:])

    b.e_cnt.from_numpy(host[0])
    for arr, h in zip((b.e_j, b.e_k, b.e_own, b.T0, b.bond0, b.cnf, b.ctf, b.dref), host[1:]):
        arr.from_numpy(widen(h))
    # a mate entry q n + j keeps its index: the planes of n entries keep their places
    b.e_mate.from_numpy(widen(mates, -1))
    b._old = None
    _snapshot_entries(b)


def lists_stale(batch, mask) -> np.ndarray:
    """(C,) bool: cells whose motion since the last build may have brought new pairs in.

    A pair missing from the list had |l_b| >= r_i + r_j + skin at the build; with F the
    deformation since then and u~ the non-affine motion, it can touch only if
    2 max|u~| + (1 - sigma_min(F)) (2 r_max + skin) >= skin.
    """
    b = batch
    b.set_active(mask)
    kn_.effective_fractional(b.d_cell, b.s, b.du, b.H0, b.dE, b.active, b.s_eff, b.serial)
    kn_.drift_since_build(b.d_cell, b.s_eff, b.s_build, b.H0, b.dE, b.active, b.drift, b.serial)
    drift = b.host(b.drift).astype(np.float64)
    F = np.einsum("cab,cbd->cad", trial_cell_matrices(b), np.linalg.inv(b.H_build_np))
    smin = np.linalg.svd(F, compute_uv=False)[:, -1]
    skin = b.settings.skin * b.rmean_np
    bound = 2.0 * drift + (1.0 - smin) * (2.0 * b.rmax_np + skin)
    return np.asarray(mask, dtype=bool) & (bound >= 0.999 * skin)


# --------------------------------------------------------------------------- contacts
def update_contacts(batch, mask) -> None:
    """Trial contact forces and disk residuals of the masked cells."""
    b = batch
    b.set_active(mask)
    kc.update_contacts(b.M, b.d_cell, b.r, b.s, b.du, b.H0, b.dE, b.kn, b.kt, b.mu, b.active,
                       b.e_cnt, b.e_j, b.e_k, b.e_own, b.T0, b.bond0, b.cnf, b.ctf, b.dref,
                       b.N, b.T, b.status, b.bond, b.nvec, b.dist, b.lvec, b.l0vec,
                       b.features.bonds, b.serial)
    kc.disk_residual(b.M, b.d_cell, b.active, b.e_cnt, b.e_own, b.e_mate, b.N, b.T, b.nvec,
                     b.res, b.serial)


def residual_stats(batch, mask):
    """(rmax, fscale, nonfinite) per cell (N, N, bool) for the masked cells."""
    b = batch
    b.set_active(mask)
    kc.cell_residual_stats(b.M, b.d0, b.nd, b.active, b.e_cnt, b.e_own, b.status, b.N, b.T,
                           b.res, b.rmax, b.fscale, b.nonfinite, b.rnorm, b.serial)
    b.rnorm_np = b.host(b.rnorm).astype(np.float64)
    return (b.host(b.rmax).astype(np.float64), b.host(b.fscale).astype(np.float64),
            b.host(b.nonfinite).astype(bool))


def prepare_operators(batch, mask, slip_reg=None, shift=None) -> None:
    """Per-entry K_S and K_T coefficients and the block-Jacobi inverse (masked cells).

    ``slip_reg`` (fraction of kt, scalar or (C,)) is the tangential spring given to
    sliding contacts in K_T; default ``settings.newton_slip_reg``. ``shift`` (fraction of
    kn, scalar or (C,); default 0) is the pseudo-time term added to both operators'
    diagonals and to the preconditioner.
    """
    b = batch
    st = b.settings
    slip_reg = st.newton_slip_reg if slip_reg is None else slip_reg
    shift = 0.0 if shift is None else shift
    b.upload(b.slip_reg, np.broadcast_to(np.asarray(slip_reg, dtype=b.npf), (b.C,)))
    b.upload(b.shift, np.broadcast_to(np.asarray(shift, dtype=b.npf), (b.C,)))
    b.set_active(mask)
    ks.operator_coefficients(b.M, b.d_cell, b.active, b.kn, b.kt, b.mu, st.reg, b.shift,
                             st.slip_factor, b.slip_reg, b.e_cnt, b.e_own, b.e_mate, b.status,
                             b.N, b.T, b.nvec, b.dist, b.lvec, b.l0vec, b.ks_n, b.ks_k,
                             b.kt_J, b.Minv, b.serial)


def _ratios(b, mask):
    """Largest disk residual over the mean contact force, per cell; keeps the parts."""
    rmax, fscale, bad = residual_stats(b, mask)
    b.resmax_np[mask] = rmax[mask]
    b.fscale_np[mask] = fscale[mask]
    scale = np.where(fscale > 0, fscale, b.kn_np * b.rmean_np)
    b.merit_np[mask] = (b.rnorm_np / scale)[mask]
    return rmax / scale, bad


def _scal(b, value, key="a"):
    a = b.cell_scal[key]
    b.fill(a, value)
    return a


def compute_stress(batch, mask) -> None:
    """Sigma (34), fabric (42) and counts of the masked cells from the trial contacts."""
    b = batch
    b.set_active(mask)
    kc.cell_stress_fabric(b.M, b.d0, b.nd, b.active, b.H0, b.dE, b.e_cnt, b.e_own, b.status,
                          b.N, b.T, b.nvec, b.lvec, b.bond, b.sigma, b.fabric, b.counts, b.serial)


# --------------------------------------------------------------------------- solve
def set_step(batch, dE, mask) -> None:
    """Set the trial step strain dE ((C,2,2) tensor, symmetric) of the masked cells."""
    b = batch
    mask = np.asarray(mask, dtype=bool)
    dE = np.broadcast_to(np.asarray(dE, dtype=np.float64), (b.C, 2, 2))
    if not np.all(np.isfinite(dE[mask])):
        raise ValueError("step strain has non-finite components")
    if np.max(np.abs(dE[mask] - np.swapaxes(dE[mask], 1, 2)), initial=0.0) > 1e-14:
        raise ValueError("step strain must be symmetric (give E12 once, tensor component)")
    b.dE_np[mask] = dE[mask]
    b.upload(b.dE, b.dE_np)


def _damp(cells, sigma) -> None:
    """After a failed step: grow the pseudo-time shift (shorter, more dissipative step)."""
    sigma[cells] = np.minimum(sigma[cells] * PTC_GROW, PTC_MAX)


def equilibrate(batch, mask=None, max_relax=None, relax_steps=None,
                predictor=None) -> StepReport:
    """Iterate the masked cells to equilibrium (40) at their current trial step strain.

    Starts from the current trial fluctuations du (zero after commit/revert; the last
    trial's du is a warm start when the step is re-solved). ``max_relax`` and
    ``relax_steps`` (ints or (C,) ints; default the settings') bound each cell's
    pseudo-dynamic relaxations and their pseudo-time steps. Never raises on
    non-convergence: the report says which cells failed and why.
    """
    b = batch
    st = b.settings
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
    ratio, bad = _ratios(b, act)
    predicted = np.zeros(C, dtype=bool)
    if predictor is not None:
        predicted = _apply_predictor(b, act, predictor, ratio, bad)
    for it in range(st.max_newton + 1):
        done = act & (b.resmax_np <= st.tol_eq * b.fscale_np + b.force_noise)
        resid[act] = ratio[act]
        history.append(np.where(act, ratio, np.nan))
        b.last_history.append((ratio.copy(), sigma.copy(), act.copy()))
        conv |= done
        if np.any(act & bad):
            b.err_np[act & bad] |= kn_.ERR_NONFINITE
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
                r5, b5 = _ratios(b, again)
                ratio[again], bad[again] = r5[again], b5[again]
                sigma[again] = st.ptc_min
                rejected[again] = 0
                escapes[again] = 0
                for h in history:
                    h[again] = np.nan
                stalled &= ~again
            if stalled.any():
                # a stalled cell already in equilibrium to tol_stall is accepted, flagged
                loose = stalled & (ratio <= st.tol_stall)
                conv |= loose
                b.err_np[loose] |= kn_.ERR_LOOSE
                b.err_np[stalled & ~loose] |= kn_.ERR_STALLED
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
        new, bad_new = _ratios(b, go)
        trying = go & ~bad_new & (b.merit_np > merit)
        for _ in range(st.line_search):
            if not trying.any():
                break
            b.set_active(trying)
            # du = du_prev + alpha * step  (step = du - du_prev of the full try)
            kk.lincomb(b.d_cell, b.active, _scal(b, 0.5), b.du, _scal(b, 0.5, "b"),
                       b.du_prev, b.du, b.serial)
            update_contacts(b, trying)
            r2, bad2 = _ratios(b, trying)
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
        escape = worse & (rejected >= ESCAPE_AFTER)
        escapes[escape] += 1
        sigma[escape] = st.ptc_min
        rejected[escape] = 0
        better = go & ~worse
        gain = b.merit_np[better] / np.maximum(merit[better], 1e-300)
        sigma[better] = np.maximum(sigma[better] * gain, st.ptc_min)
        ratio[go] = new[go]
        bad[go] = bad_new[go]
        stale = lists_stale(b, go)
        if stale.any():
            rebuild_neighbours(b, stale)
            update_contacts(b, stale)
            r4, b4 = _ratios(b, stale)
            ratio[stale], bad[stale] = r4[stale], b4[stale]
    last = act & ~conv & (ratio <= st.tol_stall)  # out of iterations, but within tol_stall
    conv |= last
    b.err_np[last] |= kn_.ERR_LOOSE
    failed = mask & ~conv
    b.err_np[failed] |= kn_.ERR_NOT_CONVERGED
    b.err_np |= b.host(b.err) & (kn_.ERR_NO_MATE | kn_.ERR_LOST_CONTACT)
    compute_stress(b, mask)
    return StepReport(conv, iters, kry, resid, b.err_np.copy(),
                      b.rebuilds - rebuilds0, fire, predicted=predicted)


def _undo(b, cells, ratio, bad) -> None:
    """du = du_prev for ``cells`` ((C,) bool), their contacts and ``ratio`` / ``bad``
    ((C,), updated in place for those cells) with it."""
    b.set_active(cells)
    kk.lincomb(b.d_cell, b.active, _scal(b, 0.0), b.du, _scal(b, 1.0, "b"), b.du_prev, b.du,
               b.serial)
    update_contacts(b, cells)
    r, bd = _ratios(b, cells)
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
    r1, b1 = _ratios(b, use)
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


def solve_step(batch, dE, mask=None, give_up: int | None = None) -> StepReport:
    """Set the step strain dE ((C,2,2) or (2,2), tensor components) and equilibrate.

    A cell that stalls (Newton and the relaxation fallback both stuck, ERR_STALLED) is
    restarted up to ``settings.max_restarts`` times: its stalled trial becomes its
    reference for the rest of the step (``CellBatch.restart_from_trial``: tangential
    springs and bonds measured from the current arrangement, as an explicit DEM step would)
    and it is equilibrated again at zero further strain. A collapse that no single Newton
    solve finds (a near-jammed cell, a cell losing its last bonds) is followed this way in
    a few stages; revert still returns to the state committed before the step.

    A cell that fails is then solved again from its committed state along its step strain
    in sub-steps of its own, the others untouched (:func:`_substep_cells`: halves first, a
    failed sub-step halved down to ``1 / settings.max_substeps`` of the step): the local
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
    m = b.mask(mask).astype(bool)
    dE = np.broadcast_to(np.asarray(dE, dtype=np.float64), (b.C, 2, 2))
    still = np.all(dE == 0, axis=(1, 2))  # nothing to cut: restarts at once
    kept = np.isin(np.arange(b.C), list(b.cell_path)) & m & ~still
    whole = m & ~kept
    rep = _empty_report(b.C)
    cut = b.settings.max_substeps > 1
    if whole.any():
        _merge(rep, _solve_whole(b, dE, whole, still | (not cut)), whole)
    todo = (kept | (whole & ~rep.converged & cut)) & ~still
    todo &= (rep.error & kn_.ERR_NONFINITE) == 0
    if todo.any():
        if give_up is not None:  # the failures already final count against the allowance
            give_up = int(give_up) - int(np.count_nonzero(m & ~rep.converged & ~todo))
        part = _substep_cells(b, dE, todo, give_up)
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
    sticky = kn_.ERR_LOST_CONTACT | kn_.ERR_NO_MATE  # per solve, not for ever
    batch.err_np[m] &= ~(kn_.ERR_NOT_CONVERGED | kn_.ERR_NONFINITE | kn_.ERR_KRYLOV
                         | kn_.ERR_STALLED | kn_.ERR_LOOSE | sticky)
    err = batch.host(batch.err)
    if np.any(err[m] & sticky):
        err[m] &= ~sticky
        batch.err.from_numpy(err)


def _solve_whole(batch, dE, m, restarts) -> StepReport:
    """The masked cells from their committed state under their whole step strain
    (``restarts``: (C,) bool, the cells allowed to restart)."""
    restored = np.isin(np.arange(batch.C), list(batch._pre_restart))
    batch.sens_ok &= ~restored  # their sensitivity belonged to a restarted reference
    batch._restore_cells(m)  # a re-solve starts from the committed state, not a restart
    pred = predictor_of(batch, np.broadcast_to(dE, (batch.C, 2, 2)), m)
    _begin(batch, dE, m)
    return _restart_stalled(batch, m, equilibrate(batch, m, predictor=pred), restarts)


def _restart_stalled(batch, m, rep: StepReport, restarts=True) -> StepReport:
    """Up to ``settings.max_restarts`` equilibrium restarts of the stalled cells (of those
    in ``restarts``: a (C,) bool mask, or a bool for all)."""
    rep.restarts = np.zeros(batch.C, dtype=np.int64)
    allowed = np.broadcast_to(np.asarray(restarts, dtype=bool), (batch.C,))
    for _ in range(batch.settings.max_restarts):
        stuck = m & allowed & ~rep.converged & ((rep.error & kn_.ERR_STALLED) != 0) \
            & ((rep.error & kn_.ERR_NONFINITE) == 0)
        if not stuck.any():
            break
        batch.restart_from_trial(stuck)
        batch.err_np[stuck] = 0
        again = equilibrate(batch, stuck)
        again.restarts = np.ones(batch.C, dtype=np.int64)
        _merge(rep, again, stuck)
    return rep


def _substep_cells(batch, dE, m, give_up: int | None = None) -> StepReport:
    """The masked cells from their committed state along their step strain in sub-steps.

    Each cell goes its own way along the step, as fractions t of it: a kept path
    (``batch.cell_path``, from an earlier solve of this step) gives its breakpoints;
    otherwise it starts with half the step, and a sub-step size is doubled after two
    successes in a row. A sub-step that fails is cut in half and tried again from the
    same reference (the failed trial is thrown away), down to the floor of
    ``1 / settings.max_substeps`` of the step; only sub-steps at the floor may restart
    (``settings.max_restarts``: a restart keeps the extra breaks of an overshooting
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
        return _in_compact_batch(b, dE, m, give_up)
    C, st = b.C, b.settings
    floor = 1.0 / st.max_substeps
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
        part = _restart_stalled(b, go, equilibrate(b, go, relaxations, steps), at_floor)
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
        out = lost & (at_floor | ((part.error & kn_.ERR_NONFINITE) != 0))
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
            rep.error[go] |= kn_.ERR_NOT_CONVERGED | kn_.ERR_ABANDONED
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


def _in_compact_batch(batch, dE, m, give_up: int | None = None) -> StepReport:
    """:func:`_substep_cells` of the masked cells, run in a batch of only them
    (:mod:`taichi_gem.cell.compact`: the same bits, without the other cells' loops and launches);
    the report is mapped back to the big batch's cells."""
    from taichi_gem.cell import compact

    cells = np.flatnonzero(m)
    sub = compact.extract(batch, cells)
    part = _substep_cells(sub, np.asarray(dE)[cells], np.ones(sub.C, dtype=bool), give_up)
    compact.write_back(batch, sub, cells)
    rep = _empty_report(batch.C)
    for name in ("converged", "residual", "error", "substeps") + _COUNTS:
        getattr(rep, name)[cells] = getattr(part, name)
    rep.rebuilds = part.rebuilds
    return rep


# --------------------------------------------------------------------------- tangent
def tangent(batch, mask=None) -> np.ndarray:
    """Consistent tangent C = dSigma/dE (C, 3, 3), Voigt [11, 22, 12], engineering shear.

    Static condensation with the final contact status: for each strain component a,
    solve K_T z_a = dr/dE_a (PCG where K_T is symmetric: no sliding contact, no
    tangential force and a zero step; BiCGSTAB otherwise), then
    C[:, a] = dSigma/dE_a + dSigma/du . z_a. Call after a converged solve. The solves'
    tolerance is ``settings.tangent_rtol``, but not below ``TANGENT_RTOL_EPS`` units of
    roundoff of the batch's precision (float32: 1.2e-4; float64: no change). With
    ``settings.tangent_lu`` a cell whose Krylov solve misses it (a collapsing cell: K_T
    near-singular or indefinite) is solved by a sparse LU of its assembled K_T (scipy;
    ``batch.tangent_direct`` (C,) marks them).
    Cells that miss it even so get ``ERR_KRYLOV``; ``batch.tangent_relres`` (C,) holds
    each cell's worst relative residual of the three solves (NaN if one broke down).
    """
    b = batch
    st = b.settings
    rtol = max(st.tangent_rtol, TANGENT_RTOL_EPS * float(np.finfo(b.npf).eps))
    mask = b.mask(mask).astype(bool)
    out = np.zeros((b.C, 3, 3))
    sym = _symmetric_cells(b) & mask
    op = StiffnessOperator(b, "KT", st.reg)
    x = b.work["x"]
    rhs = b.res  # scratch: residual is recomputed by the next update
    zero = b.work["t"]
    prepare_operators(b, mask, st.tangent_slip_reg)
    b.tangent_relres = np.zeros(b.C)  # worst relative residual of the three solves (NaN kept)
    b.tangent_direct = np.zeros(b.C, dtype=bool)  # cells solved by sparse LU (some direction)
    factors = {}  # cell -> (K_T, its LU) or None (singular), for the three directions
    sens_ok = mask.copy()  # cells whose three solves converged: their du/dE is kept
    warm = mask & b.sens_ok if b.sens_np is not None else None
    for a in range(3):
        relres = np.zeros(b.C)
        b.upload(b.dEdir, np.broadcast_to(VOIGT_UNITS[a], (b.C, 2, 2)))
        zero.fill(0)
        b.set_active(mask)
        ks.jacobian_response(b.M, b.d_cell, b.active, b.dEdir, 1, b.e_cnt, b.e_j, b.e_own,
                             b.l0vec, b.kt_J, zero, b.qc, b.serial)
        ks.gather_apply(b.M, b.d_cell, b.active, b.kn, 0.0, b.e_cnt, b.e_own, b.e_mate, b.qc,
                        zero, rhs, b.serial)
        kk.lincomb(b.d_cell, b.active, _scal(b, -1.0), rhs, _scal(b, 0.0, "b"), rhs, rhs,
                   b.serial)  # -gather
        x0, shrink = _warm_start(b, op, rhs, warm, a)  # solve for x - x0 if warm
        rtol_c = rtol / shrink  # |rhs - K x0| = shrink |rhs|: the same |K x - rhs|
        ok = np.zeros(b.C, dtype=bool)
        if sym.any():
            kr = pcg(b, op, rhs, x, sym, rtol_c, TANGENT_KRYLOV * st.max_krylov)
            ok |= kr.converged
            relres = np.where(sym, kr.relres, relres)
        # non-symmetric cells, and symmetric ones whose K_T is indefinite (PCG failed)
        rest = mask & ~ok
        if rest.any():
            # long solves: shared out to the threads even in a serial batch
            kr = bicgstab(b, op, rhs, x, rest, rtol_c, TANGENT_KRYLOV * st.max_krylov,
                          parallel_cells=not b.serial or int(rest.sum()) >= 2)
            ok |= kr.converged
            relres = np.where(rest, kr.relres, relres)
        # both Krylov methods missed (a collapsing cell, K_T near-singular or indefinite):
        # a sparse LU of the cell's assembled K_T, the same operator
        direct = mask & ~ok
        if st.tangent_lu and direct.any():
            used, relres = _direct_solves(b, rhs, x, direct, relres, factors)
            ok |= direct & (relres <= rtol_c)
            b.tangent_direct |= used
        relres = relres * shrink  # relative to |rhs| again
        if x0 is not None:
            xs = b.host(x)
            xs += x0.astype(xs.dtype)
            b.upload(x, xs)
        b.err_np[mask & ~ok] |= kn_.ERR_KRYLOV
        b.tangent_relres = np.where(relres <= b.tangent_relres, b.tangent_relres, relres)
        b.set_active(mask)
        kk.remove_mean_translation(b.d0, b.nd, b.active, x, b.serial)
        if b.sens_np is None:
            b.sens_np = np.zeros((b.n, 3, 3))
        rows = np.repeat(mask, b.nd_np)
        b.sens_np[rows, :, a] = b.host(x)[rows]  # du/dE_a: the next solve's predictor
        sens_ok &= ok
        ks.jacobian_response(b.M, b.d_cell, b.active, b.dEdir, 1, b.e_cnt, b.e_j, b.e_own,
                             b.l0vec, b.kt_J, x, b.qc, b.serial)
        ks.cell_stress_linear(b.M, b.d0, b.nd, b.active, b.H0, b.dE, b.dEdir, b.e_cnt, b.e_j,
                              b.e_own, b.status, b.N, b.T, b.nvec, b.lvec, b.l0vec, b.sigma, x,
                              b.qc, b.dsigma, b.serial)
        out[:, :, a] = tensor_to_voigt_stress(b.host(b.dsigma).astype(np.float64))
    b.sens_ok = np.where(mask, sens_ok, b.sens_ok)
    # the residual scratch was overwritten: restore it
    update_contacts(b, mask)
    out[~mask] = 0.0
    return out


def _warm_start(b, op, rhs, warm, a):
    """Make ``rhs`` the residual rhs - K x0 of the last tangent's solution x0 (direction
    ``a``) for the cells of ``warm`` ((C,) bool or None); returns (x0 (n, 3) or None,
    shrink (C,) = |rhs - K x0| / |rhs|, 1 where not warm). A cell whose x0 does not lower
    the residual starts at zero."""
    one = np.ones(b.C)
    if warm is None or not warm.any():
        return None, one
    rows = np.repeat(warm, b.nd_np)
    x0 = np.zeros((b.n, 3))
    x0[rows] = b.sens_np[rows, :, a]
    v, y = b.work["p"], b.work["q"]
    b.upload(v, x0)
    b.set_active(warm)
    op.apply(v, y)
    r = b.host(rhs).astype(np.float64)
    r0 = r - b.host(y).astype(np.float64)
    starts = np.concatenate([[0], np.cumsum(b.nd_np)[:-1]])
    n_r = np.sqrt(np.add.reduceat((r * r).sum(axis=1), starts))
    n_r0 = np.sqrt(np.add.reduceat((r0 * r0).sum(axis=1), starts))
    use = warm & (n_r0 < n_r)
    if not use.any():
        return None, one
    rows = np.repeat(use, b.nd_np)
    x0[~rows] = 0.0
    r[rows] = r0[rows]
    b.upload(rhs, r)
    return x0, np.where(use, n_r0 / np.where(n_r > 0, n_r, 1.0), 1.0)


def _direct_solves(b, rhs, x, cells, relres, factors):
    """K_T x = rhs by sparse LU (scipy) for the masked cells.

    A cell's x is replaced where the LU's relative residual |K_T x - rhs| / |rhs| beats
    its Krylov one (``relres``, (C,), NaN if that broke down); a singular K_T or a
    non-finite LU solution keeps the Krylov x. ``factors`` caches each cell's (K_T, LU)
    across the three directions (None: exactly singular). Returns (used, relres): (C,)
    bool, the cells whose x now comes from the LU, and the updated relative residuals.
    """
    import scipy.sparse.linalg as spla

    from taichi_gem.cell.assemble import cell_kts

    idx = [int(c) for c in np.flatnonzero(cells)]
    new = [c for c in idx if c not in factors]
    for c, K in zip(new, cell_kts(b, new)):
        try:
            factors[c] = (K, spla.splu(K.tocsc()))
        except RuntimeError:  # "Factor is exactly singular"
            factors[c] = None
    r = b.host(rhs).astype(np.float64)
    xs = b.host(x)
    relres = relres.copy()
    used = np.zeros(b.C, dtype=bool)
    for c in idx:
        if factors[c] is None:
            continue
        K, lu = factors[c]
        sl = b.cell_slice(c)
        rc = r[sl].ravel()
        xc = lu.solve(rc)
        nr = float(np.linalg.norm(rc))
        rel = float(np.linalg.norm(K @ xc - rc)) / nr if nr > 0 else 0.0
        if np.all(np.isfinite(xc)) and not rel >= relres[c]:  # better, or Krylov broke down
            xs[sl] = xc.reshape(-1, 3)
            relres[c], used[c] = rel, True
    if used.any():
        x.from_numpy(xs.astype(b.npf))
    return used, relres


def _symmetric_cells(b) -> np.ndarray:
    """Cells whose exact Jacobian is symmetric: zero step, no slip, no tangential force."""
    M = b.M
    T = b.entries(b.T)
    status = b.entries(b.status)
    own = b.entries(b.e_own)
    cnt = b.host(b.e_cnt)
    valid = (np.arange(M)[None, :] < cnt[:, None]) & (own != 0) & (status != 0)
    bad_disk = np.any(valid & ((np.abs(T) > 0) | (status == 2)), axis=1)
    du = np.abs(b.host(b.du)).max(axis=1)
    cell = np.repeat(np.arange(b.C), b.nd_np)
    bad = np.zeros(b.C, dtype=bool)
    np.logical_or.at(bad, cell, bad_disk | (du > 0))
    step = np.abs(b.dE_np).reshape(b.C, -1).max(axis=1) > 0
    return ~bad & ~step
