"""Assembled (scipy.sparse) stiffness of one cell: the oracle and the baseline.

The same iteration matrix K_S as :mod:`taichi_gem.cell.kernels.stiffness`, built from a
cell's contact list with NumPy: per contact the 6x6 block B^T D B with
B mapping the two disks' generalized displacements (u1, u2, r*omega) to
(n.dl, t.dl - dW) and D = diag(kn, kt_eff): the paper's (A.15), with kt_eff = kt on
sticking and bonded contacts and ``slip_factor * kt`` on sliding ones (as the kernels'
``ks_tangential``). Used to check the
matrix-free PCG against a direct solve, and as the loop-over-cells baseline of
``benchmarks/bench_cell.py``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from taichi_gem.cell.contact_law import BONDED, OPEN, STICK


def assemble_ks(n_disks, i, j, status, N, nvec, dist, kn, kt, reg=0.0,
                slip_factor=1.0) -> sp.csr_matrix:
    """K_S of one cell, (3 n, 3 n) CSR, dofs (u1, u2, r*omega) per disk.

    Parameters
    ----------
    n_disks : int
    i, j : (m,) int
        Owner and partner disk of each contact (local indices).
    status : (m,) int
        Contact status codes of :mod:`taichi_gem.cell.contact_law`.
    N : (m,) float
        Normal force, N.
    nvec : (m, 2) float
        Unit normal i -> j.
    dist : (m,) float
        |l|, mm.
    kn, kt : float
        Spring stiffness, N/mm.
    reg : float
        reg * kn is added on the diagonal.
    slip_factor : float
        Fraction of kt a sliding contact keeps (``SolverSettings.slip_factor``).
    """
    keep = status != OPEN
    i, j, status, N, nvec, dist = i[keep], j[keep], status[keep], N[keep], nvec[keep], dist[keep]
    m = len(i)
    n = nvec
    t = np.column_stack([-n[:, 1], n[:, 0]])
    # B rows act on [u_i(2), w_i, u_j(2), w_j]
    B = np.zeros((m, 2, 6))
    B[:, 0, 0:2] = -n
    B[:, 0, 3:5] = n
    B[:, 1, 0:2] = -t
    B[:, 1, 3:5] = t
    B[:, 1, 2] = -1.0
    B[:, 1, 5] = -1.0
    kte = np.where((status == STICK) | (status == BONDED), kt, slip_factor * kt)
    D = np.zeros((m, 2, 2))
    D[:, 0, 0] = kn
    D[:, 1, 1] = kte
    Ke = np.einsum("mai,mab,mbj->mij", B, D, B)
    dofs = np.concatenate([3 * i[:, None] + np.arange(3), 3 * j[:, None] + np.arange(3)], axis=1)
    rows = np.repeat(dofs, 6, axis=1).ravel()
    cols = np.tile(dofs, (1, 6)).ravel()
    K = sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(3 * n_disks, 3 * n_disks)).tocsr()
    if reg:
        K = K + reg * kn * sp.identity(3 * n_disks, format="csr")
    return K


def direct_increment(K, rhs) -> np.ndarray:
    """Solve K x = rhs by sparse LU and remove the mean translation (<u1> = 0, (24))."""
    x = spla.spsolve(K.tocsc(), rhs).reshape(-1, 3)
    x[:, :2] -= x[:, :2].mean(axis=0)
    return x


def cell_ks(batch, c, reg=None) -> sp.csr_matrix:
    """K_S of cell c of a batch, assembled from its current trial contacts (the batch's
    ``settings.slip_factor`` on sliding contacts)."""
    con = batch.contacts(c)
    sl = batch.cell_slice(c)
    reg = batch.settings.reg if reg is None else reg
    dist = np.linalg.norm(con["l"], axis=1)
    return assemble_ks(sl.stop - sl.start, con["i"], con["j"], con["status"], con["N"],
                       con["n"], dist, batch.params[c].kn, batch.params[c].kt, reg,
                       batch.settings.slip_factor)


def cell_kt(batch, c, reg=None) -> sp.csr_matrix:
    """Exact Jacobian K_T of cell c assembled from the per-entry blocks J_e.

    (K v)_i = sum_e J_e (v_j[:2] - v_i[:2], v_i[2] + v_j[2]) + reg kn v_i, so block (i, i)
    gets J_e S and block (i, j) gets J_e, with S = diag(-1, -1, 1). Call after
    :func:`taichi_gem.cell.contacts.prepare_operators`.
    """
    return cell_kts(batch, [c], reg)[0]


def cell_kts(batch, cells, reg=None) -> list:
    """:func:`cell_kt` of each of ``cells`` (one copy of the batch's entry arrays)."""
    M = batch.M
    cnt_all = batch.host(batch.e_cnt)
    J_all = batch.entries(batch.kt_J)
    jj_all = batch.entries(batch.e_j)
    reg = batch.settings.reg if reg is None else reg
    S = np.diag([-1.0, -1.0, 1.0])
    out = []
    for c in cells:
        sl = batch.cell_slice(c)
        n = sl.stop - sl.start
        cnt = cnt_all[sl]
        J = J_all[sl].astype(np.float64)
        jj = jj_all[sl] - sl.start
        valid = np.arange(M)[None, :] < cnt[:, None]
        ii, qq = np.nonzero(valid)
        Je = J[ii, qq]
        blocks = np.concatenate([Je @ S, Je])
        bi = np.concatenate([ii, ii])
        bj = np.concatenate([ii, jj[ii, qq]])
        three = np.arange(3)
        rows = 3 * bi[:, None, None] + three[None, :, None] + 0 * three[None, None, :]
        cols = 3 * bj[:, None, None] + three[None, None, :] + 0 * three[None, :, None]
        K = sp.coo_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, 3 * n))
        out.append((K + reg * batch.params[c].kn * sp.identity(3 * n)).tocsr())
    return out
