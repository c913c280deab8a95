"""Pseudo-dynamic relaxation (FIRE) of stalled cells: the fallback of the equilibrium solve.

Near an instability (a force chain buckles, a disk is squeezed out of its cage) a cell's
step may have no equilibrium near the current iterate, and the Newton iteration stalls at
a local minimum of its residual norm. Damped pseudo-dynamics follows the out-of-balance
forces instead, as the physical (quasi-static) system would, until it settles near the
next stable equilibrium; the Newton iteration then resumes from there.

The dynamics is FIRE (Bitzek et al., PRL 97, 170201, 2006) on the trial fluctuations du
of the step map, with the block-Jacobi diagonal of K_S plus ``relax_mass_floor`` kn I as
the mass matrix (so a pseudo time step of order 1 is stable whatever kn and the disk
sizes, also for a disk with a direction of no stiffness, which would otherwise have no
mass there):

    a = M^-1 r(du),   v <- (1 - alpha) v + alpha |v| a/|a|  when  P = v . r > 0,
    v <- 0, dt <- dt/2, alpha <- alpha0                      when  P <= 0,
    v <- v + dt a,    du <- du + dt v (each disk capped at max_step_fraction r).

Every quantity is per cell (its own dt, alpha, counter), so a cell's path does not depend
on which other cells relax with it.
"""

from __future__ import annotations

import numpy as np

from taichi_gem.cell import contacts
from taichi_gem.cell.kernels import krylov as kk
from taichi_gem.cell.kernels import relax as kr
from taichi_gem.runtime.backend import cell_loops

DT0, DT_MAX = 0.1, 1.0  # pseudo time steps (mass = K_S diagonal blocks)
N_MIN, F_INC, F_DEC, ALPHA0, F_ALPHA = 5, 1.1, 0.5, 0.1, 0.99  # FIRE's published values
CHECK_EVERY = 10  # iterations between residual checks and neighbour-list checks


def relax(batch, cells, target, max_steps) -> np.ndarray:
    """Relax the masked cells until their residual ratio is below ``target`` (or
    ``max_steps`` pseudo-time steps: an int, or (C,) ints per cell). Returns the (C,)
    number of steps taken.

    On return the cells' contacts and residuals are current (``batch.res``,
    ``batch.resmax_np``, ...), and their operators must be prepared again.
    """
    b = batch
    st = b.settings
    C = b.C
    act = np.asarray(cells, dtype=bool).copy()
    steps = np.zeros(C, dtype=np.int64)
    if not act.any():
        return steps
    cap = np.broadcast_to(np.asarray(max_steps, dtype=np.int64), (C,))
    v, z = b.fire_v, b.work["z"]
    # the FIRE scalars in the batch's precision, as fire_steps keeps them: the same bits
    f = b.npf
    dt = np.full(C, DT0, dtype=f)
    alpha = np.full(C, ALPHA0, dtype=f)
    npos = np.zeros(C, dtype=np.int64)
    b.set_active(act)
    kk.lincomb(b.d_cell, b.active, contacts.cell_scalar(b, 0.0), v, contacts.cell_scalar(b, 0.0, "b"), v, v,
               b.serial)
    contacts.update_contacts(b, act)
    contacts.prepare_operators(b, act, shift=b.settings.relax_mass_floor)
    if cell_loops():
        return _relax_in_chunks(b, act, target, cap, cells)
    for k in range(int(cap[act].max())):
        act &= steps < cap
        if not act.any():
            break
        if k % CHECK_EVERY == 0:
            act = _check(b, act, target, k)
            if not act.any():
                break
        b.set_active(act)
        kr.fire_power(b.d0, b.nd, b.active, b.Minv, b.res, v, z, b.fire_sums, b.serial)
        P, vv, zz = b.host(b.fire_sums).astype(f).T
        vv, zz = np.sqrt(np.maximum(vv, f(0.0))), np.sqrt(np.maximum(zz, f(0.0)))
        up = act & (P > 0)
        down = act & ~up
        mix = np.where(zz > 0, alpha * vv / np.where(zz > 0, zz, f(1.0)), f(0.0))
        npos[up] += 1
        grow = up & (npos > N_MIN)
        dt[grow] = np.minimum(dt[grow] * f(F_INC), f(DT_MAX))
        alpha_now = alpha.copy()
        alpha[grow] *= f(F_ALPHA)
        dt[down] *= f(F_DEC)
        alpha[down] = f(ALPHA0)
        npos[down] = 0
        # FIRE mixing (or v = 0 where P <= 0), then v += dt a and du += dt v
        coef = np.column_stack([np.where(up, f(1.0) - alpha_now, f(0.0)),
                                np.where(up, mix, f(0.0)), dt])
        b.upload(b.fire_coef, coef)
        kr.fire_move(b.d_cell, b.active, b.fire_coef, z, b.r, st.max_step_fraction, v, b.du,
                     b.serial)
        kk.remove_mean_translation(b.d0, b.nd, b.active, b.du, b.serial)
        contacts.update_contacts(b, act)
        steps[act] += 1
    contacts.residual_ratios(b, np.asarray(cells, dtype=bool))
    return steps


def _check(b, act, target, k) -> np.ndarray:
    """The check every CHECK_EVERY steps (step k): the cells still above ``target`` (and
    finite) stay active; after the first, stale neighbour lists are rebuilt and the
    operators (the FIRE mass) prepared again for them."""
    ratio, bad = contacts.residual_ratios(b, act)
    act = act & ~bad & (ratio > target)
    if act.any() and k > 0:
        stale = contacts.lists_stale(b, act)
        if stale.any():
            contacts.rebuild_neighbours(b, stale)
            contacts.update_contacts(b, stale)
        contacts.prepare_operators(b, act, shift=b.settings.relax_mass_floor)
    return act


def _relax_in_chunks(b, act, target, cap, cells) -> np.ndarray:
    """The loop of :func:`relax` with the CHECK_EVERY steps between two checks of a cell
    in one launch (kernels_relax.fire_steps, each cell in one thread): the same steps,
    checks and bits, without the host's part of every step."""
    st = b.settings
    C = b.C
    b.upload(b.fire_coef, np.tile(np.array([DT0, ALPHA0, 0.0]), (C, 1)))
    count = np.zeros((C, 3), dtype=np.int32)
    count[:, 2] = np.minimum(cap, np.iinfo(np.int32).max)
    counters = b.fire_counters()
    b.upload(counters, count)
    steps = np.zeros(C, dtype=np.int64)
    for k in range(0, int(cap[act].max()), CHECK_EVERY):
        act &= steps < cap
        if not act.any():
            break
        act = _check(b, act, target, k)
        if not act.any():
            break
        b.set_active(act)
        kr.fire_steps(CHECK_EVERY, N_MIN, F_INC, F_DEC, ALPHA0, F_ALPHA, DT_MAX,
                      st.max_step_fraction, b.d0, b.nd, b.active, b.fire_coef, counters,
                      b.Minv, b.res, b.fire_v, b.work["z"], b.r, b.s, b.du, b.H0, b.dE, b.kn,
                      b.kt, b.mu, b.e_cnt, b.e_j, b.e_k, b.e_own, b.e_mate, b.T0, b.bond0,
                      b.cnf, b.ctf, b.dref, b.N, b.T, b.status, b.bond, b.nvec, b.dist, b.lvec,
                      b.l0vec, b.features.bonds, b.serial)
        steps = b.host(counters)[:, 1].astype(np.int64)
    contacts.residual_ratios(b, np.asarray(cells, dtype=bool))
    return steps
