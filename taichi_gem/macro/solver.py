"""Quasi-static Newton solver for one load step, and a load path with step bisection.

Algorithm of one step (from the committed state ``u_n``, stress ``Sigma_n``, tangent ``C_n``):

1. Predictor: with the committed tangent, solve ``K_ff du_f = -(R_f(u_n) + K_fd du_d)``
   where ``du_d`` is the change of the prescribed displacements and
   ``R = f_int - f_ext`` uses the step's external load. Set ``u = u_n + du``.
2. Iterate: ``E_step = B (u - u_n)`` (the TOTAL increment of the step, never an
   accumulation of trial increments); ``Sigma, C = material.trial(E_step)``;
   ``R = f_int(Sigma) - f_ext``; solve ``K_ff(C) du_f = -R_f``.
   Converged when ``|R_f| <= rtol * max(|f_ext + r|, atol)`` (``r`` the reactions),
   ``|du_f| <= max(utol * max(|u|, |u - u_n|), uatol)`` and, with ``strain_tol > 0``, no
   component of any Gauss point's strain of ``du_f`` exceeds ``strain_tol`` times the
   largest component of the step strain ``E_step``; the correction is then not applied, so the
   material's last trial is exactly the returned state. Otherwise ``u_f += du_f``.

``iterations`` counts linear solves applied to ``u`` (the predictor is the first), so a
linear material converges in 1. Where the trial tangent is singular (a softening point at
its limit, a cell whose contacts all slide in one direction), that iteration uses the
committed tangent instead (a modified-Newton iteration: slower, but it goes on). With
``backtracks > 0`` a :class:`~taichi_gem.macro.material.MaterialFailure` at a corrected iterate halves
that correction (up to ``backtracks`` times) before it counts. With ``max_strain_growth =
g > 0`` a correction is shortened, before it is tried, so that no Gauss-point strain
increment of the step exceeds a radius, first g times the largest of the predictor's (a trust
region: a softening tangent's correction can be many times too long); the radius widens
while iterates on it have a state and the corrections point out, and stops widening at the
first failed trial of the step, which then fixes it at the halved iterate. A
:class:`~taichi_gem.macro.material.MaterialFailure`, a singular committed tangent too, a non-finite
value or ``max_iter`` iterations end the step with
``converged=False``; the caller (e.g. :func:`solve_path`) reverts the material and bisects.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence, Union

import numpy as np
import scipy.sparse.linalg as spla

from taichi_gem.macro.assembly import assemble_internal_force, assemble_stiffness
from taichi_gem.macro.bc import Loads, constrained_dofs, external_force
from taichi_gem.macro.elements import Quadrature, gauss_strain, quadrature
from taichi_gem.macro.material import MaterialFailure, MaterialPoint

__all__ = ["State", "StepResult", "PathResult", "initial_state", "solve_step", "solve_path"]

# A trust-region scale below this leaves the iterate where it is (to a thousandth of the
# correction): it sits on the radius with the correction pointing out, and a rounding-level
# room (seen: ten repeats of one trial, scales of ~1e-6, in the full biaxial's step 17)
# would repeat the same trial until max_iter. The step ends instead.
TRUST_PINNED = 1e-3
# An iterate on the strain trust region's radius, where every Gauss point had a state, whose
# correction points out of it widens the radius by this factor (the standard expansion of a
# trust region whose step was accepted on its boundary): the answer of a localising step can
# lie beyond any fixed multiple of the predictor's strain (the full biaxial's step 17 failed
# at its bisection floor on a fixed radius of 2x). A failed trial (halved away by
# ``backtracks``) fixes the radius at the halved iterate for the rest of the step.
TRUST_GROWTH = 2.0


@dataclass(frozen=True, eq=False)
class State:
    """A mechanical state of the macro model (committed or trial).

    Attributes
    ----------
    u : (n_dofs,) array
        Nodal displacements, mm; dof ``2a + i``.
    strain : (n_gp, 3) array
        Total small strain ``B u``, Voigt, engineering shear.
    stress : (n_gp, 3) array
        Stress, MPa, tension-positive.
    tangent : (n_gp, 3, 3) array
        Material tangent at this state, MPa.
    """

    u: np.ndarray
    strain: np.ndarray
    stress: np.ndarray
    tangent: np.ndarray

    @property
    def displacement(self) -> np.ndarray:
        """Nodal displacements as (n_nodes, 2), mm."""
        return self.u.reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class StepResult:
    """The outcome of :func:`solve_step`.

    Attributes
    ----------
    converged : bool
    state : State
        The last trial state (the converged state if ``converged``).
    reactions : (n_dofs,) array
        Support forces on the body at the constrained dofs, N; zero on free dofs.
    f_ext : (n_dofs,) array
        External nodal forces of the step, N.
    iterations : int
        Linear solves applied to the displacement (predictor included).
    residual_history : tuple of float
        ``|R_f|`` in N after each material evaluation.
    reference : float
        ``max(|f_ext + r|, atol)`` at the last evaluation, N.
    message : str
        Why the step ended.
    load_factor : float or None
        Set by :func:`solve_path`.
    attempt : (n_dofs,) array or None
        The displacement of the last Newton iterate, also when the material failed there
        (then ``state`` is the trial before it): where Newton tried to go. Path following
        (:mod:`taichi_gem.macro.control`) picks its controlled point from it.
    controlled : bool
        True for a step of indirect displacement control (:mod:`taichi_gem.macro.control`: the load
        factor came out of the step), False for one at a prescribed load factor.
    """

    converged: bool
    state: State
    reactions: np.ndarray
    f_ext: np.ndarray
    iterations: int
    residual_history: tuple
    reference: float
    message: str
    load_factor: float | None = None
    attempt: np.ndarray | None = None
    controlled: bool = False

    @property
    def u(self) -> np.ndarray:
        """(n_dofs,) displacements, mm."""
        return self.state.u

    @property
    def displacement(self) -> np.ndarray:
        """(n_nodes, 2) displacements, mm."""
        return self.state.displacement

    @property
    def stress(self) -> np.ndarray:
        """(n_gp, 3) stress, MPa."""
        return self.state.stress

    @property
    def strain(self) -> np.ndarray:
        """(n_gp, 3) total strain."""
        return self.state.strain

    @property
    def residual(self) -> float:
        """Last free-dof residual norm, N (inf if none was computed)."""
        return self.residual_history[-1] if self.residual_history else float("inf")


@dataclass(frozen=True, eq=False)
class PathResult:
    """The outcome of :func:`solve_path`.

    Attributes
    ----------
    results : tuple of StepResult
        One per requested load factor, in order.
    substeps : tuple of StepResult
        Every converged (committed) sub-step, bisection steps included.
    bisections : int
        Number of step halvings.
    state : State
        The final committed state.
    next_size : float or None
        The length (load factor) the next sub-step would have had, had the last load step
        gone on: its last sub-step's length times ``grow``, or the planned length where
        that sub-step was shortened to the remainder of the step (e.g. to start the next
        load step there).
    """

    results: tuple
    substeps: tuple
    bisections: int
    state: State
    next_size: float | None = None


def initial_state(mesh, material: MaterialPoint, quad: Quadrature | None = None) -> State:
    """The undeformed committed state: ``u = 0``, the material's committed stress and tangent.

    Calls ``material.trial(0)`` and then ``material.revert()``.
    """
    quad = quadrature(mesh) if quad is None else quad
    zero = np.zeros((quad.n_gp, 3))
    stress, tangent = material.trial(zero)
    material.revert()
    return State(np.zeros(mesh.n_dofs), zero, np.asarray(stress), np.asarray(tangent))


def _factor(K, free):
    """LU of ``K_ff``; None if singular."""
    try:
        with np.errstate(all="ignore"):
            return spla.splu(K[free][:, free].tocsc())
    except RuntimeError:  # "Factor is exactly singular"
        return None


def _solve(K, free, rhs):
    """Solve ``K_ff x = rhs``; None if singular or non-finite."""
    lu = _factor(K, free)
    if lu is None:
        return None
    with np.errstate(all="ignore"):
        x = lu.solve(rhs)
    return x if np.all(np.isfinite(x)) else None


def solve_step(
    mesh,
    material: MaterialPoint,
    state: State,
    loads: Loads,
    *,
    quad: Quadrature | None = None,
    thickness: float = 1.0,
    rtol: float = 1e-8,
    utol: float = 1e-8,
    atol: float = 1e-12,
    uatol: float | None = None,
    max_iter: int = 25,
    backtracks: int = 0,
    max_strain_growth: float = 0.0,
    strain_tol: float = 0.0,
) -> StepResult:
    """Newton iterations for one quasi-static load step (see the module docstring).

    Parameters
    ----------
    mesh : Mesh
    material : MaterialPoint
        Batch of ``mesh.n_gp`` points; its committed state must correspond to ``state``.
    state : State
        Last committed state (:func:`initial_state` for the first step).
    loads : Loads
        Total prescribed displacements (mm) and loads of the end of this step.
    quad : Quadrature, optional
        Precomputed :func:`taichi_gem.macro.elements.quadrature` of ``mesh``.
    thickness : float
        mm.
    rtol, atol : float
        Relative and absolute (N) residual tolerance.
    utol : float
        Relative displacement-correction tolerance.
    uatol : float, optional
        Absolute displacement-correction tolerance, mm (default 1e-12 x the mesh's
        bounding-box size), so that a step that stays at u = 0 can converge.
    max_iter : int
        Maximum number of linear solves.
    backtracks : int
        When the material fails (:class:`~taichi_gem.macro.material.MaterialFailure`) at a Newton
        iterate after the first, the last correction is halved and the trial repeated, up
        to this many times per iteration, before the step fails (0: fail at once). The
        correction of a softening tangent can overshoot far into a region where the
        material has no state (a cell without equilibrium), while a shorter one does not.
    max_strain_growth : float
        When > 0: a correction is scaled down (before its trial) to the longest one that
        keeps every component of every Gauss point's step strain ``E_step`` within this
        many times the largest component of the predictor's; 0 leaves corrections alone.
        Near the solution corrections are small, so it does not slow convergence there. An
        iterate on the radius whose correction points out of it widens the radius by
        ``TRUST_GROWTH`` (once per iteration), until a trial fails (a
        :class:`~taichi_gem.macro.material.MaterialFailure` halved away by ``backtracks``): from then
        on the radius stays at (at most) the halved iterate's largest step strain, and an
        iterate on it whose correction points out (a scale below ``TRUST_PINNED``) ends
        the step (``converged=False``).

    strain_tol : float
        When > 0, a local test joins the two global ones: the next correction's strain, at
        every Gauss point and in every component, is at most this fraction of the largest
        step strain. In a softening band the macro stiffness is nearly zero, so a residual
        within ``rtol`` (and a displacement correction small in norm) can stand for band
        strains far from equilibrium; a state committed there leaves the next step a
        correction its cells cannot take (docs/examples.md, the full 0.2 MPa biaxial).
        0 (default): off.

    Returns
    -------
    StepResult
        Never raises on non-convergence: check ``converged``. The material is left with
        its last trial state; commit or revert it.
    """
    quad = quadrature(mesh) if quad is None else quad
    fixed, values = constrained_dofs(mesh, loads.dirichlet)
    free = np.setdiff1d(np.arange(mesh.n_dofs), fixed)
    f_ext = external_force(mesh, quad, loads, thickness)
    history: list[float] = []
    if uatol is None:
        uatol = 1e-12 * float(np.ptp(mesh.nodes, axis=0).max())  # mm

    def result(ok, st, r, ref, msg, its):
        return StepResult(ok, st, r, f_ext, its, tuple(history), ref, msg, attempt=u.copy())

    # predictor with the committed tangent
    R = assemble_internal_force(quad, state.stress, thickness) - f_ext
    K = assemble_stiffness(quad, state.tangent, thickness)
    du_d = values - state.u[fixed]
    du_f = _solve(K, free, -(R[free] + K[free][:, fixed] @ du_d))
    u = state.u.copy()
    u[fixed] = values
    ref = atol
    if du_f is None:
        return result(False, state, np.zeros_like(f_ext), ref, "singular committed tangent", 0)
    u[free] += du_f
    iterations, modified, halved = 1, 0, 0
    du_last = None  # the correction that led to u (None for the predictor)
    trial = state  # the last trial the material produced (returned if a later one fails)
    cap, may_grow = np.inf, True  # the strain trust region (set at the predictor's trial)
    while True:
        E_step = gauss_strain(quad, u - state.u)
        try:
            stress, tangent = material.trial(E_step)
        except MaterialFailure as err:
            if du_last is None or halved >= backtracks:
                extra = f" ({halved} halvings of the correction)" if halved else ""
                return result(False, trial, np.zeros_like(f_ext), ref,
                              f"material failure{extra}: {err}", iterations)
            du_last = 0.5 * du_last  # back along the correction
            u[free] -= du_last
            halved += 1
            continue
        if halved and max_strain_growth > 0:  # a failed trial beyond: the radius stays here
            cap, may_grow = min(cap, float(np.abs(E_step).max())), False
        halved = 0
        if du_last is None and max_strain_growth > 0:  # the predictor's trial: the radius
            peak = float(np.abs(E_step).max())
            cap = max_strain_growth * peak if peak > 0 else np.inf
            may_grow = True
        trial = State(u.copy(), state.strain + E_step, np.asarray(stress), np.asarray(tangent))
        f_int = assemble_internal_force(quad, trial.stress, thickness)
        R = f_int - f_ext
        reactions = np.zeros_like(f_ext)
        reactions[fixed] = R[fixed]
        ref = max(float(np.linalg.norm(f_ext + reactions)), atol)
        res = float(np.linalg.norm(R[free]))
        history.append(res)
        if not (np.isfinite(res) and np.all(np.isfinite(trial.tangent))):
            return result(False, trial, reactions, ref, "non-finite stress or tangent", iterations)
        K = assemble_stiffness(quad, trial.tangent, thickness)
        du_f = _solve(K, free, -R[free])
        if du_f is None:  # e.g. a softening point at its limit: a modified-Newton iteration
            du_f = _solve(assemble_stiffness(quad, state.tangent, thickness), free, -R[free])
            modified += 1
        if du_f is None:
            return result(False, trial, reactions, ref,
                          "singular tangent (the committed one too)", iterations)
        scale = max(float(np.linalg.norm(u)), float(np.linalg.norm(u - state.u)))
        if (res <= rtol * ref and np.linalg.norm(du_f) <= max(utol * scale, uatol)
                and strain_converged(quad, E_step, _full(u, free, du_f), strain_tol, uatol)):
            msg = f"converged in {iterations} iterations"
            if modified:
                msg += f" ({modified} with the committed tangent: the trial one was singular)"
            return result(True, trial, reactions, ref, msg, iterations)
        if iterations >= max_iter:
            msg = f"no convergence in {max_iter} iterations (|R| = {res:.3e} N, ref {ref:.3e} N)"
            return result(False, trial, reactions, ref, msg, iterations)
        if max_strain_growth > 0:
            scale, cap = trust_region(quad, E_step, _full(u, free, du_f), cap, may_grow)
            if scale < TRUST_PINNED:  # on the radius and pushing out: the same trial again
                return result(False, trial, reactions, ref,
                              "the Newton correction leaves the strain trust region "
                              f"(max_strain_growth = {max_strain_growth:g}) at once", iterations)
            du_f = du_f * scale
        u[free] += du_f
        du_last = du_f
        iterations += 1


def _full(u, free, du_f) -> np.ndarray:
    """A full displacement vector shaped like ``u``: ``du_f`` on the free dofs, 0 elsewhere."""
    full = np.zeros_like(u)
    full[free] = du_f
    return full


def strain_converged(quad, e, du, strain_tol, uatol=0.0) -> bool:
    """The local convergence test (``strain_tol`` of :func:`solve_step`): every component of
    every Gauss point's strain of the correction ``du`` (full vector) is at most
    ``strain_tol`` times the largest component of the step strain ``e``; True when off (0)
    or when no dof of ``du`` exceeds ``uatol`` (mm: a correction at the rounding floor)."""
    if strain_tol <= 0 or float(np.abs(du).max(initial=0.0)) <= uatol:
        return True
    peak = float(np.abs(e).max(initial=0.0))
    return float(np.abs(gauss_strain(quad, du)).max(initial=0.0)) <= strain_tol * peak


def trust_region(quad, e, du, cap, may_grow) -> tuple[float, float]:
    """The strain trust region's ``(scale, cap)`` for a correction ``du`` (full vector: a
    controlled step, :mod:`taichi_gem.macro.control`, moves the prescribed dofs too) from an iterate of
    step strain ``e``: the scale of :func:`_trust_scale`, after widening the radius by
    ``TRUST_GROWTH`` when the iterate sits on it, the correction points out and the radius
    ``may_grow`` (no failed trial yet)."""
    scale = _trust_scale(quad, e, du, cap)
    if scale < 1 and may_grow and np.abs(e).max() >= (1 - 1e-9) * cap:
        cap *= TRUST_GROWTH  # on the radius, the material fine there, pushing out
        scale = _trust_scale(quad, e, du, cap)
    return scale, cap


def _trust_scale(quad, e, du, cap) -> float:
    """The largest s in [0, 1] with |e + E(s du)| <= cap in every component of every
    Gauss point, ``e`` the iterate's step strain, ``du`` a full displacement correction
    (E linear in u: componentwise e + s d within [-cap, cap])."""
    d = gauss_strain(quad, du)
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(d > 0, (cap - e) / d, np.where(d < 0, (cap + e) / -d, np.inf))
    return float(np.clip(room.min(), 0.0, 1.0))


def solve_path(
    mesh,
    material: MaterialPoint,
    loading: Union[Loads, Callable[[float], Loads]],
    factors: Sequence[float],
    *,
    state: State | None = None,
    start: float = 0.0,
    min_step: float | None = None,
    grow: float = 2.0,
    callback: Callable[[float, StepResult], None] | None = None,
    on_floor: Callable[[], bool] | None = None,
    quad: Quadrature | None = None,
    follow: int = 0,
    first_size: float | None = None,
    on_progress: Callable[[float, State, float, int], None] | None = None,
    **newton,
) -> PathResult:
    """Run a sequence of load factors with automatic step bisection.

    Parameters
    ----------
    mesh : Mesh
    material : MaterialPoint
    loading : Loads or callable
        ``loading(factor) -> Loads`` with totals at that load factor; a :class:`Loads` means
        proportional loading ``loads.scaled(factor)``.
    factors : sequence of float
        Target load factors, visited in order.
    state : State, optional
        Committed state at ``start`` (default :func:`initial_state`).
    start : float
        Load factor of ``state``.
    min_step : float, optional
        Floor on the sub-step size (in load factor); default ``|target - previous| / 1024``.
    grow : float
        After a converged sub-step the next one is ``grow`` times longer (capped by the
        distance to the target).
    callback : callable, optional
        ``callback(factor, result)`` after every committed sub-step (e.g. to write output).
    on_floor : callable, optional
        ``on_floor() -> bool``, called when a failed sub-step would have to drop below
        ``min_step``: the last resort before giving up. True means the material can try
        harder (e.g. :meth:`taichi_gem.coupling.fe2.CellMaterial.escalate`): the failed sub-step is
        tried again at the same size; False (or no ``on_floor``) raises. It is called again
        at every later floor, so it must return False once it has nothing more to try.
    quad : Quadrature, optional
    follow : int
        Path following past a snap-back (:func:`taichi_gem.macro.control.follow`): when a sub-step
        fails at the floor, up to this many sub-steps per load step are taken under indirect
        displacement control of the Gauss point whose strain the failed Newton drove, and
        the load factor comes out (it may go back); displacement control resumes once the
        load factor is past the one that failed. It comes before ``on_floor``, which is
        then the last resort of a controlled step at its own floor. 0: off.
    first_size : float, optional
        Length of the first sub-step (default: the whole way to the first target): where a
        run resumed mid-step left off (``on_progress``).
    on_progress : callable, optional
        ``on_progress(factor, state, size, bisections)`` after every committed sub-step
        under displacement control that does not end its load step, and after a run of
        controlled sub-steps (``follow``) has brought the load factor back past the one
        that failed, with the committed ``state``, the length of the next sub-step and the
        bisections of the load step so far: everything needed to resume there
        (``start=factor, state=state, first_size=size``, the same ``min_step``), e.g. for
        a checkpoint. Not inside a run of controlled sub-steps (their control point and
        step size are not part of it); a resumed load step gets a fresh ``follow`` budget.
    **newton
        Passed to :func:`solve_step` (``thickness``, ``rtol``, ``atol``, ``utol``, ``uatol``,
        ``max_iter``, ``backtracks``, ``max_strain_growth``, ``strain_tol``).

    Returns
    -------
    PathResult

    Raises
    ------
    RuntimeError
        One line naming the load step, the load factor reached and the last residual, when
        a sub-step would have to drop below ``min_step``.

    Notes
    -----
    ``material.commit()`` is called only after a converged sub-step, ``material.revert()``
    after every failed one.
    """
    quad = quadrature(mesh) if quad is None else quad
    load_at = loading.scaled if isinstance(loading, Loads) else loading
    state = initial_state(mesh, material, quad) if state is None else state
    lam, results, substeps, bisections = float(start), [], [], 0
    next_size = None
    for i, target in enumerate(map(float, factors)):
        span = target - lam
        floor = abs(span) / 1024 if min_step is None else float(min_step)
        size = abs(span)  # the next sub-step's length; its sign is that of target - lam
        if i == 0 and first_size is not None:
            size = min(abs(float(first_size)), abs(span))
        followed, cuts0 = 0, bisections
        while True:
            remaining = target - lam
            last = size >= abs(remaining)
            dlam = remaining if last else float(np.copysign(size, remaining))
            res = solve_step(mesh, material, state, load_at(lam + dlam), quad=quad, **newton)
            if res.converged:
                material.commit()
                lam = target if last else lam + dlam
                res = replace(res, load_factor=lam)
                state = res.state
                substeps.append(res)
                if callback is not None:
                    callback(lam, res)
                if last:
                    results.append(res)
                    next_size = size * grow if abs(dlam) >= size else size
                    break
                size *= grow
                if on_progress is not None:
                    on_progress(lam, state, size, bisections - cuts0)
                continue
            material.revert()
            at_floor = abs(dlam) / 2 < floor or span == 0
            if at_floor and follow > followed and span != 0:
                from taichi_gem.macro.control import follow as follow_path

                state, lam, subs, cuts = follow_path(
                    mesh, material, load_at, state, lam, lam + dlam, res, quad=quad,
                    max_steps=follow - followed, grow=grow, on_floor=on_floor,
                    callback=callback, newton=newton)
                substeps.extend(subs)
                bisections += cuts
                followed += len(subs)
                size = max(floor, min(size, abs(target - lam)))
                if on_progress is not None:  # back under displacement control: resumable
                    on_progress(lam, state, size, bisections - cuts0)
                continue
            if at_floor and on_floor is not None and on_floor():
                continue  # the material tries harder: the same sub-step again
            bisections += 1
            if at_floor:
                last_r = (f"{res.residual:.3e} N (reference {res.reference:.3e} N)"
                          if res.residual_history else "none computed")
                raise RuntimeError(
                    f"solve_path: load step {i + 1} ({start if i == 0 else factors[i - 1]:.6g}"
                    f" -> {target:.6g}) failed at load factor {lam:.6g} + {dlam:.3g}; step "
                    f"{dlam / 2:.3g} is below the floor {floor:.3g}; last residual {last_r}: "
                    f"{res.message}"
                )
            size = abs(dlam) / 2  # half the step that failed (it may have been the remainder)
    return PathResult(tuple(results), tuple(substeps), bisections, state, next_size)
