"""The contact state of a batch: neighbour lists, trial contact forces, residuals, stress.

The operations on a :class:`~taichi_gem.cell.batch.CellBatch`'s arrays that the container
(commit, revert, restore), the equilibrium solve (:mod:`taichi_gem.cell.solver`), the
relaxation (:mod:`taichi_gem.cell.relax`), the compact sub-batches
(:mod:`taichi_gem.cell.compact`) and the tangent (:mod:`taichi_gem.cell.tangent`) share. Each
takes the batch and a (C,) bool mask of the cells to act on; none iterates.

- :func:`rebuild_neighbours` / :func:`lists_stale`: cell lists in fractional coordinates
  (DESIGN.md section 3), history carried over to the new lists.
- :func:`update_contacts`: the contact law's return mapping (A.4)-(A.6) for every entry, and
  each disk's out-of-balance force (40).
- :func:`residual_stats` / :func:`residual_ratios`: the convergence measure, largest disk
  residual over the mean contact force.
- :func:`compute_stress`: the homogenised stress (34) and fabric (42).
- :func:`prepare_operators`: the coefficients of K_S and K_T (A.23) and the block-Jacobi
  preconditioner.
"""

from __future__ import annotations

import numpy as np
import taichi as ti

from taichi_gem.cell.kernels import contact as kc
from taichi_gem.cell.kernels import neighbors as kn_
from taichi_gem.cell.kernels import stiffness as ks
from taichi_gem.runtime import errors

VOIGT_UNITS = np.array(
    [[[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 1.0]], [[0.0, 0.5], [0.5, 0.0]]]
)


class CellTooSmall(ValueError):
    """A cell narrower than one interaction range (2 r_max + skin)."""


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
    area = np.linalg.det(Hp)  # signed: a flipped cell (det <= 0) has no width at all
    w1 = area / np.linalg.norm(Hp[:, :, 1], axis=1)  # distance between faces s1 = const
    w2 = area / np.linalg.norm(Hp[:, :, 0], axis=1)
    skin = b.settings.skin * b.rmean_np
    cutoff = 2.0 * b.rmax_np + skin
    small = mask & ((w1 < cutoff) | (w2 < cutoff))
    if small.any():
        c = int(np.argmax(small))
        if area[c] <= 0:
            raise CellTooSmall(f"cell {c} is flipped by its strain: det((I + dE) H0) = "
                               f"{area[c]:.4g} mm^2 <= 0")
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
        b.bin_capacity = total
        b.bin_cnt = ti.ndarray(ti.i32, shape=total)
        b.bin_start = ti.ndarray(ti.i32, shape=total)
        b.bin_fill = ti.ndarray(ti.i32, shape=total)
    b.upload(b.nbx, nbx)
    b.upload(b.nby, nby)
    b.upload(b.b0, b0)
    grown = False
    while True:
        old = snapshot_entries(b)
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
        if np.any(err[mask] & errors.ERR_OVERFLOW):
            grow_entries(b, old, int(np.ceil(b.M * 1.5)))
            grown = True
            b.err.from_numpy(err & ~errors.ERR_OVERFLOW)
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


def snapshot_entries(b):
    """Copies of the layout and committed history, for carrying history to a new list."""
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


def grow_entries(b, old, M_new):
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
    snapshot_entries(b)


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
    smin[np.linalg.det(F) <= 0] = 0.0  # a flip (even an isometric one) rebuilds, and is refused
    skin = b.settings.skin * b.rmean_np
    bound = 2.0 * drift + (1.0 - smin) * (2.0 * b.rmax_np + skin)
    return np.asarray(mask, dtype=bool) & (bound >= 0.999 * skin)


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


def residual_ratios(b, mask):
    """Largest disk residual over the mean contact force, per cell; keeps the parts."""
    rmax, fscale, bad = residual_stats(b, mask)
    b.resmax_np[mask] = rmax[mask]
    b.fscale_np[mask] = fscale[mask]
    scale = np.where(fscale > 0, fscale, b.kn_np * b.rmean_np)
    b.merit_np[mask] = (b.rnorm_np / scale)[mask]
    return rmax / scale, bad


def cell_scalar(b, value, key="a"):
    a = b.cell_scal[key]
    b.fill(a, value)
    return a


def compute_stress(batch, mask) -> None:
    """Sigma (34), fabric (42) and counts of the masked cells from the trial contacts."""
    b = batch
    b.set_active(mask)
    kc.cell_stress_fabric(b.M, b.d0, b.nd, b.active, b.H0, b.dE, b.e_cnt, b.e_own, b.status,
                          b.N, b.T, b.nvec, b.lvec, b.bond, b.sigma, b.fabric, b.counts, b.serial)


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
