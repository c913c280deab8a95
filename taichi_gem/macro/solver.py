"""Quasi-static load steps at prescribed load factors, and a load path with step bisection.

One step at a given load factor is :func:`taichi_gem.macro.newton.newton_step` under
:class:`LoadControl`: the prescribed displacements and loads are those of the step's end,
the predictor solves with the committed tangent ``K_ff du_f = -(R_f(u_n) + K_fd du_d)``
(``du_d`` the change of the prescribed displacements, ``R = f_int - f_ext`` with the step's
external load), and every correction ``K_ff du_f = -R_f``. :func:`solve_path` visits a
sequence of load factors, halving a sub-step that fails and, past a snap-back, following the
path under indirect control (:mod:`taichi_gem.macro.control`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence, Union

import numpy as np

from taichi_gem.macro.assembly import assemble_internal_force
from taichi_gem.macro.bc import Loads, constrained_dofs, external_force
from taichi_gem.macro.control import follow as follow_path
from taichi_gem.macro.elements import Quadrature, quadrature
from taichi_gem.macro.material import MaterialPoint
from taichi_gem.macro.newton import NewtonSettings, State, StepResult, factor, newton_step

__all__ = ["State", "StepResult", "PathResult", "LoadControl", "initial_state", "solve_step",
           "solve_path"]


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


def _solve(K, free, rhs):
    """Solve ``K_ff x = rhs``; None if singular or non-finite."""
    lu = factor(K, free)
    if lu is None:
        return None
    with np.errstate(all="ignore"):
        x = lu.solve(rhs)
    return x if np.all(np.isfinite(x)) else None


class LoadControl:
    """The constraint of a step at a prescribed load factor (``loads`` at the step's end):
    the load factor does not move (``mu = 0``).

    Attributes
    ----------
    fixed, free : int arrays
        Constrained and free dofs.
    values : (n_c,) array
        Prescribed displacements at the end of the step, mm.
    f_ext : (n_dofs,) array
        External nodal force at the end of the step, N.
    """

    label = ""
    controlled = False

    def __init__(self, mesh, quad: Quadrature, loads: Loads, thickness: float):
        self.fixed, self.values = constrained_dofs(mesh, loads.dirichlet)
        self.free = np.setdiff1d(np.arange(mesh.n_dofs), self.fixed)
        self.f_ext = external_force(mesh, quad, loads, thickness)
        self.quad, self.thickness = quad, thickness

    def predictor(self, state: State, K) -> tuple[np.ndarray, float] | None:
        """``u_d`` at its end value, ``K_ff du_f = -(R_f + K_fd du_d)`` with the committed
        tangent ``K``; None if that is singular."""
        fixed, free = self.fixed, self.free
        R = assemble_internal_force(self.quad, state.stress, self.thickness) - self.f_ext
        du_d = self.values - state.u[fixed]
        du_f = _solve(K, free, -(R[free] + K[free][:, fixed] @ du_d))
        if du_f is None:
            return None
        u = state.u.copy()
        u[fixed] = self.values
        u[free] += du_f
        return u, 0.0

    def force(self, mu: float) -> np.ndarray:
        """The step's external force (the load factor is fixed), N."""
        return self.f_ext

    def correction(self, K, R_f, du_total) -> tuple[np.ndarray, float] | None:
        """``K_ff du_f = -R_f`` (prescribed dofs stay); None if singular."""
        du_f = _solve(K, self.free, -R_f)
        if du_f is None:
            return None
        du = np.zeros(self.quad.n_dofs)
        du[self.free] = du_f
        return du, 0.0

    def load_factor(self, mu: float) -> None:
        """None: :func:`solve_path` knows the step's load factor."""
        return None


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
    """Newton iterations for one quasi-static load step to the totals ``loads``.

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
    thickness, rtol, utol, atol, uatol, max_iter, backtracks, max_strain_growth, strain_tol
        The fields of :class:`~taichi_gem.macro.newton.NewtonSettings`.

    Returns
    -------
    StepResult
        Never raises on non-convergence: check ``converged``. The material is left with
        its last trial state; commit or revert it.
    """
    quad = quadrature(mesh) if quad is None else quad
    settings = NewtonSettings(thickness, rtol, utol, atol, uatol, max_iter, backtracks,
                              max_strain_growth, strain_tol)
    return newton_step(mesh, material, state, LoadControl(mesh, quad, loads, thickness),
                       quad, settings)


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
