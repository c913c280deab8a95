"""Batched, matrix-free Krylov solvers with per-cell convergence masks.

Each cell of the batch is an independent linear system; scalars (alpha, beta, ...) are
per cell, and a cell leaves the active set as soon as its own relative residual
|r| <= rtol |b| holds, after which it costs nothing. ``pcg`` needs a symmetric positive
(semi-)definite operator; ``bicgstab`` (right-preconditioned) takes the non-symmetric
exact Jacobian. Both use the per-disk 3x3 block-Jacobi preconditioner ``batch.Minv``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taichi_gem import kernels_krylov as kk
from taichi_gem import kernels_stiffness as ks


@dataclass
class KrylovResult:
    """Per-cell outcome: iterations, final relative residual, converged flag."""

    iterations: np.ndarray
    relres: np.ndarray
    converged: np.ndarray


class StiffnessOperator:
    """y = K v for the batch's current trial contacts.

    kind 'KS': symmetric iteration matrix; kind 'KT': exact Jacobian of the step map.
    ``reg`` adds reg * kn * v (rattlers, free rotations), the batch's per-cell ``shift``
    adds shift[c] * kn * v (the pseudo-time term of the Newton iteration; zero otherwise). The per-entry coefficients
    must be current: :func:`taichi_gem.solver.prepare_operators` after every contact
    update.
    """

    def __init__(self, batch, kind: str, reg: float):
        if kind not in ("KS", "KT"):
            raise ValueError(f"unknown operator kind {kind!r}")
        self.b = batch
        self.kind = kind
        self.reg = float(reg)

    def apply(self, v, y):
        b = self.b
        if self.kind == "KS":
            ks.apply_ks(b.M, b.d_cell, b.active, b.kn, self.reg, b.shift, b.e_cnt, b.e_j,
                        b.ks_n, b.ks_k, v, y)
        else:
            ks.apply_kt(b.M, b.d_cell, b.active, b.kn, self.reg, b.shift, b.e_cnt, b.e_j,
                        b.kt_J, v, y)


def _dot(batch, a, c, out_key="d"):
    out = batch.cell_scal[out_key]
    kk.cell_dot(batch.d0, batch.nd, batch.active, a, c, out)
    return out.to_numpy().astype(np.float64)


def _lincomb(batch, alpha, x, beta, y, out):
    a = batch.cell_scal["a"]
    bb = batch.cell_scal["b"]
    a.from_numpy(np.asarray(alpha, dtype=batch.npf))
    bb.from_numpy(np.asarray(beta, dtype=batch.npf))
    kk.lincomb(batch.d_cell, batch.active, a, x, bb, y, out)


def _safe_div(a, b):
    out = np.zeros_like(a)
    nz = b != 0
    out[nz] = a[nz] / b[nz]
    return out


def pcg(batch, op, rhs, x, mask, rtol, maxit) -> KrylovResult:
    """Solve K x = rhs per cell (x starts at zero), block-Jacobi preconditioned CG.

    ``rhs`` and ``x`` are (n, 3) ndarrays; ``mask`` the (C,) cells to solve.
    """
    w = batch.work
    r, z, p, q = w["r"], w["z"], w["p"], w["q"]
    mask = np.asarray(mask, dtype=bool)
    C = batch.C
    zeros = np.zeros(C)
    ones = np.ones(C)
    batch.set_active(mask)
    _lincomb(batch, zeros, rhs, zeros, rhs, x)  # x = 0
    _lincomb(batch, ones, rhs, zeros, rhs, r)  # r = b
    bnorm = np.where(mask, np.sqrt(np.abs(_dot(batch, r, r))), 0.0)
    kk.precondition(batch.d_cell, batch.active, batch.Minv, r, z)
    _lincomb(batch, ones, z, zeros, z, p)
    rz = _dot(batch, r, z)
    iters = np.zeros(C, dtype=np.int64)
    relres = np.zeros(C)
    act = mask & (bnorm > 0)
    conv = mask & ~act
    for _ in range(maxit):
        if not act.any():
            break
        batch.set_active(act)
        op.apply(p, q)
        pq = _dot(batch, p, q)
        alpha = _safe_div(rz, pq)
        _lincomb(batch, ones, x, alpha, p, x)
        _lincomb(batch, ones, r, -alpha, q, r)
        rr = _dot(batch, r, r, "c")
        iters[act] += 1
        relres[act] = np.sqrt(np.abs(rr[act])) / bnorm[act]
        done = act & ((relres <= rtol) | (pq <= 0))
        conv |= act & (relres <= rtol)
        act = act & ~done
        if not act.any():
            break
        batch.set_active(act)
        kk.precondition(batch.d_cell, batch.active, batch.Minv, r, z)
        rz_new = _dot(batch, r, z)
        beta = _safe_div(rz_new, rz)
        rz = rz_new
        _lincomb(batch, ones, z, beta, p, p)
    batch.set_active(mask)
    return KrylovResult(iters, relres, conv)


def bicgstab(batch, op, rhs, x, mask, rtol, maxit) -> KrylovResult:
    """Solve K x = rhs per cell with right-preconditioned BiCGSTAB (x starts at zero).

    The vector updates and their reductions are fused into per-cell passes
    (:mod:`taichi_gem.kernels_krylov`): five launches per iteration besides the two
    matvecs and two preconditioner applications.
    """
    b = batch
    w = b.work
    r, rhat, p, v, s, t, z = w["r"], w["rhat"], w["p"], w["v"], w["s"], w["t"], w["z"]
    phat = w["q"]
    mask = np.asarray(mask, dtype=bool)
    C = b.C
    zeros, ones = np.zeros(C), np.ones(C)
    b.set_active(mask)
    _lincomb(b, zeros, rhs, zeros, rhs, x)
    _lincomb(b, ones, rhs, zeros, rhs, r)
    _lincomb(b, ones, rhs, zeros, rhs, rhat)
    _lincomb(b, zeros, rhs, zeros, rhs, p)
    _lincomb(b, zeros, rhs, zeros, rhs, v)
    bnorm = np.where(mask, np.sqrt(np.abs(_dot(b, r, r))), 0.0)
    rho_prev = np.ones(C)
    rho = bnorm**2  # rhat . r with rhat = r
    alpha = np.ones(C)
    omega = np.ones(C)
    iters = np.zeros(C, dtype=np.int64)
    relres = np.zeros(C)
    act = mask & (bnorm > 0)
    conv = mask & ~act
    cs = b.cell_scal
    for _ in range(maxit):
        if not act.any():
            break
        b.set_active(act)
        beta = _safe_div(rho, rho_prev) * _safe_div(alpha, omega)
        cs["a"].from_numpy(beta.astype(b.npf))
        cs["b"].from_numpy(omega.astype(b.npf))
        kk.bicg_direction(b.d_cell, b.active, cs["a"], cs["b"], r, v, p)
        kk.precondition(b.d_cell, b.active, b.Minv, p, phat)
        op.apply(phat, v)
        alpha = _safe_div(rho, _dot(b, rhat, v))
        cs["a"].from_numpy(alpha.astype(b.npf))
        kk.bicg_half_step(b.d0, b.nd, b.active, cs["a"], r, v, phat, s, x, cs["c"])
        ss = cs["c"].to_numpy().astype(np.float64)
        iters[act] += 1
        relres[act] = np.sqrt(np.abs(ss[act])) / bnorm[act]
        early = act & (relres <= rtol)
        conv |= early
        act2 = act & ~early
        if act2.any():
            b.set_active(act2)
            kk.precondition(b.d_cell, b.active, b.Minv, s, z)
            op.apply(z, t)
            kk.two_dots(b.d0, b.nd, b.active, t, s, cs["c"], cs["d"])
            omega = _safe_div(cs["d"].to_numpy().astype(np.float64),
                              cs["c"].to_numpy().astype(np.float64))
            cs["b"].from_numpy(omega.astype(b.npf))
            kk.bicg_full_step(b.d0, b.nd, b.active, cs["b"], s, t, z, rhat, x, r, cs["c"],
                              cs["d"])
            rr = cs["c"].to_numpy().astype(np.float64)
            rho_prev, rho = rho, cs["d"].to_numpy().astype(np.float64)
            relres[act2] = np.sqrt(np.abs(rr[act2])) / bnorm[act2]
            ok = act2 & (relres <= rtol)
            conv |= ok
            breakdown = act2 & ((rho == 0) | (omega == 0))
            act = act2 & ~ok & ~breakdown
        else:
            act = act2
    b.set_active(mask)
    return KrylovResult(iters, relres, conv)
