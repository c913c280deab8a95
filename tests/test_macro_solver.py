"""taichi_gem.macro.solver: Newton convergence order, total-increment trials, bisection and its floor."""

import numpy as np
import pytest

from taichi_gem.macro import (
    Dirichlet,
    LinearElastic,
    Loads,
    MaterialFailure,
    MaterialPoint,
    Pressure,
    gauss_strain,
    initial_state,
    lame_parameters,
    quadrature,
    rectangle,
    solve_path,
    solve_step,
)

LAM, MU = lame_parameters(100.0, 0.3)


class Cubic:
    """Hyperelastic test material: Sigma = C E + k E^3 (elementwise on Voigt), exact tangent.

    ``tangent_scale != 1`` returns a deliberately wrong (scaled) tangent. Records every
    E_step it is given and counts commit/revert calls.
    """

    def __init__(self, n_gp, k=5.0e4, tangent_scale=1.0):
        self.n_gp, self.k, self.scale = n_gp, k, tangent_scale
        self.C = LinearElastic(1, LAM, MU).C
        self.E = np.zeros((n_gp, 3))
        self._trial = None
        self.steps, self.commits, self.reverts = [], 0, 0

    def trial(self, E_step):
        self.steps.append(np.array(E_step))
        E = self.E + E_step
        self._trial = E
        stress = E @ self.C.T + self.k * E**3
        tangent = np.broadcast_to(self.C, (self.n_gp, 3, 3)).copy()
        tangent[:, [0, 1, 2], [0, 1, 2]] += 3 * self.k * E**2
        return stress, self.scale * tangent

    def commit(self):
        self.commits += 1
        self.E, self._trial = self._trial, None

    def revert(self):
        self.reverts += 1
        self._trial = None


class Fragile(LinearElastic):
    """Linear elastic, but a trial with a strain increment above ``limit`` fails."""

    def __init__(self, n_gp, limit):
        super().__init__(n_gp, LAM, MU)
        self.limit, self.commits, self.reverts = limit, 0, 0

    def trial(self, E_step):
        size = np.abs(E_step).max()
        if size > self.limit:
            raise MaterialFailure(f"increment {size:.3g} > {self.limit:.3g}")
        return super().trial(E_step)

    def commit(self):
        self.commits += 1
        super().commit()

    def revert(self):
        self.reverts += 1
        super().revert()


def sheared_block(nx=4, ny=4):
    """Clamped base, top moved down and sideways: a non-uniform strain field."""
    mesh = rectangle(1.0, 1.0, nx, ny)
    base = [Dirichlet("bottom", 0, 0.0), Dirichlet("bottom", 1, 0.0)]

    def loading(lam):
        return Loads(base + [Dirichlet("top", 0, 0.03 * lam), Dirichlet("top", 1, -0.05 * lam)],
                     [Pressure("right", 0.5 * lam)])

    return mesh, loading


def test_protocol_is_satisfied():
    assert isinstance(LinearElastic(4, LAM, MU), MaterialPoint)
    assert isinstance(Cubic(4), MaterialPoint)


def test_linear_material_converges_in_one_iteration():
    mesh, loading = sheared_block()
    material = LinearElastic(mesh.n_gp, LAM, MU)
    res = solve_step(mesh, material, initial_state(mesh, material), loading(1.0))
    assert res.converged and res.iterations == 1, (res.message, res.iterations)
    rel = res.residual_history[-1] / res.reference
    assert rel < 1e-12, f"relative residual {rel:.3e}"


def test_newton_converges_quadratically_with_exact_tangent():
    mesh, loading = sheared_block()
    material = Cubic(mesh.n_gp)
    res = solve_step(mesh, material, initial_state(mesh, material), loading(1.0), rtol=1e-13)
    assert res.converged, res.message
    e = np.array(res.residual_history) / res.reference
    assert len(e) >= 4, f"too few iterations to see an order: {e}"
    big = e[e > 1e-11]  # above round-off
    order = np.log(big[2:] / big[1:-1]) / np.log(big[1:-1] / big[:-2])
    assert len(order) >= 1 and order[-1] > 1.7, f"convergence order {order}, residuals {e}"
    # the same measure discriminates: a wrong (30 % too stiff) tangent converges linearly
    wrong = Cubic(mesh.n_gp, tangent_scale=1.3)
    r2 = solve_step(mesh, wrong, initial_state(mesh, wrong), loading(1.0), max_iter=8)
    e2 = np.array(r2.residual_history) / r2.reference
    order2 = np.log(e2[2:] / e2[1:-1]) / np.log(e2[1:-1] / e2[:-2])
    assert order2[-1] < 1.3, f"wrong tangent gave order {order2}, residuals {e2}"


class LazyCubic(Cubic):
    """:class:`Cubic` with the optional lazy protocol: ``trial_stress`` then, when the
    solver asks, ``trial_tangent`` of that trial; counts the tangents computed."""

    def __init__(self, n_gp, **kw):
        super().__init__(n_gp, **kw)
        self.tangents = 0

    def trial_stress(self, E_step):
        stress, self._pending = self.trial(E_step)
        return stress

    def trial_tangent(self):
        self.tangents += 1
        return self._pending


def test_a_lazy_material_skips_the_converged_iterates_tangent():
    """With ``trial_stress``/``trial_tangent`` the last iterate's tangent is not computed
    when the residual and the last tangent's correction already pass the tests: one
    tangent fewer per step, the same iterations, and the same answer to the tolerance."""
    mesh, loading = sheared_block()
    eager, lazy = Cubic(mesh.n_gp), LazyCubic(mesh.n_gp)
    kw = dict(rtol=1e-10, utol=1e-10)
    a = solve_step(mesh, eager, initial_state(mesh, eager), loading(1.0), **kw)
    b = solve_step(mesh, lazy, initial_state(mesh, lazy), loading(1.0), **kw)
    assert a.converged and b.converged, (a.message, b.message)
    assert "tangent of the iterate before" in b.message, b.message
    assert b.iterations == a.iterations and lazy.tangents == b.iterations - 1
    scale = np.abs(a.u).max()
    assert np.abs(b.u - a.u).max() <= 1e-9 * scale, np.abs(b.u - a.u).max() / scale
    # the returned state carries the last tangent that was computed (the iterate before)
    assert np.all(np.isfinite(b.state.tangent)) and not np.array_equal(b.state.tangent,
                                                                      a.state.tangent)
    # a residual above the tolerance never converges lazily: a wrong (30 % too stiff)
    # tangent still needs its tangents and its iterations
    wrong = LazyCubic(mesh.n_gp, tangent_scale=1.3)
    c = solve_step(mesh, wrong, initial_state(mesh, wrong), loading(1.0), max_iter=6, **kw)
    assert not c.converged and wrong.tangents == c.iterations


def test_trials_get_the_total_step_increment():
    """Every trial's E_step is B (u_trial - u_committed); the last one is the returned state."""
    mesh, loading = sheared_block()
    material = Cubic(mesh.n_gp)
    state0 = initial_state(mesh, material)
    first = solve_step(mesh, material, state0, loading(0.5))
    material.commit()
    material.steps.clear()
    res = solve_step(mesh, material, first.state, loading(1.0))
    assert res.converged, res.message
    expected = gauss_strain(quadrature(mesh), res.u - first.u)
    err = np.abs(material.steps[-1] - expected).max()
    assert err < 1e-15, f"last trial increment differs from B(u - u_n) by {err:.3e}"
    sizes = [np.abs(s).max() for s in material.steps]
    assert min(sizes) > 0.5 * max(sizes), f"trial increments look accumulated: {sizes}"


def test_path_is_independent_of_steps_for_hyperelastic_material():
    mesh, loading = sheared_block()
    one = solve_path(mesh, Cubic(mesh.n_gp), loading, [1.0], rtol=1e-12)
    three = solve_path(mesh, Cubic(mesh.n_gp), loading, [0.3, 0.6, 1.0], rtol=1e-12)
    err = np.abs(one.state.u - three.state.u).max()
    assert err < 1e-10, f"one step vs three steps: {err:.3e} mm"
    assert [r.load_factor for r in three.results] == [0.3, 0.6, 1.0], three.results


def test_next_size_is_where_the_substeps_had_got_to():
    """PathResult.next_size: the sub-step length the path would try next. A step done
    whole: twice it; sub-steps 0.3, 0.6 then the remainder 0.1 (planned 1.2): 1.2, the
    remainder does not shrink it; quarters after a bisection, each doubled try failing:
    twice a quarter."""
    mesh, loading = sheared_block()
    whole = solve_path(mesh, Cubic(mesh.n_gp), loading, [0.5], rtol=1e-12)
    assert whole.next_size == pytest.approx(1.0), whole.next_size
    grown = solve_path(mesh, Cubic(mesh.n_gp), loading, [1.0], rtol=1e-12, first_size=0.3)
    steps = np.diff([0.0] + [r.load_factor for r in grown.substeps])
    np.testing.assert_allclose(steps, [0.3, 0.6, 0.1], rtol=1e-12)
    assert grown.next_size == pytest.approx(1.2), grown.next_size
    # linear, no state beyond 0.3 of the whole step's strain: 1, 1/2 fail, then quarters,
    # each doubled try (1/2) failing; after the third the plan is 1/2, the last quarter is
    # the rest of the step
    full = np.abs(solve_path(mesh, Fragile(mesh.n_gp, np.inf), loading, [1.0]).state.strain).max()
    cut = solve_path(mesh, Fragile(mesh.n_gp, 0.3 * full), loading, [1.0])
    steps = np.diff([0.0] + [r.load_factor for r in cut.substeps])
    np.testing.assert_allclose(steps, [0.25] * 4, rtol=1e-12)
    assert cut.next_size == pytest.approx(0.5), cut.next_size


class SingularTrial(Cubic):
    """Cubic, but every trial with a non-zero step returns a zero (singular) tangent."""

    def trial(self, E_step):
        stress, tangent = super().trial(E_step)
        return stress, tangent * 0.0 if np.any(E_step != 0) else tangent


def test_singular_trial_tangent_falls_back_to_the_committed_one():
    """A zero trial tangent (a point at its limit) does not stop the step: those
    iterations solve with the committed tangent (modified Newton) and reach the same
    equilibrium as full Newton, to the tolerance."""
    mesh, loading = sheared_block()
    exact = solve_step(mesh, m := Cubic(mesh.n_gp, k=2e3), initial_state(mesh, m), loading(1.0),
                       rtol=1e-10, utol=1e-10)
    mat = SingularTrial(mesh.n_gp, k=2e3)
    res = solve_step(mesh, mat, initial_state(mesh, mat), loading(1.0), rtol=1e-10,
                     utol=1e-10, max_iter=60)
    assert res.converged and "committed tangent" in res.message, res.message
    assert res.iterations > exact.iterations, (res.iterations, exact.iterations)
    err = np.abs(res.u - exact.u).max() / np.abs(exact.u).max()
    assert err < 1e-8, f"modified Newton vs Newton: {err:.2e}"


class Overshooting(Cubic):
    """Cubic, but the first trial after the predictor returns a tangent 0.4 times the true
    one (its correction is 2.5 times too long: a point about to soften), and there is no
    state farther than ``radius`` from ``center`` (a trial there fails; the committed state
    at a zero step is always there)."""

    def __init__(self, n_gp, center, radius, **kw):
        super().__init__(n_gp, **kw)
        self.center, self.radius, self.failures, self.soft = center, radius, 0, 1

    def trial(self, E_step):
        if np.any(E_step != 0) and np.abs(self.E + E_step - self.center).max() > self.radius:
            self.failures += 1
            raise MaterialFailure(f"no state beyond {self.radius:.3g}")
        stress, tangent = super().trial(E_step)
        if np.any(E_step != 0) and self.soft:
            self.soft -= 1
            tangent = 0.4 * tangent
        return stress, tangent


def test_backtracking_halves_an_overshooting_correction_instead_of_failing():
    """A correction that lands where the material has no state is halved (backtracks) and
    the step converges to the exact-tangent answer; with backtracks = 0 the same step
    fails with a material failure; a failing predictor is not backtracked (its length is
    the load step's, which bisection cuts)."""
    mesh, loading = sheared_block()
    kw = dict(rtol=1e-10, utol=1e-10, max_iter=30)
    exact = solve_step(mesh, m := Cubic(mesh.n_gp, k=2e3), initial_state(mesh, m), loading(1.0),
                       **kw)
    pred = solve_step(mesh, m := Cubic(mesh.n_gp, k=2e3), initial_state(mesh, m), loading(1.0),
                      max_iter=1)  # its trial is the predictor's
    radius = 1.2 * np.abs(pred.strain - exact.strain).max()  # the predictor is inside

    def material():
        return Overshooting(mesh.n_gp, exact.strain, radius, k=2e3)

    mat = material()
    res0 = solve_step(mesh, mat, initial_state(mesh, mat), loading(1.0), **kw)
    assert not res0.converged and "material failure" in res0.message, res0.message
    mat = material()
    res = solve_step(mesh, mat, initial_state(mesh, mat), loading(1.0), backtracks=4, **kw)
    assert res.converged and mat.failures >= 1, (res.message, mat.failures)
    err = np.abs(res.u - exact.u).max() / np.abs(exact.u).max()
    assert err < 1e-8, f"backtracked Newton vs Newton: {err:.2e}"
    tight = Overshooting(mesh.n_gp, exact.strain, 0.1 * radius, k=2e3)
    bad = solve_step(mesh, tight, initial_state(mesh, tight), loading(1.0), backtracks=4, **kw)
    assert not bad.converged and tight.failures == 1, (bad.message, tight.failures)


class SoftThenBrittle(Overshooting):
    """Overshooting's softening first correction, but the states end at a strain: a trial
    whose step strain exceeds ``limit`` in any component fails."""

    def __init__(self, n_gp, limit, **kw):
        super().__init__(n_gp, np.zeros(3), np.inf, **kw)
        self.limit = limit

    def trial(self, E_step):
        if np.abs(E_step).max() > self.limit:
            self.failures += 1
            raise MaterialFailure(f"no state beyond {self.limit:.3g}")
        return super().trial(E_step)


def test_a_strain_trust_region_shortens_an_overshooting_correction_before_it_fails():
    """max_strain_growth: the 2.5-times-too-long correction of a softening tangent is
    shortened before its trial, so that no Gauss-point strain exceeds g times the
    predictor's largest. Where the material has no state beyond a strain that the
    overshoot passes, the step then converges with no failed trial (backtracking needs
    one) to the exact answer, and every trial stays within the radius; without it the
    step fails. A radius that excludes the answer (g = 1 here) widens on its iterates and
    converges; where the material has no state at the answer, the first failed trial beyond
    the radius stops the widening and the step ends there, saying so."""
    mesh, loading = sheared_block()
    K_SOFT = -5e3  # a softening cubic: the linear predictor falls short, the soft tangent
    kw = dict(rtol=1e-10, utol=1e-10, max_iter=30)  # overshoots (0.092 against 0.073)
    exact = solve_step(mesh, m := Cubic(mesh.n_gp, k=K_SOFT), initial_state(mesh, m), loading(1.0),
                       **kw)
    pred = solve_step(mesh, m := Cubic(mesh.n_gp, k=K_SOFT), initial_state(mesh, m), loading(1.0),
                      max_iter=1)
    e_peak, p_peak = np.abs(exact.strain).max(), np.abs(pred.strain).max()
    over = pred.strain + 2.5 * (exact.strain - pred.strain)  # where the soft tangent lands
    limit = 0.5 * (e_peak + np.abs(over).max())
    assert e_peak < limit < np.abs(over).max()
    growth = 0.5 * (e_peak + limit) / p_peak  # a radius between the answer and the limit
    free = solve_step(mesh, m := SoftThenBrittle(mesh.n_gp, limit, k=K_SOFT),
                      initial_state(mesh, m), loading(1.0), **kw)
    assert not free.converged and "material failure" in free.message, free.message
    mat = SoftThenBrittle(mesh.n_gp, limit, k=K_SOFT)
    res = solve_step(mesh, mat, initial_state(mesh, mat), loading(1.0),
                     max_strain_growth=growth, **kw)
    assert res.converged and mat.failures == 0, (res.message, mat.failures)
    err = np.abs(res.u - exact.u).max() / np.abs(exact.u).max()
    assert err < 1e-8, f"trust-region Newton vs Newton: {err:.2e}"
    assert max(np.abs(E).max() for E in mat.steps) <= growth * p_peak * (1 + 1e-12)
    # a radius that excludes the answer (g = 1: the predictor already on it) widens while
    # the iterates on it have a state, and reaches the answer
    assert e_peak > 1.05 * p_peak, (e_peak, p_peak)
    for g in (1.0, 1.0 + 1e-9):
        wide = solve_step(mesh, m := Cubic(mesh.n_gp, k=K_SOFT), initial_state(mesh, m),
                          loading(1.0), max_strain_growth=g, **kw)
        assert wide.converged, (g, wide.message)
        err = np.abs(wide.u - exact.u).max() / np.abs(exact.u).max()
        assert err < 1e-8, f"g = {g}: widened trust region vs Newton: {err:.2e}"
    # no state at the answer: a failed trial beyond the radius stops the widening, and the
    # step ends on the radius it has (not after max_iter trials)
    low = 0.5 * (p_peak + e_peak)
    mat = SoftThenBrittle(mesh.n_gp, low, k=K_SOFT)
    stuck = solve_step(mesh, mat, initial_state(mesh, mat), loading(1.0),
                       max_strain_growth=1.0, backtracks=2, **kw)
    assert not stuck.converged and "trust region" in stuck.message, stuck.message
    assert stuck.iterations <= 6 and 1 <= mat.failures <= 2, (stuck.iterations, mat.failures)
    assert np.abs(stuck.strain).max() <= low

    # pinned by rounding: a tiny positive room (scale 1e-6) ends it just the same
    import taichi_gem.macro.newton as ms

    real = ms.trust_scale
    try:
        ms.trust_scale = lambda *a: min(real(*a), 1e-6)
        pinned = solve_step(mesh, m := Cubic(mesh.n_gp, k=K_SOFT), initial_state(mesh, m),
                            loading(1.0), max_strain_growth=growth, **kw)
    finally:
        ms.trust_scale = real
    assert not pinned.converged and "trust region" in pinned.message, pinned.message
    assert pinned.iterations == 1, pinned.iterations


def test_solve_step_reports_failure_without_raising():
    mesh, loading = sheared_block()
    material = Fragile(mesh.n_gp, limit=1e-6)
    res = solve_step(mesh, material, initial_state(mesh, material), loading(1.0))
    assert not res.converged and "material failure" in res.message, res.message
    slow = Cubic(mesh.n_gp)
    res = solve_step(mesh, slow, initial_state(mesh, slow), loading(1.0), max_iter=2)
    assert not res.converged and "no convergence in 2" in res.message, res.message


def test_bisection_recovers_and_commits_only_converged_steps():
    mesh, loading = sheared_block()
    reference = solve_step(mesh, m := LinearElastic(mesh.n_gp, LAM, MU), initial_state(mesh, m),
                           loading(1.0))
    peak = np.abs(reference.strain).max()
    material = Fragile(mesh.n_gp, limit=0.3 * peak)
    state = initial_state(mesh, material)
    material.reverts = 0  # initial_state reverts its zero-strain trial
    seen = []
    path = solve_path(mesh, material, loading, [1.0], state=state,
                      callback=lambda lam, r: seen.append(lam))
    assert path.bisections >= 2, f"bisections {path.bisections}"
    assert material.reverts == path.bisections, (material.reverts, path.bisections)
    assert material.commits == len(path.substeps) == len(seen), (material.commits, seen)
    assert seen[-1] == 1.0 and np.all(np.diff(seen) > 0), seen
    err = np.abs(path.state.u - reference.u).max()
    assert err < 1e-12, f"bisected path vs one step: {err:.3e} mm"
    assert np.allclose(material.stress, reference.stress, atol=1e-12), "committed stress differs"


def test_a_failed_remainder_is_halved_not_tried_again():
    """After a success the sub-step grows past what is left of the load step; when that
    remainder fails, the next try is half the remainder, not the remainder again (the same
    failing computation). Attempts 1 and 3 fail: 1.0 (fail), 0.5, 0.5 (fail), 0.25, 0.25."""
    mesh, loading = sheared_block()
    material = Fragile(mesh.n_gp, limit=np.inf)
    state = initial_state(mesh, material)
    sizes, calls = [], [0]
    trial = material.trial

    def flaky(E_step):
        calls[0] += 1
        sizes.append(float(np.abs(E_step).max()))
        if calls[0] in (1, 3):
            raise MaterialFailure("flaky")
        return trial(E_step)

    material.trial = flaky
    path = solve_path(mesh, material, loading, [1.0], state=state)
    full = sizes[0]
    np.testing.assert_allclose(np.array(sizes) / full, [1.0, 0.5, 0.5, 0.25, 0.25], rtol=1e-12)
    assert path.bisections == 2 and path.results[-1].load_factor == 1.0


def test_on_floor_is_the_last_resort_and_retries_the_same_substep():
    """A material that fails every sub-step until it is told to try harder: on_floor is
    called only once bisection has reached the floor, the failed sub-step is retried at
    the same size (not halved again), and a second floor (nothing more to try) raises."""
    mesh, loading = sheared_block()
    material = Fragile(mesh.n_gp, limit=1e-9)
    calls = []

    def on_floor():
        calls.append(material.reverts)
        if len(calls) > 1:
            return False
        material.limit = np.inf  # "tries harder": now every sub-step converges
        return True

    state = initial_state(mesh, material)
    material.reverts = 0  # initial_state reverts its zero-strain trial
    path = solve_path(mesh, material, loading, [1.0], state=state, min_step=1.0 / 8,
                      on_floor=on_floor)
    assert len(calls) == 1, calls
    # 1 -> 1/2 -> 1/4 -> 1/8 all fail (4 reverts), then the 1/8 sub-step is retried
    assert calls[0] == 4 and path.bisections == 3, (calls, path.bisections)
    steps = np.diff([0.0] + [r.load_factor for r in path.substeps])
    assert np.isclose(steps[0], 1.0 / 8) and np.isclose(steps.sum(), 1.0), steps
    material.limit = 1e-9
    with pytest.raises(RuntimeError, match="below the floor"):
        solve_path(mesh, material, loading, [2.0], state=path.state, start=1.0,
                   min_step=1.0 / 8, on_floor=on_floor)
    assert len(calls) == 2, calls


def test_bisection_floor_gives_one_line_error():
    mesh, loading = sheared_block()
    material = Fragile(mesh.n_gp, limit=1e-9)
    with pytest.raises(RuntimeError, match=r"load step 1 \(0 -> 1\).*below the floor.*residual"):
        solve_path(mesh, material, loading, [1.0], min_step=1e-3)
    try:
        solve_path(mesh, Fragile(mesh.n_gp, limit=1e-9), loading, [1.0])
    except RuntimeError as err:
        assert "\n" not in str(err), str(err)
    assert material.commits == 0, f"a failed path committed {material.commits} times"


class SoftSeries:
    """Two elements in series along x, linear: eps11 moduli ``k`` per element, sigma22 =
    1e5 eps22 (stiff across, so the axial strain is the step's largest), sigma12 = 50
    gamma12; the tangent it returns for the first (soft) element's eps11 is 5x the true
    one (a wrong linearisation, as of a cell whose contacts change status)."""

    def __init__(self, n_gp, k=(1.0, 100.0)):
        self.n_gp, self.k = n_gp, np.repeat(np.asarray(k, float), n_gp // 2)
        self.E, self._trial = np.zeros((n_gp, 3)), None

    def trial(self, E_step):
        E = self.E + E_step
        self._trial = E
        stress = np.column_stack([self.k * E[:, 0], 1e5 * E[:, 1], 50.0 * E[:, 2]])
        tangent = np.zeros((self.n_gp, 3, 3))
        tangent[:, 0, 0] = np.where(np.arange(self.n_gp) < self.n_gp // 2, 5.0, 1.0) * self.k
        tangent[:, 1, 1], tangent[:, 2, 2] = 1e5, 50.0
        return stress, tangent

    def commit(self):
        self.E, self._trial = self._trial, None

    def revert(self):
        self._trial = None


def test_strain_tol_catches_a_soft_point_that_the_residual_test_misses():
    """A soft element in series, its tangent wrong by 5x, beside a large lateral traction
    that sets the reference force: rtol 1e-3 accepts the predictor, its strain 3.8 % off
    the exact answer (its residual is a soft element's force, 1e-6 of the reference);
    ``strain_tol = 1e-4`` goes on until the strain error is ~1e-4 of the step's largest
    strain (exact: eps_A = U k_B / (k_A + k_B), k_A = 1, k_B = 100, h = 1: one stress in
    series)."""
    from taichi_gem.macro import Traction

    mesh = rectangle(2.0, 1.0, 2, 1)
    quad = quadrature(mesh)
    U = 1e-3
    loads = Loads([Dirichlet("left", 0, 0.0), Dirichlet("bottom", 1, 0.0),
                   Dirichlet("right", 0, U)], [Traction("top", np.array([0.0, -10.0]))])
    eps_a = U * 100.0 / 101.0
    errs, its = {}, {}
    for tol in (0.0, 1e-4):
        mat = SoftSeries(mesh.n_gp)
        state = initial_state(mesh, mat, quad)
        res = solve_step(mesh, mat, state, loads, quad=quad, rtol=1e-3, utol=1.0,
                         max_iter=80, strain_tol=tol)
        assert res.converged, res.message
        errs[tol] = abs(res.strain[:4, 0].mean() - eps_a) / eps_a
        its[tol] = res.iterations
    assert errs[0.0] > 0.03 and its[0.0] == 1, (errs, its)  # the predictor, far off
    assert errs[1e-4] < 1e-3 and its[1e-4] > 1, (errs, its)
