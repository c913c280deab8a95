"""The one Newton loop of the macro solver, for any linear constraint on the step.

A step starts at the committed state ``u_n`` (stress ``Sigma_n``, tangent ``C_n``) and looks
for ``(u, mu)`` with ``R(u, mu) = f_int(u) - f_ext(mu)`` zero on the free dofs, ``mu`` the
step's change of load factor where the constraint lets it move. The *constraint* says how
the prescribed dofs and ``mu`` follow ``u``:

- :class:`~taichi_gem.macro.solver.LoadControl`: the load factor is given (``mu = 0``, the
  prescribed displacements and loads are those of the step's end), the correction solves
  ``K_ff du_f = -R_f``;
- :class:`~taichi_gem.macro.control.IndirectControl`: one Gauss point's strain grows by a
  given amount and the load factor comes out of a bordered system (path following).

Algorithm (the same for both):

1. Predictor from the committed tangent: ``constraint.predictor`` gives the first iterate.
2. Iterate: ``E_step = B (u - u_n)`` (the TOTAL increment of the step, never an
   accumulation of trial increments); ``Sigma, C = material.trial(E_step)``;
   ``R = f_int(Sigma) - f_ext(mu)``; the correction ``(du, dmu)`` from the constraint with the
   trial tangent, or, where that one is singular (a softening point at its limit), with the
   committed tangent (a modified-Newton iteration: slower, but it goes on).
   Converged when ``|R_f| <= rtol * max(|f_ext + r|, atol)`` (``r`` the reactions),
   ``|du_f| <= max(utol * max(|u|, |u - u_n|), uatol)`` and, with ``strain_tol > 0``, no
   component of any Gauss point's strain of ``du`` exceeds ``strain_tol`` times the largest
   component of the step strain; the correction is then not applied, so the material's last
   trial is exactly the returned state. Otherwise ``u += du``, ``mu += dmu``.

``iterations`` counts linear solves applied to ``u`` (the predictor is the first), so a
linear material converges in 1. With ``backtracks > 0`` a
:class:`~taichi_gem.macro.material.MaterialFailure` at a corrected iterate halves that
correction (up to ``backtracks`` times) before it counts. With ``max_strain_growth = g > 0`` a
correction is shortened, before it is tried, so that no Gauss-point strain increment of the
step exceeds a radius, first g times the largest of the predictor's (a trust region: a
softening tangent's correction can be many times too long); the radius widens while iterates
on it have a state and the corrections point out, and stops widening at the first failed
trial of the step, which then fixes it at the halved iterate. A correction of a linear
constraint keeps it (``v . du = 0`` once it holds), so a shortened one does too. A
:class:`~taichi_gem.macro.material.MaterialFailure`, a singular committed tangent too, a
non-finite value or ``max_iter`` iterations end the step with ``converged=False``; the caller
reverts the material and cuts the step.

Lazy tangents. A material with the optional methods ``trial_stress(E_step)`` and
``trial_tangent()`` (:class:`~taichi_gem.macro.material.MaterialPoint`) is asked for an
iterate's tangent only when the step goes on from it: where the residual already passes its
test, the correction of the last tangent computed (the iterate before's, or the committed
one) decides the displacement and strain tests, and the step converges without the
converged iterate's own tangent; the returned state then carries that last tangent, which
the next step's predictor uses. The two corrections differ by (K_k - K_(k-1)) du, of second
order near the solution; the cells' tangent is about a third of a coupled trial
(docs/decisions/lazy-tangent.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse.linalg as spla

from taichi_gem.macro.assembly import assemble_internal_force, assemble_stiffness
from taichi_gem.macro.elements import Quadrature, gauss_strain
from taichi_gem.macro.material import MaterialFailure, MaterialPoint

__all__ = ["Constraint", "NewtonSettings", "State", "StepResult", "newton_step", "factor",
           "strain_converged", "trust_region", "TRUST_PINNED", "TRUST_GROWTH"]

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
# Materials with the lazy protocol get their tangent only where the iteration goes on from
# an iterate (module docstring; off only to measure it, docs/decisions/lazy-tangent.md).
LAZY_TANGENTS = True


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
    """The outcome of one Newton step (:func:`newton_step`).

    Attributes
    ----------
    converged : bool
    state : State
        The last trial state (the converged state if ``converged``).
    reactions : (n_dofs,) array
        Support forces on the body at the constrained dofs, N; zero on free dofs.
    f_ext : (n_dofs,) array
        External nodal forces at the last evaluation, N.
    iterations : int
        Linear solves applied to the displacement (predictor included).
    residual_history : tuple of float
        ``|R_f|`` in N after each material evaluation.
    reference : float
        ``max(|f_ext + r|, atol)`` at the last evaluation, N.
    message : str
        Why the step ended.
    load_factor : float or None
        The load factor reached: set by the constraint of indirect control, and by
        :func:`taichi_gem.macro.solver.solve_path` for a step at a given factor.
    attempt : (n_dofs,) array or None
        The displacement of the last Newton iterate, also when the material failed there
        (then ``state`` is the trial before it): where Newton tried to go. Path following
        (:mod:`taichi_gem.macro.control`) picks its controlled point from it.
    controlled : bool
        True for a step of indirect displacement control (the load factor came out of the
        step), False for one at a prescribed load factor.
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


@dataclass(frozen=True)
class NewtonSettings:
    """Tolerances and safeguards of :func:`newton_step`.

    Attributes
    ----------
    thickness : float
        Out-of-plane thickness, mm.
    rtol, atol : float
        Relative and absolute (N) residual tolerance.
    utol : float
        Relative displacement-correction tolerance.
    uatol : float or None
        Absolute displacement-correction tolerance, mm (None: 1e-12 x the mesh's
        bounding-box size), so that a step that stays at u = 0 can converge.
    max_iter : int
        Maximum number of linear solves.
    backtracks : int
        When the material fails (:class:`~taichi_gem.macro.material.MaterialFailure`) at a
        Newton iterate after the first, the last correction is halved and the trial
        repeated, up to this many times per iteration, before the step fails (0: fail at
        once). The correction of a softening tangent can overshoot far into a region where
        the material has no state (a cell without equilibrium), while a shorter one does not.
    max_strain_growth : float
        When > 0: a correction is scaled down (before its trial) to the longest one that
        keeps every component of every Gauss point's step strain within this many times the
        largest component of the predictor's; 0 leaves corrections alone. Near the solution
        corrections are small, so it does not slow convergence there. An iterate on the
        radius whose correction points out of it widens the radius by ``TRUST_GROWTH`` (once
        per iteration), until a trial fails (halved away by ``backtracks``): from then on
        the radius stays at (at most) the halved iterate's largest step strain, and an
        iterate on it whose correction points out (a scale below ``TRUST_PINNED``) ends the
        step (``converged=False``).
    strain_tol : float
        When > 0, a local test joins the two global ones: the next correction's strain, at
        every Gauss point and in every component, is at most this fraction of the largest
        step strain. In a softening band the macro stiffness is nearly zero, so a residual
        within ``rtol`` (and a displacement correction small in norm) can stand for band
        strains far from equilibrium. 0 (default): off.
    """

    thickness: float = 1.0
    rtol: float = 1e-8
    utol: float = 1e-8
    atol: float = 1e-12
    uatol: float | None = None
    max_iter: int = 25
    backtracks: int = 0
    max_strain_growth: float = 0.0
    strain_tol: float = 0.0


class Constraint(Protocol):
    """How the prescribed dofs and the load factor follow the Newton iterate.

    Attributes
    ----------
    fixed, free : int arrays
        Constrained and free dofs.
    label : str
        Prefix of the step's messages ("" or e.g. "controlled step: ").
    controlled : bool
        Whether the load factor comes out of the step (:attr:`StepResult.controlled`).
    """

    fixed: np.ndarray
    free: np.ndarray
    label: str
    controlled: bool

    def predictor(self, state: State, K) -> tuple[np.ndarray, float] | None:
        """The first iterate ``(u, mu)`` from the committed ``state`` and its stiffness
        ``K``; None if the committed tangent is singular."""

    def force(self, mu: float) -> np.ndarray:
        """External nodal force (n_dofs,) N at load-factor change ``mu``."""

    def correction(self, K, R_f: np.ndarray, du_total: np.ndarray
                   ) -> tuple[np.ndarray, float] | None:
        """Newton correction ``(du (n_dofs,), dmu)`` at the iterate whose displacement from
        the committed state is ``du_total``, residual ``R_f`` on the free dofs and
        stiffness ``K``; None if singular."""

    def load_factor(self, mu: float) -> float | None:
        """The load factor reported for ``mu`` (None where the caller sets it)."""


def factor(K, free):
    """LU of ``K_ff``; None if singular."""
    try:
        with np.errstate(all="ignore"):
            return spla.splu(K[free][:, free].tocsc())
    except RuntimeError:  # "Factor is exactly singular"
        return None


def newton_step(mesh, material: MaterialPoint, state: State, constraint: Constraint,
                quad: Quadrature, settings: NewtonSettings) -> StepResult:
    """Newton iterations for one quasi-static step under ``constraint`` (module docstring).

    Parameters
    ----------
    mesh : Mesh
    material : MaterialPoint
        Batch of ``mesh.n_gp`` points; its committed state must correspond to ``state``.
    state : State
        Last committed state.
    constraint : Constraint
    quad : Quadrature
    settings : NewtonSettings

    Returns
    -------
    StepResult
        Never raises on non-convergence: check ``converged``. The material is left with its
        last trial state; commit or revert it.
    """
    s, c = settings, constraint
    free, fixed, tag = c.free, c.fixed, c.label
    uatol = s.uatol
    if uatol is None:
        uatol = 1e-12 * float(np.ptp(mesh.nodes, axis=0).max())  # mm
    history: list[float] = []
    f_ext = c.force(0.0)

    def result(ok, st, r, ref, msg, its, mu):
        return StepResult(ok, st, r, f_ext, its, tuple(history), ref, tag + msg,
                          load_factor=c.load_factor(mu), attempt=u.copy(),
                          controlled=c.controlled)

    lazy = LAZY_TANGENTS and callable(getattr(material, "trial_stress", None)) and callable(
        getattr(material, "trial_tangent", None))
    u = state.u.copy()
    K_last = assemble_stiffness(quad, state.tangent, s.thickness)  # of the last tangent
    first = c.predictor(state, K_last)
    ref = s.atol
    if first is None:
        return result(False, state, np.zeros(mesh.n_dofs), ref,
                      "singular committed tangent", 0, 0.0)
    u, mu = first
    iterations, modified, halved = 1, 0, 0
    last = None  # the correction (du, dmu) that led to u (None for the predictor)
    trial = state  # the last trial the material produced (returned if a later one fails)
    cap, may_grow = np.inf, True  # the strain trust region (set at the predictor's trial)
    while True:
        E_step = gauss_strain(quad, u - state.u)
        try:
            if lazy:
                stress, tangent = material.trial_stress(E_step), None
            else:
                stress, tangent = material.trial(E_step)
        except MaterialFailure as err:
            if last is None or halved >= s.backtracks:
                extra = f" ({halved} halvings of the correction)" if halved else ""
                return result(False, trial, np.zeros(mesh.n_dofs), ref,
                              f"material failure{extra}: {err}", iterations, mu)
            last = (0.5 * last[0], 0.5 * last[1])  # back along the correction
            u -= last[0]
            mu -= last[1]
            halved += 1
            continue
        if s.max_strain_growth > 0:
            if last is None:  # the predictor's trial: the radius
                peak = float(np.abs(E_step).max())
                cap = s.max_strain_growth * peak if peak > 0 else np.inf
            elif halved:  # a failed trial beyond: the radius stays here
                cap, may_grow = min(cap, float(np.abs(E_step).max())), False
        halved = 0
        f_ext = c.force(mu)
        R = assemble_internal_force(quad, np.asarray(stress), s.thickness) - f_ext
        reactions = np.zeros(mesh.n_dofs)
        reactions[fixed] = R[fixed]
        ref = max(float(np.linalg.norm(f_ext + reactions)), s.atol)
        res = float(np.linalg.norm(R[free]))
        history.append(res)
        scale = max(float(np.linalg.norm(u)), float(np.linalg.norm(u - state.u)))

        def converged(du):
            return (res <= s.rtol * ref and np.linalg.norm(du[free]) <= max(s.utol * scale, uatol)
                    and strain_converged(quad, E_step, du, s.strain_tol, uatol))

        if lazy and np.isfinite(res) and res <= s.rtol * ref:
            # the test with the last tangent's correction: the converged iterate's own
            # tangent would serve only this test (module docstring, "Lazy tangents")
            step = c.correction(K_last, R[free], u - state.u)
            if step is not None and converged(step[0]):
                trial = State(u.copy(), state.strain + E_step, np.asarray(stress),
                              trial.tangent)
                return result(True, trial, reactions, ref,
                              f"converged in {iterations} iterations (tangent of the iterate "
                              "before)", iterations, mu)
        if lazy:
            try:
                tangent = material.trial_tangent()
            except MaterialFailure as err:
                return result(False, trial, reactions, ref, f"material failure: {err}",
                              iterations, mu)
        trial = State(u.copy(), state.strain + E_step, np.asarray(stress), np.asarray(tangent))
        if not (np.isfinite(res) and np.all(np.isfinite(trial.tangent))):
            return result(False, trial, reactions, ref, "non-finite stress or tangent",
                          iterations, mu)
        K_last = assemble_stiffness(quad, trial.tangent, s.thickness)
        step = c.correction(K_last, R[free], u - state.u)
        if step is None:  # e.g. a softening point at its limit: a modified-Newton iteration
            step = c.correction(assemble_stiffness(quad, state.tangent, s.thickness), R[free],
                                u - state.u)
            modified += 1
        if step is None:
            return result(False, trial, reactions, ref,
                          "singular tangent (the committed one too)", iterations, mu)
        du, dmu = step
        if converged(du):
            msg = f"converged in {iterations} iterations"
            if modified:
                msg += f" ({modified} with the committed tangent: the trial one was singular)"
            return result(True, trial, reactions, ref, msg, iterations, mu)
        if iterations >= s.max_iter:
            msg = f"no convergence in {s.max_iter} iterations (|R| = {res:.3e} N, ref {ref:.3e} N)"
            return result(False, trial, reactions, ref, msg, iterations, mu)
        if s.max_strain_growth > 0:
            scale, cap = trust_region(quad, E_step, du, cap, may_grow)
            if scale < TRUST_PINNED:  # on the radius and pushing out: the same trial again
                return result(False, trial, reactions, ref,
                              "the Newton correction leaves the strain trust region "
                              f"(max_strain_growth = {s.max_strain_growth:g}) at once",
                              iterations, mu)
            du, dmu = du * scale, dmu * scale
        u += du
        mu += dmu
        last = (du, dmu)
        iterations += 1


def strain_converged(quad, e, du, strain_tol, uatol=0.0) -> bool:
    """The local convergence test (``strain_tol`` of :class:`NewtonSettings`): every
    component of every Gauss point's strain of the correction ``du`` (full vector) is at most
    ``strain_tol`` times the largest component of the step strain ``e``; True when off (0)
    or when no dof of ``du`` exceeds ``uatol`` (mm: a correction at the rounding floor)."""
    if strain_tol <= 0 or float(np.abs(du).max(initial=0.0)) <= uatol:
        return True
    peak = float(np.abs(e).max(initial=0.0))
    return float(np.abs(gauss_strain(quad, du)).max(initial=0.0)) <= strain_tol * peak


def trust_region(quad, e, du, cap, may_grow) -> tuple[float, float]:
    """The strain trust region's ``(scale, cap)`` for a correction ``du`` (full vector: a
    controlled step moves the prescribed dofs too) from an iterate of step strain ``e``: the
    scale of :func:`trust_scale`, after widening the radius by ``TRUST_GROWTH`` when the
    iterate sits on it, the correction points out and the radius ``may_grow`` (no failed
    trial yet)."""
    scale = trust_scale(quad, e, du, cap)
    if scale < 1 and may_grow and np.abs(e).max() >= (1 - 1e-9) * cap:
        cap *= TRUST_GROWTH  # on the radius, the material fine there, pushing out
        scale = trust_scale(quad, e, du, cap)
    return scale, cap


def trust_scale(quad, e, du, cap) -> float:
    """The largest s in [0, 1] with |e + E(s du)| <= cap in every component of every
    Gauss point, ``e`` the iterate's step strain, ``du`` a full displacement correction
    (E linear in u: componentwise e + s d within [-cap, cap])."""
    d = gauss_strain(quad, du)
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(d > 0, (cap - e) / d, np.where(d < 0, (cap + e) / -d, np.inf))
    return float(np.clip(room.min(), 0.0, 1.0))
