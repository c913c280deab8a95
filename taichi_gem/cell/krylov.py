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

from taichi_gem.cell.kernels import krylov as kk
from taichi_gem.cell.kernels import stiffness as ks
from taichi_gem.runtime.backend import cell_loops


POLL_EVERY = 2  # BiCGSTAB iterations between polls of the cells' active flags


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
    must be current: :func:`taichi_gem.cell.contacts.prepare_operators` after every contact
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
                        b.ks_n, b.ks_k, v, y, b.serial)
        else:
            ks.apply_kt(b.M, b.d_cell, b.active, b.kn, self.reg, b.shift, b.e_cnt, b.e_j,
                        b.kt_J, v, y, b.serial)


def _dot(batch, a, c, out_key="d"):
    out = batch.cell_scal[out_key]
    kk.cell_dot(batch.d0, batch.nd, batch.active, a, c, out, batch.serial)
    return batch.host(out).astype(np.float64)


def _lincomb(batch, alpha, x, beta, y, out):
    a = batch.cell_scal["a"]
    bb = batch.cell_scal["b"]
    batch.upload(a, alpha)
    batch.upload(bb, beta)
    kk.lincomb(batch.d_cell, batch.active, a, x, bb, y, out, batch.serial)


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
    kk.precondition(batch.d_cell, batch.active, batch.Minv, r, z, batch.serial)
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
        kk.precondition(batch.d_cell, batch.active, batch.Minv, r, z, batch.serial)
        rz_new = _dot(batch, r, z)
        beta = _safe_div(rz_new, rz)
        rz = rz_new
        _lincomb(batch, ones, z, beta, p, p)
    batch.set_active(mask)
    return KrylovResult(iters, relres, conv)


def bicgstab(batch, op, rhs, x, mask, rtol, maxit, parallel_cells=None) -> KrylovResult:
    """Solve K x = rhs per cell with right-preconditioned BiCGSTAB (x starts at zero)
    to the relative residual ``rtol`` (scalar, or (C,): each cell its own).

    ``op`` must be the exact Jacobian (kind 'KT', the only non-symmetric operator): its
    matvec is fused into the iteration. With ``backend.cell_loops()`` (the CPU) each
    cell's whole solve runs in one thread, one launch in all
    (:func:`kernels_krylov.bicg_kt_cells`); otherwise the per-cell scalars live on the
    device (``bicg_init``, ``bicg_kt_first``, ``bicg_kt_second``): two launches per
    iteration, the host polling only the cells' active flags. The same iterates either way.
    ``parallel_cells`` (the per-cell form): the cells' solves shared out to the threads
    (default: unless the batch is serial); a serial batch's long solves (the tangent's)
    gain from it, its Newton directions (a few iterations a cell) do not.
    """
    if op.kind != "KT":
        raise ValueError(f"bicgstab takes the exact Jacobian (kind 'KT'), got {op.kind!r}")
    b = batch
    w = b.work
    r, rhat, p, v, s, t, z = w["r"], w["rhat"], w["p"], w["v"], w["s"], w["t"], w["z"]
    phat = w["q"]
    mask = np.asarray(mask, dtype=bool)
    st, conv, iters = b.bicg_state, b.bicg_conv, b.bicg_iters
    b.upload(b.bicg_rtol, np.broadcast_to(np.asarray(rtol, dtype=b.npf), (b.C,)))
    rtol = b.bicg_rtol
    b.set_active(mask)
    if cell_loops():  # each cell's whole solve in one thread (CPU)
        if parallel_cells is None:
            parallel_cells = not b.serial
        kk.bicg_kt_cells(b.d0, b.nd, b.active, rtol, int(maxit), st, b.Minv, b.kn, op.reg,
                         b.shift, b.e_cnt, b.e_j, b.kt_J, rhs, x, r, rhat, p, phat, v, s, z, t,
                         conv, iters, not parallel_cells)
        b.forget_active()
        return _bicg_result(b, mask)
    kk.bicg_init(b.d0, b.nd, b.active, rhs, x, r, rhat, p, v, st, conv, iters, b.serial)
    b.forget_active()  # bicg_init and the iterations clear the flags of converged cells
    for k in range(maxit):
        if k % POLL_EVERY == 0 and not b.host(b.active).any():
            break
        kk.bicg_kt_first(b.d0, b.nd, b.d_cell, b.active, rtol, st, b.Minv, b.kn, op.reg,
                         b.shift, b.e_cnt, b.e_j, b.kt_J, r, rhat, p, phat, v, s, x, conv, iters,
                         b.serial)
        kk.bicg_kt_second(b.d0, b.nd, b.d_cell, b.active, rtol, st, b.Minv, b.kn, op.reg,
                          b.shift, b.e_cnt, b.e_j, b.kt_J, s, z, t, rhat, x, r, conv, b.serial)
    return _bicg_result(b, mask)


def _bicg_result(b, mask) -> KrylovResult:
    b.set_active(mask)
    relres = b.host(b.bicg_state)[:, 5].astype(np.float64)
    ok = mask & (b.host(b.bicg_conv) != 0)
    return KrylovResult(np.where(mask, b.host(b.bicg_iters), 0).astype(np.int64),
                        np.where(mask, relres, 0.0), ok)
