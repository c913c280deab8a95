"""Path following past a local snap-back: indirect displacement control on one Gauss point.

Under displacement control (the load factor ``lambda`` scales the prescribed displacements)
a structure whose softening localizes (a crack opening at a clamp) can have no equilibrium
near the next ``lambda``: the elastic rest of the body unloads faster than the crack opens,
so the load-displacement curve turns back (snap-back). Newton then fails at every step size.
The cure (de Borst 1987; May & Duan 1997, "A local arc-length procedure for strain
softening") is to prescribe a quantity that grows monotonically through the event, a
*local* one, and let ``lambda`` follow, forward or back.

Here that quantity is the strain of the Gauss point ``g`` that localizes, along the direction
``n`` of its strain increment (a unit symmetric tensor):

    tau(u) = n : E_g(u) = v . u,        v = B_g^T [n11, n22, n12]    (1/mm)

since ``n : E = n11 E11 + n22 E22 + n12 gamma12`` with engineering shear. One controlled step
prescribes ``tau(u) - tau(u_n) = dtau`` and solves for ``u`` and ``lambda`` together
(a bordered Newton system). The loads must be affine in ``lambda`` (prescribed displacements
``u_d = u_d0 + lambda ubar``, external force ``f = f0 + lambda fhat``), which every load in a
scene is (a constant pressure has ``fhat = 0``).

Newton step at ``(u, lambda)`` with ``R = f_int(u) - f(lambda)``, constraint
``c = v . (u - u_n) - dtau`` and the tangent ``K``::

    K_ff a = -R_f,      K_ff b = fhat_f - K_fd ubar        (two solves, one factorization)
    dlam = -(c + v_f . a) / (v_f . b + v_d . ubar)
    du_f = a + dlam b,  du_d = dlam ubar

so ``b`` is the response to a unit load factor with the prescribed dofs moving along. The
step is :func:`taichi_gem.macro.newton.newton_step` under :class:`IndirectControl`, with the
same tests and safeguards as a step at a given load factor; the constraint is linear, so it
holds to rounding after the first update.
"""

from __future__ import annotations

import numpy as np

from taichi_gem.macro.assembly import assemble_internal_force, assemble_stiffness
from taichi_gem.macro.bc import constrained_dofs, external_force
from taichi_gem.macro.elements import Quadrature, gauss_strain
from taichi_gem.macro.newton import NewtonSettings, State, StepResult, factor, newton_step

__all__ = ["AffineLoads", "IndirectControl", "LocalControl", "follow", "local_control",
           "softest_point", "solve_step_controlled", "strain_norm", "tangent_rate"]


class AffineLoads:
    """The prescribed displacements and external forces of ``loading`` around ``lam0`` as
    affine functions of the load factor.

    Attributes
    ----------
    fixed : (n_c,) int array
        Constrained dofs.
    u0, ubar : (n_c,) arrays
        Prescribed displacements at ``lam0`` and their rate per unit load factor, mm.
    f0, fhat : (n_dofs,) arrays
        External nodal force at ``lam0`` and its rate, N.

    Raises
    ------
    ValueError
        If ``loading`` is not affine in the load factor (checked at ``lam0 + 0.5``), or the
        constrained dofs change with it.
    """

    def __init__(self, mesh, quad: Quadrature, loading, lam0: float, thickness: float):
        self.lam0 = float(lam0)
        L0, L1, Lh = loading(self.lam0), loading(self.lam0 + 1.0), loading(self.lam0 + 0.5)
        self.fixed, self.u0 = constrained_dofs(mesh, L0.dirichlet)
        fixed1, u1 = constrained_dofs(mesh, L1.dirichlet)
        fixedh, uh = constrained_dofs(mesh, Lh.dirichlet)
        if not (np.array_equal(self.fixed, fixed1) and np.array_equal(self.fixed, fixedh)):
            raise ValueError("path following: the constrained dofs change with the load factor")
        self.ubar = u1 - self.u0
        self.f0 = external_force(mesh, quad, L0, thickness)
        self.fhat = external_force(mesh, quad, L1, thickness) - self.f0
        fh = external_force(mesh, quad, Lh, thickness)
        scale_u = max(np.abs(self.u0).max(initial=0), np.abs(u1).max(initial=0), 1e-300)
        scale_f = max(np.abs(self.f0).max(), np.abs(self.f0 + self.fhat).max(), 1e-300)
        if (np.abs(uh - self.u0 - 0.5 * self.ubar).max(initial=0) > 1e-12 * scale_u
                or np.abs(fh - self.f0 - 0.5 * self.fhat).max() > 1e-12 * scale_f):
            raise ValueError("path following: the loads are not affine in the load factor "
                             "(indirect control needs u_d = u_d0 + lambda ubar, "
                             "f = f0 + lambda fhat)")

    def at(self, dlam: float) -> tuple[np.ndarray, np.ndarray]:
        """Prescribed displacements (n_c,) and external force (n_dofs,) at ``lam0 + dlam``."""
        return self.u0 + dlam * self.ubar, self.f0 + dlam * self.fhat


class LocalControl:
    """The controlled quantity ``tau = v . u`` (see the module docstring).

    Attributes
    ----------
    v : (n_dofs,) array
        1/mm.
    gp : int
        The controlled Gauss point (element-major index).
    direction : (3,) array
        ``[n11, n22, n12]`` of the unit strain direction ``n``.
    """

    def __init__(self, v: np.ndarray, gp: int, direction: np.ndarray):
        self.v, self.gp, self.direction = v, int(gp), direction

    def __call__(self, u: np.ndarray) -> float:
        """tau(u), the strain of the point along ``n``."""
        return float(self.v @ u)


def strain_norm(E: np.ndarray) -> np.ndarray:
    """Tensor norm ``sqrt(E11^2 + E22^2 + 2 E12^2)`` of Voigt rows ``[E11, E22, gamma12]``."""
    E = np.atleast_2d(E)
    return np.sqrt(E[:, 0] ** 2 + E[:, 1] ** 2 + 0.5 * E[:, 2] ** 2)


def local_control(quad: Quadrature, du: np.ndarray, gp: int | None = None
                  ) -> tuple[LocalControl, float]:
    """Control on Gauss point ``gp`` (default: the one with the largest strain of the
    displacement increment ``du`` (n_dofs,)), along the direction of that strain there.

    Returns
    -------
    control : LocalControl
    rate : float
        ``tau(du)``: the controlled strain of the increment itself (the norm of its strain
        at that point; 0 if ``du`` has no strain there).
    """
    dE = gauss_strain(quad, du)
    norms = strain_norm(dE)
    g = int(np.argmax(norms)) if gp is None else int(gp)
    rate = float(norms[g])
    n = np.array([dE[g, 0], dE[g, 1], 0.5 * dE[g, 2]]) / (rate if rate > 0 else 1.0)
    e, p = divmod(g, quad.dA.shape[1])
    v = np.zeros(quad.n_dofs)
    np.add.at(v, quad.dofs[e], n @ quad.B[e, p])
    return LocalControl(v, g, n), rate


def softest_point(quad: Quadrature, du: np.ndarray, trial_tangent: np.ndarray,
                  committed_tangent: np.ndarray) -> tuple[int, float]:
    """The Gauss point whose material softened most along the strain of ``du``.

    For each point the ratio ``s = dE . C_trial dE / dE . C_committed dE`` of the trial
    tangent to the committed one, along that point's strain ``dE`` of ``du`` (n_dofs,):
    1 for a point that stayed elastic, below 1 where it softened, negative past its peak.

    Returns
    -------
    gp : int
        argmin of ``s`` (-1 if ``du`` strains no point).
    s : float
        Its ratio.
    """
    dE = gauss_strain(quad, du)
    qt = np.einsum("gi,gij,gj->g", dE, trial_tangent, dE)
    qc = np.einsum("gi,gij,gj->g", dE, committed_tangent, dE)
    ok = (qc > 0) & (strain_norm(dE) > 0)
    if not np.any(ok):
        return -1, 1.0
    ratio = np.where(ok, qt / np.where(ok, qc, 1.0), np.inf)
    g = int(np.argmin(ratio))
    return g, float(ratio[g])


def _load_rate(lu, K, loads: AffineLoads, free) -> np.ndarray:
    """Free part of ``du/dlambda``: ``K_ff^-1 (fhat_f - K_fd ubar)`` with ``lu`` the LU of
    ``K_ff`` (the response to a unit load factor, prescribed dofs moving along)."""
    with np.errstate(all="ignore"):
        return lu.solve(loads.fhat[free] - K[free][:, loads.fixed] @ loads.ubar)


def tangent_rate(quad: Quadrature, K, loads: AffineLoads, free) -> np.ndarray | None:
    """``du/dlambda`` (n_dofs,) of the linear problem with stiffness K (the prescribed dofs
    move with ``ubar``). None if K_ff is singular."""
    lu = factor(K, free)
    if lu is None:
        return None
    b = np.zeros(quad.n_dofs)
    b[loads.fixed] = loads.ubar
    b[free] = _load_rate(lu, K, loads, free)
    return b if np.all(np.isfinite(b)) else None


class IndirectControl:
    """The constraint of a step of indirect displacement control: ``tau`` grows by ``dtau``
    from the committed state, the load factor ``lam0 + mu`` comes out (module docstring).

    Attributes
    ----------
    fixed, free : int arrays
        Constrained and free dofs.
    """

    label = "controlled step: "
    controlled = True

    def __init__(self, mesh, quad: Quadrature, loads: AffineLoads, control: LocalControl,
                 dtau: float, thickness: float):
        self.loads, self.control, self.dtau = loads, control, float(dtau)
        self.quad, self.thickness = quad, thickness
        self.fixed = loads.fixed
        self.free = np.setdiff1d(np.arange(mesh.n_dofs), self.fixed)
        self.v_f, self.v_d = control.v[self.free], control.v[self.fixed]

    def predictor(self, state: State, K) -> tuple[np.ndarray, float] | None:
        """From the committed state (``u_d`` may lag ``u_d0``: its lag linearized with the
        committed tangent ``K``) one bordered solve; None if singular or if the control does
        not see the load."""
        loads, fixed = self.loads, self.fixed
        u = state.u.copy()
        u[fixed] = loads.u0
        R = assemble_internal_force(self.quad, state.stress, self.thickness) - loads.f0
        R = R + K[:, fixed] @ (loads.u0 - state.u[fixed])  # linearized lag of u_d
        step = self._bordered(K, R[self.free], self.control(u - state.u) - self.dtau)
        if step is None:
            return None
        return u + step[0], step[1]

    def force(self, mu: float) -> np.ndarray:
        """External force at load factor ``lam0 + mu``, N."""
        return self.loads.at(mu)[1]

    def correction(self, K, R_f, du_total) -> tuple[np.ndarray, float] | None:
        """The bordered Newton step at constraint residual ``v . du_total - dtau``."""
        return self._bordered(K, R_f, self.control(du_total) - self.dtau)

    def load_factor(self, mu: float) -> float:
        """``lam0 + mu``."""
        return self.loads.lam0 + mu

    def _bordered(self, K, R_f, g):
        """(du (n_dofs,), dlam) of the bordered system at constraint residual g, or None."""
        loads, free = self.loads, self.free
        lu = factor(K, free)
        if lu is None:
            return None
        with np.errstate(all="ignore"):
            a = lu.solve(-R_f)
        b = _load_rate(lu, K, loads, free)
        den = float(self.v_f @ b + self.v_d @ loads.ubar)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or den == 0:
            return None
        dl = -(g + float(self.v_f @ a)) / den
        du = np.zeros(self.quad.n_dofs)
        du[free] = a + dl * b
        du[self.fixed] = dl * loads.ubar
        return du, dl


def solve_step_controlled(mesh, material, state, loads: AffineLoads, control: LocalControl,
                          dtau: float, *, quad: Quadrature, thickness: float = 1.0,
                          rtol: float = 1e-8, utol: float = 1e-8, atol: float = 1e-12,
                          uatol: float | None = None, max_iter: int = 25, backtracks: int = 0,
                          max_strain_growth: float = 0.0, strain_tol: float = 0.0,
                          **_ignored) -> StepResult:
    """One step of indirect displacement control: ``tau`` grows by ``dtau`` from ``state``
    (the committed state at ``loads.lam0``), the load factor comes out.

    Parameters
    ----------
    mesh, material, state
        As in :func:`taichi_gem.macro.solver.solve_step`.
    loads : AffineLoads
        The loading around the committed load factor.
    control : LocalControl
    dtau : float
        Increment of the controlled strain (dimensionless).
    rtol, utol, atol, uatol, max_iter, thickness, backtracks, max_strain_growth, strain_tol
        The fields of :class:`~taichi_gem.macro.newton.NewtonSettings` (other keywords are
        ignored).

    Returns
    -------
    StepResult
        ``load_factor`` is the load factor reached (``loads.lam0 + dlambda``). Never raises
        on non-convergence; the material keeps its last trial (commit or revert it).
    """
    settings = NewtonSettings(thickness, rtol, utol, atol, uatol, max_iter, backtracks,
                              max_strain_growth, strain_tol)
    constraint = IndirectControl(mesh, quad, loads, control, dtau, thickness)
    return newton_step(mesh, material, state, constraint, quad, settings)


def follow(mesh, material, loading, state, lam: float, lam_fail: float, failed, *,
           quad: Quadrature, max_steps: int, grow: float = 2.0, on_floor=None,
           callback=None, newton: dict):
    """Controlled sub-steps from the committed ``(state, lam)`` until the load factor has
    passed ``lam_fail``, the factor that displacement control could not reach.

    The controlled point is the one whose material softened most in the failed step
    (:func:`softest_point`, along the strain of its last Newton iterate ``failed.attempt``:
    e.g. the cell whose bonds break; its trial tangent is ``failed.state.tangent``); if no
    point softened (ratio above 1/2), the one with the largest strain in that iterate
    (where Newton tried to put the strain). The direction is that of the point's strain
    rate ``B du/dlambda`` under the committed tangent, signed so that ``tau`` grows with
    the load factor there. The first ``dtau`` is the point's strain in a step the size of
    the failed one (``|lam_fail - lam|``); it grows by ``grow`` after a converged step and
    halves after a failed one; at 1/1024 of the first, ``on_floor()`` (the material's
    rescue) may allow a retry.

    Returns
    -------
    state : State
        The committed state at the end.
    lam : float
        Its load factor (past ``lam_fail``).
    substeps : list of StepResult
        The committed controlled steps (``load_factor`` set), also passed to
        ``callback(lam, result)`` as they commit.
    cuts : int
        Halvings of ``dtau``.

    Raises
    ------
    RuntimeError
        One line, when a step fails at the floor, or ``lam`` is not past ``lam_fail`` after
        ``max_steps`` steps (the structure's capacity may be spent).
    """
    thickness = newton.get("thickness", 1.0)
    loads = AffineLoads(mesh, quad, loading, lam, thickness)
    sign = 1.0 if lam_fail >= lam else -1.0
    free = np.setdiff1d(np.arange(mesh.n_dofs), loads.fixed)
    b = tangent_rate(quad, assemble_stiffness(quad, state.tangent, thickness), loads, free)
    attempt = (failed.attempt if failed.attempt is not None else failed.state.u) - state.u
    gp, ratio = softest_point(quad, attempt, failed.state.tangent, state.tangent)
    if ratio > 0.5:
        gp = int(np.argmax(strain_norm(gauss_strain(quad, attempt))))
    if b is None or gp < 0:
        raise RuntimeError(f"path following failed at load factor {lam:.6g}: no point to "
                           "control (the failed step has no strain, or the committed "
                           "tangent is singular)")
    control, rate = local_control(quad, sign * abs(lam_fail - lam) * b, gp)
    if rate == 0.0:
        raise RuntimeError(f"path following failed at load factor {lam:.6g}: the load does "
                           f"not strain Gauss point {gp}, the one to control")
    dtau = first = rate
    floor = first / 1024
    substeps, cuts = [], 0
    where = f"(Gauss point {control.gp})"
    while True:
        loads = AffineLoads(mesh, quad, loading, lam, thickness)
        res = solve_step_controlled(mesh, material, state, loads, control, dtau, quad=quad,
                                    **newton)
        if res.converged:
            material.commit()
            state, lam = res.state, float(res.load_factor)
            substeps.append(res)
            if callback is not None:
                callback(lam, res)
            if sign * (lam - lam_fail) > 0:
                return state, lam, substeps, cuts
            if len(substeps) >= max_steps:
                raise RuntimeError(
                    f"path following failed at load factor {lam:.6g}: not back past "
                    f"{lam_fail:.6g} after {max_steps} controlled steps {where} (the "
                    "structure may have lost its capacity)")
            dtau *= grow
            continue
        material.revert()
        if dtau / 2 < floor:
            if on_floor is not None and on_floor():
                continue
            raise RuntimeError(
                f"path following failed at load factor {lam:.6g}: controlled step "
                f"{dtau:.3g} {where} is at the floor {floor:.3g}; last residual "
                f"{res.residual:.3e} N: {res.message}")
        dtau /= 2
        cuts += 1
