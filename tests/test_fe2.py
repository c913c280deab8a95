"""The FE2 coupling (taichi_gem.coupling.fe2): closed form, single-cell oracle, Newton rate,
bisection, initial stress and bitwise restart (DESIGN.md sections 1, 5; paper 3.3)."""

import dataclasses
import math

import numpy as np
import pytest

from cells import jammed_hex
from conftest import tol
from taichi_gem.macro import (
    Dirichlet,
    LinearElastic,
    Loads,
    Pressure,
    Traction,
    rectangle,
    solve_path,
)
from taichi_gem.packing.disks import hexagonal_packing
from taichi_gem.cell.params import ContactParams, SolverSettings

pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
FRICTION = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)


def cells(packing, n_gp, params=FRICTION,
          settings=SolverSettings(tol_eq=1e-10, tangent_rtol=1e-10), **kw):
    from taichi_gem.coupling.fe2 import make_cells

    return make_cells(packing, n_gp, params, settings, **kw)


def relative(a, b):
    return float(np.abs(np.asarray(a) - b).max() / np.abs(b).max())


# ------------------------------------------------------------------ closed form
@pytest.fixture(scope="module")
def hexagonal_block(ti_runtime):
    """A clamped 2x1 block of bonded hexagonal cells under an end traction of 1e-4 and
    1e-3 MPa, and LinearElastic with their closed-form tangent: (u per unit traction by
    traction, max strain by traction, the linear u per unit traction)."""
    from taichi_gem.coupling.fe2 import run_path

    kn, kt = 50.0, 35.0
    lam, mu = math.sqrt(3) / 4 * (kn - kt), math.sqrt(3) / 4 * (kn + kt)
    mesh = rectangle(2.0, 1.0, 2, 1)

    def loading(t):
        return lambda f: Loads([Dirichlet("left", 0, 0.0), Dirichlet("left", 1, 0.0)],
                               [Traction("right", f * t * np.array([1.0, 0.5]))])

    fem = solve_path(mesh, LinearElastic(mesh.n_gp, lam, mu), loading(1.0), [1.0],
                     rtol=1e-13, utol=1e-13).state.u  # response per unit traction (mm/MPa)
    u, strain = {}, {}
    for t in (1e-4, 1e-3):  # MPa
        mat = cells(hexagonal_packing(4, 4, 0.5), mesh.n_gp,
                    ContactParams(kn=kn, kt=kt, phi_deg=25.0, cn=1.0, ct=1.0),
                    SolverSettings(tol_eq=1e-11), bonds="initial")
        state, recs = run_path(mesh, mat, loading(t), [0.0, 1.0], rtol=1e-12, utol=1e-12)
        u[t], strain[t] = state.u / t, np.abs(state.strain).max()
    return u, strain, fem


def test_bonded_hexagonal_fe2_equals_linear_fem(hexagonal_block):
    """Bonded hexagonal cells have the closed-form tangent lambda = sqrt3/4 (kn - kt),
    mu = sqrt3/4 (kn + kt): a clamped 2x1 block under an end traction (non-uniform strain)
    must match LinearElastic node by node, up to the cells' geometric nonlinearity, which
    is O(strain): removing it by Richardson extrapolation leaves the solver tolerance."""
    u, strain, fem = hexagonal_block
    err = {t: relative(u[t], fem) for t in u}
    assert err[1e-4] < tol(1e-6, 1e-4), (
        f"FE2 vs linear FEM at traction 1e-4 MPa (max strain {strain[1e-4]:.2e}): "
        f"rel. difference {err[1e-4]:.3e}")
    linear = (1e-3 * u[1e-4] - 1e-4 * u[1e-3]) / (1e-3 - 1e-4)  # Richardson, t -> 0
    rich = relative(linear, fem)
    assert rich < tol(1e-9, 1e-4), f"extrapolated FE2 vs FEM: rel. difference {rich:.3e}"


@pytest.mark.float64_only(
    "the geometric term (1.9e-7 of u at 1e-4 MPa) is a correction below the macro "
    "Newton's float32 displacement floor (100 eps L, fe2.displacement_floor), so float32 "
    "stops at the first, linear solve: u / t is the same at every traction (2.6e-8 off "
    "the linear FEM at 1e-4 to 1e-1 MPa, measured)")
def test_the_bonded_hexagonal_fe2_departs_by_the_o_strain_geometric_term(hexagonal_block):
    """The difference FE2 - linear FEM of the block above is the cells' geometric
    nonlinearity: ten times the traction, ten times the difference."""
    u, strain, fem = hexagonal_block
    err = {t: relative(u[t], fem) for t in u}
    assert err[1e-3] / err[1e-4] == pytest.approx(10.0, rel=0.05), (
        f"difference should be the O(strain) geometric term: {err[1e-3]:.3e} at 1e-3 MPa vs "
        f"{err[1e-4]:.3e} at 1e-4 MPa")


# ------------------------------------------------------------------ single-cell oracle
def test_homogeneous_patch_gives_run_rve_at_every_gauss_point(ti_runtime):
    """A distorted 2x2 patch under the linear displacement u = E x on its boundary, the
    same disordered jammed cell at all 16 Gauss points: every Gauss point must follow the
    stress path of one run_rve along the same strain path."""
    from taichi_gem.coupling.fe2 import run_path
    from taichi_gem.cell.rve import run_rve

    base = rectangle(2.0, 2.0, 2, 2)
    nodes = np.array(base.nodes)
    nodes[4] += [0.23, -0.17]  # the interior node
    mesh = dataclasses.replace(base, nodes=nodes)
    packing = jammed_hex(4, 4, seed=3)
    D = np.array([-1.0, 0.4, 0.3])  # E11, E22, E12 (tensor components)
    xi, steps = 2e-3, 3
    Et = xi * np.array([[D[0], D[2]], [D[2], D[1]]])
    edge = np.unique(np.concatenate([mesh.node_sets[k] for k in ("left", "right", "top",
                                                                  "bottom")]))
    ub = mesh.nodes[edge] @ Et.T

    def loading(f):
        return Loads([Dirichlet(edge, 0, f * ub[:, 0]), Dirichlet(edge, 1, f * ub[:, 1])])

    mat = cells(packing, mesh.n_gp, settings=SolverSettings())
    seen = []
    run_path(mesh, mat, loading, np.linspace(0.0, 1.0, steps + 1), rtol=1e-9, utol=1e-9,
             on_step=lambda rec, res, st: seen.append((st.strain.copy(), st.stress.copy())))
    ref = run_rve(packing, FRICTION, tuple(D), xi, steps, SolverSettings())
    for k, (E, S) in enumerate(seen):
        Eref = k / steps * xi * np.array([D[0], D[1], 2 * D[2]])
        assert np.abs(E - Eref).max() < 1e-12, f"step {k}: strain {E[0]} vs {Eref}"
        err = relative(S, np.broadcast_to(ref.rows[k, 4:7], S.shape))
        assert err < tol(1e-6, 1e-3), (
            f"step {k}: Gauss-point stress vs run_rve {ref.rows[k, 4:7]}: rel. error {err:.3e} "
            f"(worst point {S[np.abs(S - ref.rows[k, 4:7]).max(1).argmax()]})")
    moved = np.abs(ref.rows[-1, 4:7] - ref.rows[0, 4:7]).max()
    assert moved > 1e-2, f"the path must change the stress: {ref.rows[[0, -1], 4:7]}"


# ------------------------------------------------------------------ Newton and bisection
def biaxial(mat, d):
    """1x2 block: base fixed, top displaced (f d, -f d), confining pressure = cells' Sigma0."""
    p0 = -float(mat.stress0[:, :2].mean())
    return lambda f: Loads(
        [Dirichlet("bottom", 0, 0.0), Dirichlet("bottom", 1, 0.0),
         Dirichlet("top", 0, f * d), Dirichlet("top", 1, -f * d)],
        [Pressure("left", p0), Pressure("right", p0)])


class FrozenTangent:
    """The cells' stress with a fixed tangent (the initial-stiffness method)."""

    def __init__(self, material, C):
        self.m, self.n_gp, self.C = material, material.n_gp, C

    def trial(self, E):
        return self.m.trial(E)[0], self.C

    def commit(self):
        self.m.commit()

    def revert(self):
        self.m.revert()


@pytest.mark.float64_only(
    "the rate shows only on residuals above the cells' noise floor: in float32 that floor "
    "(100 eps kn L, fe2.force_floor, 4e-4 of the reference force here) is above the square "
    "of the first residual (6.7e-4 -> 4.5e-7), so no iterate shows it, and the "
    "initial-stiffness comparison, which has no cells' floor, cannot reach rtol 1e-10")
def test_newton_with_the_consistent_tangent_converges_quadratically(ti_runtime):
    """Step 1 (1.5 % compression and shear, every contact sticks): quadratic, e_k+1 < 0.1 e_k^2.
    Step 2 (contacts slide): still 3 iterations, while the same step with the initial
    tangent (initial-stiffness method) converges only linearly."""
    from taichi_gem.coupling.fe2 import advance, equilibrate_initial

    mesh = rectangle(1.0, 2.0, 1, 2)
    mat = cells(jammed_hex(4, 4, seed=3), mesh.n_gp)
    loading = biaxial(mat, 3e-2)
    newton = dict(rtol=1e-10, utol=1e-10, max_iter=30)
    state, _, _ = equilibrate_initial(mesh, mat, loading, **newton)
    C0 = state.tangent.copy()

    def step(point, state, lam, target):
        subs = []
        pr = advance(mesh, point, loading, state, lam, target,
                     on_substep=lambda f, r: subs.append(r), **newton)
        assert pr.bisections == 0, f"step to {target}: {pr.bisections} bisections"
        r = subs[0]
        e = np.array(r.residual_history) / r.reference
        return pr.state, r.iterations, e, mat.batch.contact_counts()[:, 1].copy()

    state1, it1, e1, slide1 = step(mat, state, 0.0, 1.0)
    saved = {k: np.array(v, copy=True) for k, v in mat.state_dict().items()}
    _, it2, e2, slide2 = step(mat, state1, 1.0, 2.0)
    mat.load_state(saved)  # the same step 2 again, with the initial tangent
    _, itf, ef, _ = step(FrozenTangent(mat, C0), state1, 1.0, 2.0)

    assert slide1.max() == 0, f"step 1 should not slide: sliding contacts per cell {slide1}"
    big = e1[:-1] > 1e-8  # above the cells' noise floor
    ratios = e1[1:][big] / e1[:-1][big] ** 2
    assert it1 <= 3 and ratios.size and np.all(ratios < 0.1), (
        f"step 1 not quadratic: {it1} iterations, relative residuals {e1}, "
        f"e_k+1 / e_k^2 = {ratios}")
    assert slide2.max() > 0, f"step 2 should slide somewhere: {slide2}"
    assert it2 <= 3, f"step 2: {it2} iterations, relative residuals {e2}"
    assert itf >= it2 + 2 and ef[1] / ef[0] > 1e-2, (
        f"the initial-stiffness method should be linear and slower: {itf} iterations {ef} vs "
        f"consistent {it2} iterations {e2}")


def test_bisection_recovers_an_oversized_step_and_has_a_floor(ti_runtime):
    """A 5 % strain step is more than cells allowed 27 iterations and no relaxation can
    do (its halves need fewer; the default solver takes the whole step): the step is cut
    and recovers; the failure names the Gauss points. A step that cannot
    be cut (floor = the step) stops with a one-line error and leaves the committed state
    untouched."""
    from taichi_gem.coupling.fe2 import CoupledError, advance, equilibrate_initial

    mesh = rectangle(1.0, 2.0, 1, 2)
    mat = cells(jammed_hex(4, 4, seed=3), mesh.n_gp,
                settings=SolverSettings(max_newton=27, max_relax=0, max_restarts=0,
                                        tol_stall=1e-8))
    loading = biaxial(mat, 0.1)
    state, _, _ = equilibrate_initial(mesh, mat, loading)
    committed, cell_stress = mat.committed_stress.copy(), mat.batch.stress_voigt()
    # Newton limited to 1 iteration, no bisection; float32: the macro floor 100 eps kn L
    # (1.2e-3 N here) admits the one iteration of steps up to 0.1
    with pytest.raises(CoupledError) as err:
        advance(mesh, mat, loading, state, 0.0, tol(1e-2, 0.3), max_bisections=0, max_iter=1,
                step=1)
    msg = str(err.value)
    assert "load step 1" in msg and "floor" in msg and "\n" not in msg, msg
    assert np.array_equal(mat.committed_stress, committed), "a failed step must be reverted"
    assert np.array_equal(mat.batch.stress_voigt(), cell_stress), "cells must be reverted"

    pr = advance(mesh, mat, loading, state, 0.0, 1.0, max_bisections=6)
    subs = [r.load_factor for r in pr.substeps]
    assert pr.bisections >= 1 and len(subs) >= 2 and subs[-1] == 1.0, (
        f"bisections {pr.bisections}, sub-steps at {subs}")
    why = mat.stats.last_failure
    assert "did not reach equilibrium" in why and "gp " in why and "element" in why, why
    last = pr.results[-1]
    assert last.converged and last.residual <= 1e-6 * last.reference, last.message
    top = pr.state.u[2 * mesh.node_sets["top"] + 1]
    assert np.allclose(top, -0.1), f"top at {top} mm"


# ------------------------------------------------------------------ initial stress
def test_prestressed_cells_start_in_equilibrium(ti_runtime):
    """Jammed cells give Sigma0 ~ -1.06 I at E = 0; with the matching boundary tractions
    the specimen is in equilibrium at step 0 (u = 0, Sigma = Sigma0, no reactions); with
    the confining pressure the reactions carry Sigma0; without it the run refuses."""
    from taichi_gem.coupling.fe2 import StressTraction, equilibrate_initial

    mesh = rectangle(1.0, 2.0, 1, 2)
    mat = cells(jammed_hex(4, 4, seed=3), mesh.n_gp)
    s0 = mat.stress0
    assert np.all(s0[:, :2] < -0.5) and np.abs(s0 - s0[0]).max() == 0, f"Sigma0 {s0[0]}"
    edges = ("left", "right", "bottom", "top")
    pin = [Dirichlet(np.array([0]), 0, 0.0), Dirichlet(np.array([0, 1]), 1, 0.0)]
    loads = Loads(pin, [StressTraction(e, s0[0]) for e in edges])
    state, res, rel = equilibrate_initial(mesh, mat, lambda f: loads)
    assert rel < 1e-12 and res.iterations == 0, f"imbalance {rel:.3e}, {res.message}"
    assert np.abs(state.u).max() == 0 and np.array_equal(state.stress, s0)
    assert np.abs(res.reactions).max() < 1e-12 * np.abs(res.f_ext).max(), res.reactions

    p = -float(s0[0, 0])
    conf = Loads([Dirichlet("bottom", 1, 0.0), Dirichlet("top", 1, 0.0),
                  Dirichlet(np.array([0]), 0, 0.0)], [Pressure("left", p), Pressure("right", p)])
    mat2 = cells(jammed_hex(4, 4, seed=3), mesh.n_gp)
    state, res, rel = equilibrate_initial(mesh, mat2, lambda f: conf, rtol=1e-10, utol=1e-10)
    assert res.converged and rel < 1e-4, f"imbalance {rel:.3e}: {res.message}"
    assert np.abs(state.u).max() < 1e-6, f"step 0 moved the specimen by {np.abs(state.u).max()}"
    Ry = res.reactions[2 * mesh.node_sets["bottom"] + 1].sum()
    assert Ry == pytest.approx(-s0[0, 1] * 1.0, rel=1e-4), f"bottom reaction {Ry} N"

    bare = Loads([Dirichlet("bottom", 1, 0.0), Dirichlet("top", 1, 0.0),
                  Dirichlet(np.array([0]), 0, 0.0)])
    with pytest.raises(ValueError, match="not in equilibrium.*confining pressure"):
        equilibrate_initial(mesh, mat2, lambda f: bare)


# ------------------------------------------------------------------ restart
def test_checkpoint_and_resume_equal_the_uninterrupted_run(ti_runtime, tmp_path):
    """Checkpoint to disk after step 2 of a run with unloading, rebuild everything from
    scratch, load, continue: displacements, stresses, tangents and every disk are bitwise
    those of the uninterrupted run."""
    from taichi_gem.io.checkpoint import load_checkpoint, save_checkpoint
    from taichi_gem.coupling.fe2 import run_path

    mesh = rectangle(1.0, 2.0, 1, 2)
    factors = [0.0, 1.0, 2.0, 0.5, 0.0]
    prm = ContactParams(phi_deg=10.0)
    newton = dict(rtol=1e-9, utol=1e-9)

    def fresh():
        return cells(jammed_hex(4, 4, seed=5), mesh.n_gp, prm, SolverSettings())

    def save(rec, res, st):
        if rec.step == 2:
            save_checkpoint(tmp_path / "ck.npz", step=2, load_factor=rec.load_factor, state=st,
                            cells=ref.state_dict())

    ref = fresh()
    end, recs = run_path(mesh, ref, biaxial(ref, 1e-2), factors, on_step=save, **newton)
    ck = load_checkpoint(tmp_path / "ck.npz")
    b = fresh()
    b.load_state(ck.cells)
    out, _ = run_path(mesh, b, biaxial(b, 1e-2), factors, state=ck.state,
                      first_step=ck.step + 1, **newton)
    for name in ("u", "strain", "stress", "tangent"):
        x, y = getattr(out, name), getattr(end, name)
        assert np.array_equal(x, y), f"resumed {name} differs by {np.abs(x - y).max():.3e}"
    assert np.array_equal(b.batch.positions(), ref.batch.positions()), "disk positions differ"
    assert np.abs(end.stress - ref.stress0).max() > 1e-4, "the path must leave a trace"


# ------------------------------------------------------------------ precision floors
def test_macro_floors_follow_the_cells_precision():
    """The macro Newton's absolute floors come from the cells' arithmetic: force
    100 eps kn L (as rtol * atol) and displacement 100 eps L, never below macro's own
    1e-12 L; in float64 the displacement floor is exactly macro's default, in float32 it
    is 1.2e-5 L (a step near u = 0 could not meet the relative test there); explicit
    values win; a material without cells gets none."""
    from types import SimpleNamespace

    from taichi_gem.coupling.fe2 import displacement_floor, force_floor, with_force_floor

    mesh = rectangle(50.0, 100.0, 1, 2)
    L = 100.0
    for npf, want in ((np.float64, 1e-12 * L), (np.float32, 100 * np.finfo(np.float32).eps * L)):
        cells = SimpleNamespace(batch=SimpleNamespace(npf=npf, kn_np=np.array([50.0, 20.0])))
        assert displacement_floor(mesh, cells) == pytest.approx(want, rel=1e-12)
        newton = with_force_floor(mesh, cells, {"rtol": 1e-6})
        assert newton["uatol"] == pytest.approx(want, rel=1e-12)
        assert newton["rtol"] * newton["atol"] == pytest.approx(
            100 * np.finfo(npf).eps * 50.0 * L, rel=1e-12)
        assert force_floor(mesh, cells) == pytest.approx(100 * np.finfo(npf).eps * 50.0 * L)
        given = with_force_floor(mesh, cells, {"rtol": 1e-6, "uatol": 1e-3, "atol": 2.0})
        assert given["uatol"] == 1e-3 and given["atol"] == 2.0
    plain = with_force_floor(mesh, LinearElastic(mesh.n_gp, 1.0, 1.0), {"rtol": 1e-6})
    assert "uatol" not in plain and "atol" not in plain


def test_a_failed_cell_tangent_falls_back_to_its_committed_one(ti_runtime, monkeypatch):
    """A cell whose condensation solve fails (here: made to return NaN) gets its
    committed tangent for that trial, the other cells their fresh one; the stress is
    untouched; before any commit there is nothing to fall back on and the trial fails."""
    from taichi_gem.coupling import fe2
    from taichi_gem.macro import MaterialFailure

    mat = cells(jammed_hex(4, 4, seed=3), 2)
    E = np.array([[-1e-4, -2e-4, 5e-5], [-2e-4, -1e-4, 0.0]])
    fresh = fe2.consistent_tangent

    def broken(b, *args):
        t = fresh(b, *args)
        t[1] = np.nan
        return t

    monkeypatch.setattr(fe2, "consistent_tangent", broken)
    with pytest.raises(MaterialFailure, match="non-finite"):
        mat.trial(E)  # nothing committed yet
    mat.revert()
    monkeypatch.setattr(fe2, "consistent_tangent", fresh)
    _, t1 = mat.trial(E)
    mat.commit()
    assert np.array_equal(mat.committed_tangent, t1)
    _, t_ok = mat.trial(2 * E)
    mat.revert()
    monkeypatch.setattr(fe2, "consistent_tangent", broken)
    s2, t2 = mat.trial(2 * E)
    # cell 0's fresh tangent: the re-solve starts from the predictor of the first solve at
    # 2 E, so it is the same tangent to the solves' tolerance, not to the bit
    assert np.array_equal(t2[1], t1[1]), (t2, t1)
    assert np.allclose(t2[0], t_ok[0], rtol=0, atol=1e-5 * np.abs(t_ok[0]).max()), (t2, t_ok)
    assert mat.stats.tangent_fallbacks == 1 and np.all(np.isfinite(s2))


def test_a_failure_message_names_the_failed_cells_not_the_abandoned_ones():
    """Cells abandoned unsolved (ERR_ABANDONED, a trial past its allowance) are counted
    apart: the message names the cells that failed on their own."""
    from types import SimpleNamespace

    from taichi_gem.coupling.fe2 import CellMaterial
    from taichi_gem.runtime.errors import ERR_ABANDONED, ERR_NOT_CONVERGED, ERR_STALLED

    rep = SimpleNamespace(converged=np.array([True, False, False, False]),
                          residual=np.array([1e-9, 2e-9, 0.5, 3e-9]),
                          iterations=np.array([10, 20, 300, 30]),
                          error=np.array([0, ERR_NOT_CONVERGED | ERR_ABANDONED,
                                          ERR_NOT_CONVERGED | ERR_STALLED,
                                          ERR_NOT_CONVERGED | ERR_ABANDONED]))
    msg = CellMaterial._failure_message(SimpleNamespace(n_gp=4), rep, np.full((4, 3), 1e-3))
    assert msg.startswith("cells at 1 of 4 Gauss points did not reach equilibrium"), msg
    assert "gp 2" in msg and "gp 1 " not in msg and "(2 more abandoned unsolved)" in msg, msg
