"""Checkpoints of a two-scale run: everything needed to continue it bit for bit.

One ``.npz`` file (numpy's zip of arrays; no pickles) holds

- ``meta``: a JSON string: format version, scene fingerprint, load step and load factor,
  arch and precision, and any run metadata;
- ``macro/u``, ``macro/strain``, ``macro/stress``, ``macro/tangent``: the committed macro
  :class:`macro.State` (displacement mm, strain, stress MPa, tangent MPa);
- ``cells/*``: the committed state of every cell (``CellMaterial.state_dict``: positions,
  rotations, contact histories, bonds, neighbour lists, cell matrices, crack log);
- ``history/*``: the result histories written so far (CSV rows, written steps).

It is written atomically (a temporary file in the same folder, flushed, then renamed over
the old one), so a run killed while writing leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_gem.macro import State

__all__ = ["Checkpoint", "save_checkpoint", "load_checkpoint", "FORMAT"]

FORMAT = 1


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """The contents of a checkpoint file.

    Attributes
    ----------
    step : int
        Last committed load step (0: the initial equilibrium).
    load_factor : float
    state : macro.State
    cells : dict of arrays
        For ``CellMaterial.load_state``.
    history : dict of arrays
    meta : dict
    """

    step: int
    load_factor: float
    state: State
    cells: dict
    history: dict
    meta: dict


def save_checkpoint(path, *, step: int, load_factor: float, state: State, cells: dict,
                    history: dict | None = None, meta: dict | None = None) -> None:
    """Write a checkpoint atomically (see the module docstring)."""
    path = Path(path)
    info = dict(meta or {})
    info.update(format=FORMAT, step=int(step), load_factor=float(load_factor))
    arrays = {"meta": np.array(json.dumps(info, sort_keys=True)),
              "macro/u": state.u, "macro/strain": state.strain,
              "macro/stress": state.stress, "macro/tangent": state.tangent}
    arrays.update({f"cells/{k}": np.asarray(v) for k, v in cells.items()})
    arrays.update({f"history/{k}": np.asarray(v) for k, v in (history or {}).items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_checkpoint(path) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises
    ------
    ValueError
        One line naming the file if it is missing, unreadable or of another format.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no checkpoint to resume from")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data.pop("meta")))
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: not a readable checkpoint ({exc})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: checkpoint format {meta.get('format')!r}, expected {FORMAT}")
    state = State(*(np.array(data.pop(f"macro/{k}")) for k in ("u", "strain", "stress",
                                                               "tangent")))
    cells = {k[6:]: v for k, v in data.items() if k.startswith("cells/")}
    history = {k[8:]: v for k, v in data.items() if k.startswith("history/")}
    return Checkpoint(int(meta["step"]), float(meta["load_factor"]), state, cells, history,
                      meta)
