"""A few cells of a batch as a batch of their own, and back (docs/cell_solver.md, "Compact
sub-step solves").

The kernels loop over every disk and entry of a batch and skip the cells whose ``active``
flag is 0, so a solve of 3 cells out of 512 still pays 512 cells' loops and launches per
Krylov iteration. :func:`extract` copies the committed and trial state of some cells into a
new :class:`~taichi_gem.cell.batch.CellBatch` (disk and entry indices renumbered), where they
cost what they would alone; :func:`write_back` copies the result into the big batch.

Nothing a cell computes depends on the other cells of its batch (the reductions run over
each cell's own disks, in order), so a cell solved in the compact batch ends with the same
bits as in the big one (``tests/test_stability.py``). Arrays follow the layout of
:mod:`taichi_gem.cell.batch`: entry e = q n + i (slot q of disk i, n disks in the batch).
"""

from __future__ import annotations

import numpy as np

from taichi_gem.cell import contacts
from taichi_gem.cell.batch import CellBatch

# per-disk and per-entry arrays that hold the committed state, the neighbour lists and the
# trial fluctuation (the trial forces follow from them by contacts.update_contacts)
DISK_ARRAYS = ("s", "theta", "du", "s_build", "e_cnt")
ENTRY_ARRAYS = ("T0", "bond0", "cnf", "ctf", "dref", "e_k", "e_own")


def _disks(batch, cells) -> np.ndarray:
    """Disk indices (into ``batch``) of ``cells``, cell after cell."""
    return np.concatenate([np.arange(batch.d0_np[c], batch.d0_np[c] + batch.nd_np[c])
                           for c in cells])


def _entries(batch, name) -> np.ndarray:
    """Entry array ``name`` as numpy (M, n, ...), slot-major as stored."""
    a = getattr(batch, name).to_numpy()
    return a.reshape((batch.M, batch.n) + a.shape[1:])


def _renumber(key, a, src, dst, to_dst):
    """Entry values ``a`` of array ``key`` from ``src``'s numbering into ``dst``'s:
    partner disks j -> to_dst[j]; mate entries q n_src + j -> q n_dst + to_dst[j] (-1, no
    mate, stays); other arrays unchanged. Slots past a disk's count may map to garbage."""
    if key == "e_j":
        return to_dst[a]
    if key == "e_mate":
        q, j = np.divmod(np.maximum(a, 0), src.n)
        return np.where(a >= 0, q * dst.n + to_dst[j], -1)
    return a


def _copy_cells(src, dst, src_cells, dst_cells) -> None:
    """Copy the state of ``src_cells`` of batch ``src`` onto ``dst_cells`` of ``dst`` (the
    same packings, in order; ``dst.M >= src.M``). Entry slots past a disk's count are left
    as they were in ``dst``; partner disks and mate entries are renumbered."""
    ds, dd = _disks(src, src_cells), _disks(dst, dst_cells)
    to_dst = np.full(src.n, -1, dtype=np.int64)
    to_dst[ds] = dd
    cnt = src.e_cnt.to_numpy()[ds]
    valid = np.arange(src.M)[:, None] < cnt[None, :]  # (M_src, disks)
    for k in DISK_ARRAYS:
        a = getattr(dst, k).to_numpy()
        a[dd] = getattr(src, k).to_numpy()[ds]
        getattr(dst, k).from_numpy(a)
    for k in ENTRY_ARRAYS + ("e_j", "e_mate"):
        a = _renumber(k, _entries(src, k)[:, ds], src, dst, to_dst)
        b = _entries(dst, k)
        view = b[: src.M, dd]
        b[: src.M, dd] = np.where(valid.reshape(valid.shape + (1,) * (a.ndim - 2)), a, view)
        getattr(dst, k).from_numpy(b.reshape((-1,) + b.shape[2:]))
    err = dst.err.to_numpy()
    err[dst_cells] = src.err.to_numpy()[src_cells]
    dst.err.from_numpy(err)
    for k in ("H0_np", "H_build_np", "dE_np", "err_np"):
        getattr(dst, k)[dst_cells] = getattr(src, k)[src_cells]
    for cs, cd in zip(src_cells, dst_cells):
        dst.cell_path.pop(int(cd), None)
        if int(cs) in src.cell_path:
            dst.cell_path[int(cd)] = list(src.cell_path[int(cs)])
    dst.H0.from_numpy(dst.H0_np.astype(dst.npf))
    dst.dE.from_numpy(dst.dE_np.astype(dst.npf))
    dst.forget_active()


def _renumbered(state: dict, src, c_src: int, dst, c_dst: int) -> dict:
    """A ``CellBatch._cell_state`` of cell ``c_src`` of ``src`` as one of ``c_dst`` of
    ``dst``: partner disks and mate entries renumbered (the same neighbour lists, so the
    cell restored from it is the cell it was, bit for bit); slots past a disk's count
    take what ``dst`` holds there now, as :func:`_copy_cells` leaves them."""
    M = int(state["M"])
    here = dst._cell_state(c_dst)
    valid = np.arange(M)[:, None] < state["e_cnt"][None, :]  # (M, disks of the cell)
    to_dst = np.full(src.n, -1, dtype=np.int64)
    to_dst[src.cell_slice(c_src)] = np.arange(dst.cell_slice(c_dst).start,
                                              dst.cell_slice(c_dst).stop)
    out = dict(state)
    for k in dst._RESTART_ENTRY:
        new = _renumber(k, state[k], src, dst, to_dst)
        v = valid.reshape(valid.shape + (1,) * (new.ndim - 2))
        out[k] = np.where(v, new, here[k][:M])
    return out


def extract(batch, cells) -> CellBatch:
    """A new batch holding ``cells`` (indices into ``batch``, in order) in their current
    committed and trial state. Cells in the middle of equilibrium restarts
    (``batch._pre_restart``) cannot be moved: restore them first."""
    cells = np.asarray(cells, dtype=np.int64)
    if any(int(c) in batch._pre_restart for c in cells):
        raise ValueError("extract: a cell is in the middle of its restarts")
    sub = CellBatch([batch.packings[c] for c in cells], [batch.params[c] for c in cells],
                    batch.settings, max_neighbours=batch.M, bonds=batch.features.bonds)
    if sub.M < batch.M:  # never: the packings fitted batch.M slots when it was built
        raise RuntimeError("extract: the compact batch has fewer neighbour slots")
    _copy_cells(batch, sub, cells, np.arange(len(cells)))
    sub.step_index = batch.step_index
    sub.rebuilds = 0
    every = np.ones(sub.C, dtype=bool)
    contacts.update_contacts(sub, every)
    contacts.compute_stress(sub, every)
    return sub


def write_back(batch, sub, cells) -> None:
    """Copy the state of the compact batch ``sub`` (from :func:`extract` of ``cells``) back
    into ``batch``: committed and trial state, the restarts in progress (revert still goes
    back to the committed state) and their cracks; neighbour slots grow if ``sub``'s did."""
    cells = np.asarray(cells, dtype=np.int64)
    grown = sub.M > batch.M
    if grown:
        contacts.grow_entries(batch, contacts.snapshot_entries(batch), sub.M)
    for c_sub, c in enumerate(cells):
        c, c_sub = int(c), int(c_sub)
        if c_sub in sub._pre_restart:
            batch._pre_restart[c] = _renumbered(sub._pre_restart[c_sub], sub, c_sub, batch, c)
        for rows in sub._pending_cracks.get(c_sub, []):
            rows = rows.copy()
            rows[:, 1] = c
            batch._pending_cracks.setdefault(c, []).append(rows)
    _copy_cells(sub, batch, np.arange(len(cells)), cells)
    batch.rebuilds += sub.rebuilds
    mask = np.zeros(batch.C, dtype=bool)
    mask[cells] = True
    if grown:  # the growth cleared every cell's trial contact arrays
        contacts.update_contacts(batch, ~mask)
    contacts.update_contacts(batch, mask)
    contacts.compute_stress(batch, mask)
