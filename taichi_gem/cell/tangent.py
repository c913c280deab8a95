"""The consistent tangent of a batch of cells: C = dSigma/dE by static condensation.

For each strain component a (Voigt [11, 22, 12], engineering shear) one batched solve
K_T z_a = dr/dE_a with the exact Jacobian of the step map at the converged contact status,
then C[:, a] = dSigma/dE_a + dSigma/du . z_a (paper 3.3 (IV); the linearisation of (34) and
(40)). The solutions z_a are kept (``batch.sens_np``): they are the linearised fluctuation
du/dE that the next equilibrium solve starts from (:func:`taichi_gem.cell.solver.predictor_of`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

from taichi_gem.cell.assemble import cell_kts
from taichi_gem.cell.contacts import (VOIGT_UNITS, cell_scalar, prepare_operators,
                                      tensor_to_voigt_stress, update_contacts)
from taichi_gem.cell.kernels import krylov as kk
from taichi_gem.cell.kernels import stiffness as ks
from taichi_gem.cell.krylov import StiffnessOperator, bicgstab, pcg
from taichi_gem.runtime import errors

TANGENT_KRYLOV = 20  # the condensation solves (tight tolerance) get this many times max_krylov


# the condensation solves stop at no less than this many units of roundoff: in float32 a
# tangent_rtol of 1e-8 is below what the arithmetic resolves, and BiCGSTAB iterated on
# noise until a near-breakdown step overflowed (NaN columns of C, measured)
TANGENT_RTOL_EPS = 1000.0


def consistent_tangent(batch, mask=None) -> np.ndarray:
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
    sym = symmetric_cells(b) & mask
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
        kk.lincomb(b.d_cell, b.active, cell_scalar(b, -1.0), rhs, cell_scalar(b, 0.0, "b"), rhs, rhs,
                   b.serial)  # -gather
        x0, shrink = warm_start(b, op, rhs, warm, a)  # solve for x - x0 if warm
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
            used, relres = direct_solves(b, rhs, x, direct, relres, factors)
            ok |= direct & (relres <= rtol_c)
            b.tangent_direct |= used
        relres = relres * shrink  # relative to |rhs| again
        if x0 is not None:
            xs = b.host(x)
            xs += x0.astype(xs.dtype)
            b.upload(x, xs)
        b.err_np[mask & ~ok] |= errors.ERR_KRYLOV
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


def warm_start(b, op, rhs, warm, a):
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


def direct_solves(b, rhs, x, cells, relres, factors):
    """K_T x = rhs by sparse LU (scipy) for the masked cells.

    A cell's x is replaced where the LU's relative residual |K_T x - rhs| / |rhs| beats
    its Krylov one (``relres``, (C,), NaN if that broke down); a singular K_T or a
    non-finite LU solution keeps the Krylov x. ``factors`` caches each cell's (K_T, LU)
    across the three directions (None: exactly singular). Returns (used, relres): (C,)
    bool, the cells whose x now comes from the LU, and the updated relative residuals.
    """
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


def symmetric_cells(b) -> np.ndarray:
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
