"""A single-cell strain-path run: the contract behind ``taichi-gem rve``.

``run_rve`` applies E = xi * (E11, E22, E12) (tensor components) in equal steps from the
packing's (equilibrated) state and returns one row per step, the first row the initial
state. A step that does not converge is reverted and split in halves, down to
``max_bisections`` levels; below that the run stops with :class:`RveError`.

A path that flips or collapses the cell is refused before any solve (:func:`check_path`).
Every row's ``residual`` (largest disk residual over the mean contact force) is at most its
``tolerance``: the bound the solve held it to (``cell.solver.tolerance_of``: tol_eq plus the
precision's rounding allowance, or tol_stall for a cell accepted loose).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_gem.packing.disks import Packing
from taichi_gem.cell.params import ContactParams, SolverSettings
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent

COLUMNS = ("xi", "E11", "E22", "E12", "S11", "S22", "S12", "iterations", "residual",
           "contacts", "sliding", "broken", "tolerance")


class RveError(RuntimeError):
    """The cell could not be brought to equilibrium (one-line message)."""


@dataclass
class RveResult:
    """Rows of the curve (see COLUMNS), the initial tangent (or None), and the batch."""

    rows: np.ndarray
    tangent: np.ndarray | None
    batch: object

    def as_dict(self) -> dict:
        return {k: self.rows[:, i] for i, k in enumerate(COLUMNS)}


def _row(batch, xi, E, iterations, residual, tolerance):
    S = batch.stress_voigt()[0]
    cnt = batch.contact_counts()[0]
    return [xi, E[0, 0], E[1, 1], E[0, 1], S[0], S[1], S[2], iterations, residual,
            cnt[0], cnt[1], cnt[2], tolerance]


def strain_path(packing: Packing, direction, xi_end: float, steps: int,
                settings: SolverSettings) -> np.ndarray:
    """The (2, 2) strain direction D of a path E = xi D, its arguments checked and the path
    refused where it flips or collapses the cell (:func:`check_path`); numpy only, so a
    caller can refuse a path before Taichi starts."""
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"--steps must be an integer >= 1, got {steps}")
    if not np.isfinite(xi_end):
        raise ValueError(f"--to must be finite, got {xi_end}")
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"--strain needs three finite numbers E11,E22,E12, got {direction}")
    D = np.array([[d[0], d[2]], [d[2], d[1]]])
    check_path(packing, D, xi_end, int(steps), settings.skin)
    return D


def check_path(packing: Packing, D, xi_end: float, steps: int, skin: float) -> None:
    """Refuse, before any solve, a strain path E = xi D (xi from 0 to ``xi_end`` in
    ``steps`` equal steps) on which the cell flips or collapses.

    Committed steps compose, so the cell after step k is (I + dxi D)^k H (dxi = xi_end /
    steps) while the curve reports E = k dxi D. Refused, naming the first step that fails:

    - a flip: det(I + xi D) <= 0 anywhere on the path (the strain inverts the cell; a
      point on the path, not only the steps' ends, since det(I + xi D) is quadratic in xi
      and can dip below 0 between two steps);
    - a collapse: the cell's area after a step below its disks' own area pi sum r^2 (a
      solid fraction above 1: rigid disks cannot fill more than the cell);
    - a cell narrower than 2 r_max + skin r_mean after a step (``skin`` the neighbour-list
      skin, a fraction of the mean radius: the limit of ``cell.contacts.rebuild_neighbours``).

    Parameters
    ----------
    D : (2, 2) array
        Symmetric strain direction, tensor components.

    Raises
    ------
    ValueError
        One line: the step, its xi, the value and the limit.
    """
    D = np.asarray(D, dtype=np.float64)
    k_flip, xi_flip = _first_flip(D, xi_end, steps)
    last = steps if k_flip is None else k_flip - 1
    if last >= 1:
        _check_cells(packing, D, xi_end / steps, last, steps, skin)
    if k_flip is not None:
        raise ValueError(
            f"step {k_flip} of {steps} (xi = {xi_end * k_flip / steps:g}) passes det(I + E) = 0 "
            f"at xi = {xi_flip:.4g}: the strain flips the cell (det(I + E) must stay > 0 "
            f"along the path)")


def _first_flip(D, xi_end, steps):
    """(k, xi) of the first xi in (0, xi_end] with det(I + xi D) <= 0 and its step k, or
    (None, None). det(I + xi D) = 1 + xi tr D + xi^2 det D."""
    if xi_end == 0:
        return None, None
    roots = np.roots([np.linalg.det(D), np.trace(D), 1.0])
    real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(np.abs(roots.real), 1.0)].real
    on = real[(real / xi_end > 0) & (real / xi_end <= 1.0)]
    if on.size == 0:
        return None, None
    xi = float(on[np.argmin(np.abs(on))])
    return max(1, int(np.ceil(abs(xi) / abs(xi_end / steps) - 1e-12))), xi


def _check_cells(packing, D, dxi, last, steps, skin):
    """The cells after steps 1..last, (I + dxi D)^k H: area and widths against the limits."""
    lam, Q = np.linalg.eigh(np.eye(2) + dxi * D)  # lam > 0: no flip up to step ``last``
    k = np.arange(1, last + 1)
    Fk = np.einsum("ij,kj,lj->kil", Q, lam[None, :] ** k[:, None], Q)
    H = Fk @ packing.H
    area = np.linalg.det(H)
    widths = area[:, None] / np.linalg.norm(H[:, :, ::-1], axis=1)  # faces s1, s2 = const
    solid = float(np.pi * np.sum(packing.r ** 2))
    cutoff = 2.0 * float(packing.r.max()) + skin * float(packing.r.mean())
    bad_area = np.flatnonzero(area < solid)
    bad_width = np.flatnonzero(widths.min(axis=1) < cutoff)
    first = min([*bad_area[:1], *bad_width[:1]], default=None)
    if first is None:
        return
    where = f"step {first + 1} of {steps} (xi = {dxi * (first + 1):g})"
    if bad_area.size and bad_area[0] == first:
        raise ValueError(
            f"{where}: the cell's area would be {area[first]:.4g} mm^2, less than its disks' "
            f"own area {solid:.4g} mm^2 (solid fraction {solid / area[first]:.3f} > 1): the "
            f"strain collapses the cell")
    raise ValueError(
        f"{where}: the cell would be {widths[first].min():.4g} mm wide, narrower than "
        f"2 r_max + skin = {cutoff:.4g} mm: the strain collapses the cell")


def run_rve(
    packing: Packing,
    params: ContactParams,
    direction,
    xi_end: float,
    steps: int,
    settings: SolverSettings = SolverSettings(),
    want_tangent: bool = False,
    max_bisections: int = 8,
    progress=None,
) -> RveResult:
    """Run a proportional strain path on one cell.

    Parameters
    ----------
    packing : Packing
    params : ContactParams
        With cn or ct > 0 every contact of the initial state is bonded (strengths in MPa).
    direction : (E11, E22, E12)
        Strain direction, tensor components (E12 not doubled); tension-positive.
    xi_end : float
        Final loading parameter; E = xi * direction.
    steps : int
        Number of equal steps (>= 1).
    want_tangent : bool
        Also compute the 3x3 tangent of the initial state (Voigt, engineering shear).
    progress : callable or None
        ``progress(k, row)`` after the initial equilibrium (k = 0) and each step k (row:
        {column: value} of COLUMNS).

    Raises
    ------
    ValueError
        Bad arguments, or a path that flips or collapses the cell (:func:`check_path`).
    RveError
        The initial state or a step (after bisection) that does not reach equilibrium.
    """
    from taichi_gem.cell.batch import CellBatch

    D = strain_path(packing, direction, xi_end, steps, settings)
    batch = CellBatch([packing], params, settings)
    if params.cohesive:
        batch.bond_initial_contacts()
    rep = cell_solver.solve_step(batch, np.zeros((2, 2)))
    held = float(cell_solver.tolerance_of(batch, rep)[0])
    if not (rep.all_converged and rep.residual[0] <= held):
        raise RveError(
            f"the initial packing does not reach equilibrium (residual {rep.residual[0]:.3g} "
            f"of the mean contact force, tolerance {held:.3g}, after {rep.iterations[0]} "
            f"iterations)"
        )
    batch.commit()
    tangent = consistent_tangent(batch)[0] if want_tangent else None
    rows = [_row(batch, 0.0, np.zeros((2, 2)), int(rep.iterations[0]), float(rep.residual[0]),
                 held)]
    if progress is not None:
        progress(0, dict(zip(COLUMNS, rows[0])))
    dxi = xi_end / steps
    for k in range(1, steps + 1):
        its, res, held = _advance(batch, D * dxi, max_bisections, k)
        xi = xi_end * k / steps
        rows.append(_row(batch, xi, xi * D, its, res, held))
        if progress is not None:
            progress(k, dict(zip(COLUMNS, rows[-1])))
    return RveResult(np.array(rows, dtype=np.float64), tangent, batch)


def _advance(batch, dE, levels, k):
    """Take the step dE, halving it on failure; returns (iterations, residual, tolerance):
    the largest residual of its parts and the largest bound they were held to."""
    rep = cell_solver.solve_step(batch, dE)
    held = float(cell_solver.tolerance_of(batch, rep)[0])
    if rep.all_converged and rep.residual[0] <= held:
        batch.commit()
        return int(rep.iterations[0]), float(rep.residual[0]), held
    batch.revert()
    if levels == 0:
        raise RveError(
            f"step {k} did not converge even after bisection (residual {rep.residual[0]:.3g} "
            f"of the mean contact force, tolerance {held:.3g}, error bits {int(rep.error[0])})"
        )
    i1, r1, t1 = _advance(batch, 0.5 * dE, levels - 1, k)
    i2, r2, t2 = _advance(batch, 0.5 * dE, levels - 1, k)
    return i1 + i2, max(r1, r2), max(t1, t2)


def write_curve(path, result: RveResult) -> None:
    """CURVE.csv: header and one row per step (stress in MPa, tension-positive)."""
    ints = {"iterations", "contacts", "sliding", "broken"}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write(",".join(COLUMNS) + "\n")
        for row in result.rows:
            fh.write(",".join(str(int(v)) if k in ints else repr(float(v))
                              for k, v in zip(COLUMNS, row)) + "\n")


def write_tangent(path, C) -> None:
    """TANGENT.csv: the 3x3 tangent (MPa), Voigt [11, 22, 12], one row per line."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        for row in np.asarray(C):
            fh.write(",".join(repr(float(v)) for v in row) + "\n")


def compress_isotropically(packing: Packing, pressure: float, params: ContactParams,
                           settings: SolverSettings | None = None, *, tol: float = 2e-3,
                           max_step: float = 5e-4, max_steps: int = 200) -> tuple:
    """The same assembly brought to a higher (or lower) isotropic pressure by a strain
    E = diag(e1, e2) under the full frictional contact law, as a consolidation stage
    does: e1, e2 are steered with the tangent so that S11 = S22 = -pressure.

    The pressure dependence of the biaxial example uses it: cells at 0.3 and 0.4 MPa that
    keep the 0.2 MPa cell's assembly, so that the confinement is the only difference
    (fresh random cells per pressure differ in fabric as much as in pressure at 64 disks).

    Give it a frictionless law (``phi_deg = 0``), as the generator prepares packings: a
    packing file holds no tangential forces, so the state written is then exactly an
    equilibrium of any frictional law too. After a frictional compression a batch built
    from the file re-settles without its tangential history (measured: 0.3 MPa became
    0.2966 MPa with a 0.5 % deviator on the shipped cell).

    Parameters
    ----------
    packing : Packing
        Starting cell (equilibrated by the first solve).
    pressure : float
        Target p = -(S11 + S22) / 2, MPa (> 0).
    params, settings
        Contact law and solver settings of the compression (default: the defaults with
        ``max_restarts = 10``: a frictionless cell under compression can lose a disk's cage
        and collapse locally, which one Newton solve and its relaxation do not follow and
        the restarts do; measured on the 64-disk cell of seed 1, which stalled at step 9
        even after 6 halvings without them on an AMD EPYC; they run only for stalled
        cells, so a compression without stalls is the same to the bit).
    tol : float
        Stop when |S11 + pressure| and |S22 + pressure| are <= tol * pressure.
    max_step : float
        Largest |e1|, |e2| per step; each step aims at the target with the current
        tangent (a Newton step on (S11, S22)).

    Returns
    -------
    (Packing, dict)
        The compressed packing (its positions and cell; the contacts' tangential history is
        not part of a packing file, so a batch built from it re-equilibrates without it)
        and a report: pressure, strain (L1 / L1_0 - 1 and L2 / L2_0 - 1 of the cell),
        steps, deviator |S11 - S22| / 2p.

    Raises
    ------
    RveError
        A compression step that does not converge even after halving it 6 times.
    """
    if not pressure > 0:
        raise ValueError(f"pressure must be > 0 MPa, got {pressure!r}")
    current, rep = _steer(packing, pressure, params, settings, tol, max_step, max_steps)
    current.meta["prepared"] = (f"isotropic compression e=({rep['strain'][0]:.6g} "
                                f"{rep['strain'][1]:.6g}) from "
                                f"{packing.meta.get('pressure_MPa', '?')} MPa, phi = "
                                f"{params.phi_deg:g} deg")
    return current, rep


def _steer(packing, pressure, params, settings, tol, max_step, max_steps):
    """The steering loop of :func:`compress_isotropically`."""
    from taichi_gem.cell.batch import CellBatch

    b = CellBatch([packing], params, settings or SolverSettings(max_restarts=10))
    rep = cell_solver.solve_step(b, np.zeros((2, 2)))
    if not rep.all_converged:
        raise RveError(f"the packing does not equilibrate (residual {rep.residual[0]:.2e})")
    b.commit()
    steps = 0
    J = consistent_tangent(b)[0][:2, :2]  # d(S11, S22) / d(E11, E22), then Broyden updates
    miss_prev = e = None
    while True:
        S = b.stress()[0]
        p = -0.5 * (S[0, 0] + S[1, 1])
        miss = np.array([S[0, 0], S[1, 1]]) + pressure  # S11 = S22 = -pressure wanted
        if np.abs(miss).max() <= tol * pressure:
            break
        if steps >= max_steps:
            raise RveError(f"isotropic compression: S11, S22 = {S[0, 0]:.4g}, {S[1, 1]:.4g} "
                           f"MPa after {steps} steps (target {-pressure:g})")
        if e is not None:  # the measured response corrects the Jacobian (rearrangements
            # make the step response softer than the tangent, most in the deviator)
            J = J + np.outer(miss - miss_prev - J @ e, e) / float(e @ e)
        e = np.linalg.solve(J, -miss)
        e *= min(1.0, max_step / max(np.abs(e).max(), 1e-300))
        miss_prev = miss
        _advance(b, np.diag(e), 6, steps)
        steps += 1
    H = b.H0_np[0]
    x = b.positions()
    Lc = np.array([H[0, 0], H[1, 1]])
    e_total = Lc / packing.cell - 1.0  # H grows by products (1 + e) per step
    x = np.mod(x, Lc)
    meta = dict(packing.meta)
    meta.update(pressure_MPa=repr(float(p)))
    report = {"pressure": float(p), "strain": e_total.tolist(), "steps": steps,
              "deviator": float(abs(S[0, 0] - S[1, 1]) / (2 * p))}
    return Packing(x, packing.r, Lc, meta), report
