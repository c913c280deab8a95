"""The histories of a run: ``load_displacement.csv``, ``convergence.csv``,
``reactions.csv`` (rewritten whole at every step, from :class:`History`, which a checkpoint
holds), and the row logs ``trials.csv`` and ``substeps.csv`` (appended as they happen and
cut back to the checkpoint's rows on ``--resume``). Columns: docs/fe2.md.

A *problem* here is anything with ``sets`` (node-set names), ``mesh`` and ``loading``
(:class:`taichi_gem.coupling.problem.Problem`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_gem.io.output import RowLog, write_csv
from taichi_gem.macro import constrained_dofs

__all__ = ["LOAD_COLUMNS", "CONV_COLUMNS", "REACTION_COLUMNS", "SUBSTEP_COLUMNS", "History",
           "load_columns", "load_row", "reaction_rows", "write_histories", "trial_log",
           "substep_log"]

LOAD_COLUMNS = ("step", "load_factor")
CONV_COLUMNS = ("step", "load_factor", "substeps", "bisections", "newton_iterations",
                "residual_N", "reference_N", "cell_iterations", "wall_s", "cell_s", "rescues")
REACTION_COLUMNS = ("step", "load_factor", "node", "x_mm", "y_mm", "Rx_N", "Ry_N")
# substeps.csv, after the load step and the load factor: 1 for a sub-step under indirect
# displacement control (path following: its load factor came out of it), 0 otherwise
SUBSTEP_COLUMNS = ("controlled", "newton_iterations", "residual_N", "reference_N")


def load_columns(sets) -> tuple:
    cols = list(LOAD_COLUMNS)
    for s in sets:
        cols += [f"{s}_ux_mm", f"{s}_uy_mm", f"{s}_Rx_N", f"{s}_Ry_N"]
    return tuple(cols)


def load_row(problem, step, lam, u, reactions):
    row = [int(step), float(lam)]
    U = u.reshape(-1, 2)
    R = reactions.reshape(-1, 2)
    for s in problem.sets:
        nodes = problem.mesh.nodes_of(s)
        row += [float(U[nodes, 0].mean()), float(U[nodes, 1].mean()),
                float(R[nodes, 0].sum()), float(R[nodes, 1].sum())]
    return row


def reaction_rows(problem, step, lam, reactions):
    R = reactions.reshape(-1, 2)
    dofs, _ = constrained_dofs(problem.mesh, problem.loading(lam).dirichlet)
    nodes = np.unique(dofs // 2)
    x = problem.mesh.nodes
    return [[int(step), float(lam), int(a), float(x[a, 0]), float(x[a, 1]), float(R[a, 0]),
             float(R[a, 1])] for a in nodes]


@dataclass
class History:
    """Rows of the three CSV files and the steps written to the time series."""

    load: list
    conv: list
    react: list
    written: list

    def arrays(self) -> dict:
        def arr(rows, width):
            return np.array(rows, dtype=np.float64).reshape(-1, width)

        return {"load": arr(self.load, len(self.load[0]) if self.load else 0),
                "conv": arr(self.conv, len(CONV_COLUMNS)),
                "react": arr(self.react, len(REACTION_COLUMNS)),
                "written": np.array(self.written, dtype=np.int64)}

    @classmethod
    def from_arrays(cls, d: dict) -> "History":
        def rows(a, ints):
            out = []
            for r in np.asarray(a):
                out.append([int(v) if i in ints else float(v) for i, v in enumerate(r)])
            return out

        conv = np.asarray(d["conv"])
        if conv.ndim == 2 and conv.shape[1] < len(CONV_COLUMNS):  # a run from before "rescues"
            conv = np.pad(conv, ((0, 0), (0, len(CONV_COLUMNS) - conv.shape[1])))
        return cls(rows(d["load"], {0}), rows(conv, {0, 2, 3, 4, 7, 10}),
                   rows(d["react"], {0, 2}), [int(s) for s in d["written"]])


def write_histories(out: Path, problem, hist: History) -> None:
    write_csv(out / "load_displacement.csv", load_columns(problem.sets), hist.load)
    write_csv(out / "convergence.csv", CONV_COLUMNS, hist.conv)
    write_csv(out / "reactions.csv", REACTION_COLUMNS, hist.react)


def trial_log(path: Path, columns, append: bool, keep: int | None = None):
    """``trials.csv``: ``load_step`` and ``columns`` (the record keys of a trial, e.g.
    :data:`taichi_gem.coupling.fe2.TRIAL_COLUMNS`), one row per cell trial, flushed at
    once: a log of the work, kept across --resume up to the checkpoint's ``keep`` rows; the
    rows of a run from before a column was added get it as nan. Returns the
    :class:`~taichi_gem.io.output.RowLog` and its writer."""
    head = ",".join(("load_step",) + tuple(columns))
    if append and path.is_file():
        old = path.read_text().splitlines()
        if old and old[0] != head and head.startswith(old[0] + ","):
            pad = ",nan" * (head.count(",") - old[0].count(","))
            path.write_text("\n".join([head] + [r + pad for r in old[1:] if r]) + "\n")
    log = RowLog(path, head, resume=append, keep=keep)

    def write(step: int, rec: dict) -> None:
        log.append([str(step)] + [f"{rec[c]:.6g}" if isinstance(rec[c], float) else str(rec[c])
                                  for c in columns])

    return log, write


def substep_log(path: Path, append: bool, problem, keep: int | None = None):
    """``substeps.csv``: one row per committed sub-step, written as it commits
    (``load_step, load_factor``, :data:`SUBSTEP_COLUMNS`, then the mean displacement and
    summed reaction of every node set as in ``load_displacement.csv``): the path between
    the load steps, e.g. where path following took the load factor back. Kept across
    --resume, like ``trials.csv``. Returns the RowLog and its writer."""
    cols = ("load_step", "load_factor") + SUBSTEP_COLUMNS + load_columns(problem.sets)[2:]
    log = RowLog(path, ",".join(cols), resume=append, keep=keep)

    def write(step: int, lam: float, res) -> None:
        row = load_row(problem, step, lam, res.state.u, res.reactions)
        vals = row[:2] + [int(res.controlled), int(res.iterations),
                          float(res.residual), float(res.reference)] + row[2:]
        log.append([repr(v) if isinstance(v, float) else str(v) for v in vals])

    return log, write
