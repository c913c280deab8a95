"""taichi_gem.macro.control: path following past a snap-back, against the closed form of a softening bar.

A bar of n elements of length h in uniaxial tension, pulled by its right end U = lambda U_max.
One element softens linearly after its peak (slope -H) down to zero stress; the others stay
elastic (modulus E). Equilibrium makes the stress sigma the same in every element, so

    U = h eps_s + (n - 1) h sigma / E,       sigma = f(eps_s)

with eps_s the softening element's strain. With (n - 1) H / E > 1 the end displacement
decreases while the element softens (snap-back): displacement control has no equilibrium
just past the peak, and the path comes back past the peak displacement only once the element
has lost its stress (U = h eps_s on the plateau). Like a granular cell, the test material
fails (MaterialFailure) when a trial asks for a strain increment above ``JUMP``, so Newton
cannot jump to the far branch either.
"""

import numpy as np
import pytest

from taichi_gem.macro import (Dirichlet, Loads, MaterialFailure, gauss_strain, quadrature, rectangle,
                   solve_path)
from taichi_gem.macro.control import AffineLoads, local_control, solve_step_controlled, strain_norm

E_MOD, H_SOFT, N_EL, H_EL = 100.0, 50.0, 5, 1.0  # MPa, MPa, elements, mm
WEAK = 2  # the softening element
SIG_P = 1.0  # its peak stress, MPa; the others peak at twice that (never reached)
U_MAX = 0.08  # mm at load factor 1: past the peak (0.05) and the plateau's return (0.05)
JUMP = 5e-3  # the largest eps11 increment of one trial


class SofteningBar:
    """sigma11 = f(eps11) with history (secant unloading), sigma22 = E eps22, sigma12 = E/2
    gamma12; f linear to the peak ``s_p`` at ``s_p / E``, then slope ``-H`` to zero."""

    def __init__(self, n_gp, peaks):
        self.n_gp, self.peaks = n_gp, np.asarray(peaks, dtype=float)
        self.E = np.zeros((n_gp, 3))
        self.kappa = np.zeros(n_gp)  # largest eps11 reached
        self._trial = None

    def envelope(self, e):
        ep = self.peaks / E_MOD
        s = np.where(e <= ep, E_MOD * e, np.maximum(self.peaks - H_SOFT * (e - ep), 0.0))
        t = np.where(e <= ep, E_MOD, np.where(s > 0, -H_SOFT, 0.0))
        return s, t

    def trial(self, E_step):
        if np.abs(E_step[:, 0]).max() > JUMP:
            raise MaterialFailure(f"strain increment {np.abs(E_step[:, 0]).max():.3g} > {JUMP}")
        E = self.E + E_step
        e = E[:, 0]
        kappa = np.maximum(self.kappa, e)
        s_env, t_env = self.envelope(kappa)
        loading = e >= self.kappa
        secant = np.where(kappa > 0, s_env / np.where(kappa > 0, kappa, 1.0), E_MOD)
        s11 = np.where(loading, s_env, secant * e)
        t11 = np.where(loading, t_env, secant)
        self._trial = (E, kappa)
        stress = np.column_stack([s11, E_MOD * E[:, 1], 0.5 * E_MOD * E[:, 2]])
        tangent = np.zeros((self.n_gp, 3, 3))
        tangent[:, 0, 0], tangent[:, 1, 1], tangent[:, 2, 2] = t11, E_MOD, 0.5 * E_MOD
        return stress, tangent

    def commit(self):
        self.E, self.kappa = self._trial
        self._trial = None

    def revert(self):
        self._trial = None


def bar():
    mesh = rectangle(N_EL * H_EL, 1.0, N_EL, 1)
    quad = quadrature(mesh)
    peaks = np.full(mesh.n_gp, 2 * SIG_P)
    peaks[4 * WEAK:4 * WEAK + 4] = SIG_P
    loads = Loads((Dirichlet("left", 0, 0.0), Dirichlet("bottom", 1, 0.0),
                   Dirichlet("right", 0, U_MAX)), ())
    return mesh, quad, SofteningBar(mesh.n_gp, peaks), loads


def test_displacement_control_alone_fails_at_the_snap_back():
    mesh, quad, mat, loads = bar()
    with pytest.raises(RuntimeError, match="below the floor"):
        solve_path(mesh, mat, loads, [1.0], min_step=1e-3)


def test_path_follows_the_closed_form_snap_back():
    mesh, quad, mat, loads = bar()
    path = solve_path(mesh, mat, loads, [1.0], min_step=1e-3, follow=200, rtol=1e-10, atol=1e-5,
                     
                      utol=1e-12)
    lams = np.array([r.load_factor for r in path.substeps])
    assert path.results[-1].load_factor == 1.0
    # it went back: the load factor fell below the plateau's return (h eps_f / U_MAX = 0.375
    # where the stress reaches zero) at least to within one controlled step, then came back
    assert lams.min() < 0.5 and np.any(np.diff(lams) < 0)
    # the sub-steps say which were controlled: the load factor went back only in those,
    # and displacement control took over again to end at the target
    ctl = np.array([r.controlled for r in path.substeps])
    assert ctl.any() and not ctl[-1], ctl
    assert np.all(ctl[1:][np.diff(lams) < 0]), (lams, ctl)
    eps_p = SIG_P / E_MOD
    for r in path.substeps:
        s = r.stress.reshape(N_EL, 4, 3)
        sigma = s[:, :, 0].mean()
        # equilibrium: one stress in the whole bar (1e-9 MPa of the 1 MPa peak)
        assert np.abs(s[:, :, 0] - sigma).max() < 1e-9
        eps_s = r.strain.reshape(N_EL, 4, 3)[WEAK, :, 0].mean()
        # compatibility: U = h eps_s + (n - 1) h sigma / E (1e-10 mm)
        U = r.load_factor * U_MAX
        assert abs(U - (H_EL * eps_s + (N_EL - 1) * H_EL * sigma / E_MOD)) < 1e-10
        # and the weak element sits on its law, the others are elastic
        expect = E_MOD * eps_s if eps_s <= eps_p else max(SIG_P - H_SOFT * (eps_s - eps_p), 0)
        assert abs(sigma - expect) < 1e-9
    # the softening branch itself was followed, not jumped over: points with 0 < sigma < peak
    soft = [r for r in path.substeps if 0.05 < r.stress[4 * WEAK, 0] < 0.95 * SIG_P]
    assert len(soft) >= 3
    # final state: the weak element open on its plateau, eps_s = U_MAX / h
    final = path.state
    assert np.abs(final.stress[:, 0]).max() < 1e-9
    assert abs(final.strain[4 * WEAK, 0] - U_MAX / H_EL) < 1e-10


def test_controlled_step_hits_its_target_and_is_exact_for_a_linear_body():
    """One controlled step on the elastic bar: tau grows by dtau, the load factor is the
    closed form lambda = dtau / (U_MAX / (n h)) and Newton needs one solve."""
    mesh, quad, mat, loads = bar()
    mat.peaks[:] = 1e9  # elastic everywhere
    from taichi_gem.macro import initial_state

    state = initial_state(mesh, mat, quad)
    affine = AffineLoads(mesh, quad, loads.scaled, 0.0, 1.0)
    u_rate = np.zeros(mesh.n_dofs)
    u_rate[0::2] = mesh.nodes[:, 0] / (N_EL * H_EL) * U_MAX  # the elastic du/dlambda
    control, rate = local_control(quad, u_rate)
    assert rate == pytest.approx(U_MAX / (N_EL * H_EL), rel=1e-12)
    np.testing.assert_allclose(control.direction, [1.0, 0.0, 0.0], atol=1e-12)
    dtau = 2e-3
    res = solve_step_controlled(mesh, mat, state, affine, control, dtau, quad=quad,
                                rtol=1e-12, utol=1e-12)
    assert res.converged and res.iterations == 1
    assert control(res.u) == pytest.approx(dtau, rel=1e-12)
    assert res.load_factor == pytest.approx(dtau / rate, rel=1e-12)
    np.testing.assert_allclose(strain_norm(gauss_strain(quad, res.u)), dtau, rtol=1e-10)


def test_non_affine_loading_is_refused_in_one_line():
    mesh, quad, mat, loads = bar()
    with pytest.raises(ValueError, match="not affine in the load factor"):
        AffineLoads(mesh, quad, lambda lam: loads.scaled(lam * lam), 0.5, 1.0)


def test_a_follow_budget_too_small_fails_in_one_line():
    mesh, quad, mat, loads = bar()
    with pytest.raises(RuntimeError, match=r"not back past 0\.62\d+ after 5 controlled steps"):
        solve_path(mesh, mat, loads, [1.0], min_step=1e-3, follow=5, rtol=1e-10, atol=1e-5,
                   utol=1e-12)


def test_a_run_resumed_where_path_following_handed_back_ends_the_same():
    """``on_progress`` after the controlled sub-steps gives a resumable point: a run resumed
    there (a copy of the material at that moment, ``start``/``state``/``first_size``) ends
    in the same state, to the bit, as the run that went on."""
    import copy

    mesh, quad, mat, loads = bar()
    kw = dict(min_step=1e-3, follow=200, rtol=1e-10, atol=1e-5, utol=1e-12)
    points = []

    def on_progress(lam, state, size, cuts):
        points.append((lam, state, size, copy.deepcopy(mat)))

    path = solve_path(mesh, mat, loads, [1.0], on_progress=on_progress, **kw)
    subs = path.substeps
    ctl = np.array([r.controlled for r in subs])
    # where each run of controlled sub-steps handed back to displacement control
    back = [subs[i].load_factor for i in range(len(subs) - 1) if ctl[i] and not ctl[i + 1]]
    assert back, ctl
    at = [p for p in points if p[0] == back[0]]
    assert len(at) == 1, ([p[0] for p in points], back)
    lam, state, size, mat2 = at[0]
    again = solve_path(mesh, mat2, loads, [1.0], start=lam, state=state, first_size=size, **kw)
    assert np.array_equal(again.state.u, path.state.u)
    assert np.array_equal(again.state.stress, path.state.stress)


class TwoModuliBar:
    """Two elements in series, linear: eps11 modulus ``moduli[element]``, sigma22 = E eps22,
    sigma12 = E/2 gamma12; records every trial's largest |E_step| and can fail on chosen
    trials (``fail_on``: trial numbers, 1 = the predictor's)."""

    def __init__(self, n_gp, moduli, fail_on=()):
        self.n_gp, self.k = n_gp, np.repeat(np.asarray(moduli, float), 4)
        self.E, self._trial, self.fail_on, self.seen = np.zeros((n_gp, 3)), None, set(fail_on), []

    def trial(self, E_step):
        self.seen.append(float(np.abs(E_step).max()))
        if len(self.seen) in self.fail_on:
            raise MaterialFailure(f"trial {len(self.seen)} fails on purpose")
        E = self.E + E_step
        self._trial = E
        stress = np.column_stack([self.k * E[:, 0], E_MOD * E[:, 1], 0.5 * E_MOD * E[:, 2]])
        tangent = np.zeros((self.n_gp, 3, 3))
        tangent[:, 0, 0], tangent[:, 1, 1], tangent[:, 2, 2] = self.k, E_MOD, 0.5 * E_MOD
        return stress, tangent

    def commit(self):
        self.E, self._trial = self._trial, None

    def revert(self):
        self._trial = None


def two_moduli_step(**newton):
    """A controlled step on the stiff element B (true moduli A 10, B 100 MPa) from a state
    whose committed tangent says A is 100: the predictor strains A by dtau, the answer by
    10 dtau (one stress in series)."""
    from dataclasses import replace as dc_replace

    from taichi_gem.macro import initial_state

    mesh = rectangle(2 * H_EL, 1.0, 2, 1)
    quad = quadrature(mesh)
    mat = TwoModuliBar(mesh.n_gp, [10.0, 100.0], newton.pop("fail_on", ()))
    loads = Loads((Dirichlet("left", 0, 0.0), Dirichlet("bottom", 1, 0.0),
                   Dirichlet("right", 0, 1.0)), ())
    state = initial_state(mesh, mat, quad)
    mat.seen.clear()
    tangent = state.tangent.copy()
    tangent[:4, 0, 0] = 100.0  # the committed tangent is wrong about A
    state = dc_replace(state, tangent=tangent)
    affine = AffineLoads(mesh, quad, loads.scaled, 0.0, 1.0)
    u_rate = np.zeros(mesh.n_dofs)
    u_rate[0::2] = mesh.nodes[:, 0]
    control, _ = local_control(quad, u_rate, gp=4)  # a Gauss point of B, along x
    dtau = 1e-3
    res = solve_step_controlled(mesh, mat, state, affine, control, dtau, quad=quad,
                                rtol=1e-12, utol=1e-12, **newton)
    return res, mat.seen, dtau


def test_controlled_corrections_keep_to_the_strain_trust_region():
    """With max_strain_growth = 2 a controlled step's corrections stay within twice the
    predictor's largest step strain, the radius doubling while the iterates are fine, and
    the step ends at the same answer as without it (A strained 10 dtau, B dtau)."""
    plain, seen_plain, dtau = two_moduli_step()
    capped, seen, _ = two_moduli_step(max_strain_growth=2.0)
    assert plain.converged and capped.converged, (plain.message, capped.message)
    assert seen_plain[0] == pytest.approx(dtau) and seen_plain[1] == pytest.approx(10 * dtau)
    assert seen[:4] == pytest.approx([dtau, 2 * dtau, 4 * dtau, 8 * dtau], rel=1e-9), seen
    for r in (plain, capped):
        np.testing.assert_allclose(r.strain[:4, 0], 10 * dtau, rtol=1e-9)
        np.testing.assert_allclose(r.strain[4:, 0], dtau, rtol=1e-9)
    assert capped.load_factor == pytest.approx(plain.load_factor, rel=1e-9)


def test_a_controlled_correction_that_fails_is_halved_with_backtracks():
    """The first corrected iterate's trial fails: without backtracks the step fails (one
    line, the material's message); with one it halves that correction and goes on to the
    same answer."""
    failed, _, _ = two_moduli_step(fail_on={2})
    assert not failed.converged and "fails on purpose" in failed.message
    assert "halvings" not in failed.message
    ok, seen, dtau = two_moduli_step(fail_on={2}, backtracks=1)
    assert ok.converged, ok.message
    assert seen[2] == pytest.approx(0.5 * (dtau + 10 * dtau), rel=1e-9), seen  # halfway
    np.testing.assert_allclose(ok.strain[:4, 0], 10 * dtau, rtol=1e-9)
    worse, _, _ = two_moduli_step(fail_on={2, 3}, backtracks=1)
    assert not worse.converged and "(1 halvings of the correction)" in worse.message
