"""Checkpoints of a two-scale run: everything needed to continue it bit for bit.

One ``.npz`` file (numpy's zip of arrays; no pickles) holds

- ``meta``: a JSON string: format version, scene fingerprint, load step and load factor,
  arch and precision, and any run metadata;
- ``macro/u``, ``macro/strain``, ``macro/stress``, ``macro/tangent``: the committed macro
  :class:`macro.State` (displacement mm, strain, stress MPa, tangent MPa);
- ``cells/*``: the committed state of every cell (``CellMaterial.state_dict``: positions,
  rotations, contact histories, bonds, neighbour lists, cell matrices, crack log);
- ``history/*``: the result histories written so far (CSV rows, written steps).

It is written atomically (a temporary file in the same folder, flushed to the disk, then
renamed over the old one, and the rename flushed), so a run killed while writing leaves
the previous checkpoint intact; a damaged file (cut short, empty, not a checkpoint) is one
line naming it when read.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_gem.macro import State

__all__ = ["Checkpoint", "save_checkpoint", "load_checkpoint", "check_backend", "FORMAT"]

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
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # the previous checkpoint stays as it was
        raise
    _fsync_folder(path.parent)


def _fsync_folder(folder: Path) -> None:
    """Flush a rename in ``folder`` to the disk (where the platform can open a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: not a readable checkpoint (an empty file); run without "
                         "--resume to start again")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data.pop("meta")))
        if not isinstance(meta, dict):
            raise ValueError("its meta is not a JSON object")
        if meta.get("format") != FORMAT:
            raise _FormatError(f"checkpoint format {meta.get('format')!r}, expected {FORMAT}")
        state = State(*(np.array(data.pop(f"macro/{k}")) for k in ("u", "strain", "stress",
                                                                   "tangent")))
        step, lam = int(meta["step"]), float(meta["load_factor"])
    except _FormatError as exc:
        raise ValueError(f"{path}: {exc}") from None
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"{path}: not a readable checkpoint ({why}); run without --resume "
                         "to start again") from None
    cells = {k[6:]: v for k, v in data.items() if k.startswith("cells/")}
    history = {k[8:]: v for k, v in data.items() if k.startswith("history/")}
    return Checkpoint(step, lam, state, cells, history, meta)


class _FormatError(Exception):
    """A readable checkpoint of another format version."""


def check_backend(ck: Checkpoint, path, precision: str, resolved_arch: str) -> None:
    """Refuse to resume a checkpoint in another precision or on another backend.

    A run resumes to the bits of the run that was not interrupted, which holds only in the
    precision and on the backend that wrote the checkpoint: float32 cannot continue
    float64 bits (nor back), another backend rounds differently, and ``run.json`` would
    name one precision and backend for a run made with two. A checkpoint written before
    these were recorded (no ``precision``/``resolved_arch`` in its meta) is not checked.

    Parameters
    ----------
    ck : Checkpoint
    path : path
        The checkpoint file (for the message).
    precision, resolved_arch : str
        Of this process (``Runtime.precision``, ``Runtime.resolved_arch``).

    Raises
    ------
    ValueError
        One line naming both precisions and backends and the flags that resume it.
    """
    was_p, was_a = ck.meta.get("precision"), ck.meta.get("resolved_arch")
    if (was_p in (None, precision)) and (was_a in (None, resolved_arch)):
        return
    asked = ck.meta.get("arch", was_a)
    raise ValueError(f"{path}: the checkpoint was written with precision {was_p} on {was_a}, "
                     f"this run has precision {precision} on {resolved_arch}; resume with "
                     f"--precision {was_p} --arch {asked}, or run without --resume")
