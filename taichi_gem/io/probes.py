"""Probe cells: snapshots of the granular state at chosen Gauss points, for renders.

A scene's ``[[probe]]`` tables (``name``, ``x_mm``, ``y_mm``) pick the Gauss point nearest
to a reference position; at every written load step the run saves that cell's state to
``probes/<name>/step_NNNNN.npz`` (plain numpy, no Taichi needed to read it):

============ ========= ==================================================================
key          shape     meaning
============ ========= ==================================================================
H            (2, 2)    cell matrix (columns = cell vectors), mm
s            (n, 2)    fractional centres (x = H s, not wrapped into [0, 1))
r, theta     (n,)      radii (mm), rotations (rad, counter-clockwise)
ci, cj       (m,)      contact disks (local indices), active contacts only
l            (m, 2)    branch vector from ci to its image of cj, mm
N, T         (m,)      normal force (N, > 0 in compression), tangential force (N)
status, bond (m,)      contact status (0 open, 1 stick, 2 slip, 3 bonded), bond state
cracks       (k, 6)    bonds broken so far: step, i, j, mode (1 tension, 2 shear), x, y mm
gp, step     ()        Gauss point, load step; ``load_factor`` () the load factor
============ ========= ==================================================================
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def nearest_gauss_point(gauss_xy: np.ndarray, x: float, y: float) -> int:
    """Index of the Gauss point (rows of ``gauss_xy``, (n_gp, 2) mm) nearest to (x, y)."""
    d = np.hypot(gauss_xy[:, 0] - x, gauss_xy[:, 1] - y)
    return int(np.argmin(d))


def cell_snapshot(batch, c: int) -> dict:
    """The committed state of cell ``c`` of a :class:`~taichi_gem.cell.batch.CellBatch`."""
    sl = batch.cell_slice(c)
    con = batch.contacts(c)
    rows = np.zeros((0, 7))
    if batch.cracks:
        allc = np.concatenate(batch.cracks)
        rows = allc[allc[:, 1] == c]
    return {
        "H": batch.H0_np[c].copy(),
        "s": batch.s.to_numpy()[sl].astype(np.float64),
        "r": batch.r.to_numpy()[sl].astype(np.float64),
        "theta": batch.theta.to_numpy()[sl].astype(np.float64),
        "ci": con["i"].astype(np.int64), "cj": con["j"].astype(np.int64),
        "l": con["l"], "N": con["N"], "T": con["T"],
        "status": con["status"].astype(np.int64), "bond": con["bond"].astype(np.int64),
        "cracks": rows[:, [0, 2, 3, 4, 5, 6]] if len(rows) else np.zeros((0, 6)),
    }


def write_snapshot(path, snap: dict, **meta) -> None:
    """Save a snapshot (and scalar metadata such as gp, step, load_factor) as ``.npz``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **snap, **{k: np.asarray(v) for k, v in meta.items()})
    tmp.replace(path)


def read_snapshot(path) -> dict:
    """Load a snapshot written by :func:`write_snapshot` (scalars as Python numbers)."""
    with np.load(path) as z:
        return {k: (z[k].item() if z[k].ndim == 0 else z[k]) for k in z.files}


def snapshot_steps(folder) -> list[int]:
    """Load steps with a snapshot in ``folder`` (``step_NNNNN.npz``), ascending."""
    return sorted(int(p.stem[5:]) for p in Path(folder).glob("step_*.npz")
                  if p.stem[5:].isdigit())
