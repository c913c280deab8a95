"""The cell solver's start and stall levers (docs/decisions/cell-newton-stragglers.md):
the linearised predictor du += X (dE - dE_trial) from the tangent's condensation solves,
the tangent's warm start from the last X, the checkpointed X, and the early relaxation of a
cell that cycles between contact states."""

import numpy as np
import pytest

from conftest import F64, force_tol, tol
from taichi_gem.cell.params import ContactParams
from taichi_gem.cell import contacts
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent

pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
STEP = np.array([[1.5e-4, 0.0], [0.0, -5e-4]])  # a biaxial-like compression step
PARAMS = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)


def cell(n=1):
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.disks import read_packing

    return CellBatch([read_packing("taichi_gem/data/rve200.csv")] * n, PARAMS)


def loaded(steps=2, tangent=True):
    """A 200-disk cell after ``steps`` committed compression steps, with its tangent (the
    predictor's X) unless ``tangent`` is False."""
    b = cell()
    for _ in range(steps):
        assert cell_solver.solve_step(b, STEP).all_converged
        if tangent:
            consistent_tangent(b)
        b.commit()
    return b


def test_the_predicted_start_saves_newton_iterations_and_reaches_the_same_state(
        ti_runtime, monkeypatch):
    from taichi_gem.cell import solver
    from taichi_gem.cell import tangent as cell_tangent

    b = loaded()
    state = b.state_dict()
    rep = cell_solver.solve_step(b, 0.2 * STEP)
    assert rep.all_converged and rep.predicted[0]
    with_pred, s_pred = int(rep.iterations[0]), b.stress_voigt()
    b.revert()
    b.load_state(state)
    monkeypatch.setattr(solver, "predictor_of", lambda *a: None)
    rep = cell_solver.solve_step(b, 0.2 * STEP)
    assert rep.all_converged
    without, s_plain = int(rep.iterations[0]), b.stress_voigt()
    assert with_pred <= 0.6 * without, (with_pred, without)
    # two equilibria of the same step map to tol_eq: the same stress to ~1e-7 (float32: to
    # its equilibrium floor)
    con = b.contacts(0)
    same = force_tol(1e-6, PARAMS.kn, b.r_np.max(), np.hypot(con["N"], con["T"]).mean())
    assert np.abs(s_pred - s_plain).max() <= same * np.abs(s_plain).max(), (s_pred, s_plain)


def test_the_predicted_start_residual_is_a_small_part_of_the_affine_one(ti_runtime,
                                                                         monkeypatch):
    """From an equilibrium with its tangent, the start du = X dE leaves a residual of a few
    per cent of the affine start's (X is the derivative at the last trial state, solved
    to tangent_rtol: first order in dE with a small constant), at every step size."""
    from taichi_gem.cell import solver
    from taichi_gem.cell import tangent as cell_tangent

    b = loaded()
    state = b.state_dict()
    start = {}
    # float32: at 1e-6 both starts are at its equilibrium floor (ratios 6e-4 and 7e-4)
    sizes = (1e-4, 1e-6) if F64 else (1e-4,)
    for pred in (True, False):
        if not pred:
            monkeypatch.setattr(solver, "predictor_of", lambda *a: None)
        for h in sizes:
            b.load_state(state)
            cell_solver.solve_step(b, h / 5e-4 * STEP)
            start[pred, h] = b.last_history[0][0][0]  # residual ratio at the start
            b.revert()
    for h in sizes:
        assert start[True, h] <= 0.05 * start[False, h], start


def test_the_warm_tangent_equals_the_cold_one(ti_runtime, monkeypatch):
    """The condensation solves started from the last tangent's solution give the tangent
    the cold ones give, to the solves' tolerance (tangent_rtol 1e-6: C to ~2e-7)."""
    from taichi_gem.cell import solver
    from taichi_gem.cell import tangent as cell_tangent

    b = loaded()
    cell_solver.solve_step(b, STEP)
    warm = consistent_tangent(b)
    monkeypatch.setattr(cell_tangent, "warm_start", lambda b, op, rhs, w, a: (None, np.ones(b.C)))
    cold = consistent_tangent(b)
    # float32: the solves stop at 1000 eps (cell_tangent.TANGENT_RTOL_EPS), C to ~1e-3
    assert np.abs(warm - cold).max() <= tol(2e-6, 1e-3) * np.abs(cold).max(), (warm, cold)


def test_a_checkpoint_carries_the_predictor(ti_runtime):
    """A batch restored from a state_dict solves the next step to the same bits as the
    batch it was taken from (the predictor's X goes with the committed state)."""
    a = loaded()
    b = cell()
    b.load_state(a.state_dict())
    assert b.sens_ok.all()
    ra, rb = cell_solver.solve_step(a, STEP), cell_solver.solve_step(b, STEP)
    assert np.array_equal(ra.iterations, rb.iterations)
    assert np.array_equal(a.stress_voigt(), b.stress_voigt())
    assert np.array_equal(consistent_tangent(a), consistent_tangent(b))


@pytest.mark.float64_only(
    "the cycling is a float64 path: in float32 the fourth step converges in 37 Newton "
    "iterations without a relaxation (measured): no cycle to end early")
def test_a_cycling_cell_is_relaxed_at_its_second_escape(ti_runtime, monkeypatch):
    """The shipped 200-disk cell's fourth compression step cycles between contact states
    (rejected steps, escapes); relaxed after its second escape it converges in half the
    Newton iterations of the 25-iteration window alone."""
    from taichi_gem.cell import solver
    from taichi_gem.cell import tangent as cell_tangent

    its = {}
    for rule, escapes in (("cycle", solver.CYCLE_ESCAPES), ("window", 10**9)):
        monkeypatch.setattr(solver, "CYCLE_ESCAPES", escapes)
        b = loaded(3, tangent=False)  # no predictor: the affine start
        rep = cell_solver.solve_step(b, STEP)
        assert rep.all_converged and rep.relaxation_steps[0] > 0, (rule, rep)
        its[rule] = int(rep.iterations[0])
    assert its["cycle"] <= 0.6 * its["window"], its


def test_a_bonded_cell_starts_from_its_plain_start(ti_runtime):
    """A cell whose bonds hold is not started from the extrapolated fluctuation (it would
    lead a brittle cell near its strength to its broken branch early)."""
    from cells import jammed_hex

    from taichi_gem.cell.batch import CellBatch

    b = CellBatch([jammed_hex(6, 6, seed=3)] * 2, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0,
                                                                cn=0.1, ct=0.1))
    b.bond_initial_contacts(zero_at_bonding=True)
    assert cell_solver.solve_step(b, 1e-4 * STEP).all_converged
    consistent_tangent(b)
    b.commit()
    assert b.sens_ok.all()
    rep = cell_solver.solve_step(b, 1e-4 * STEP)
    assert rep.all_converged and not rep.predicted.any()


def test_a_predicted_cell_is_the_same_alone_or_in_a_batch(ti_runtime):
    """The predictor and the warm tangent are per cell: the shipped cell after two committed
    steps with tangents, then a third step and its tangent, gives the same bits alone and
    beside two other cells (which take other steps)."""
    from cells import jammed_hex

    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.disks import read_packing

    p = read_packing("taichi_gem/data/rve200.csv")
    out = []
    for packings in ([p], [jammed_hex(6, 6, seed=3), p, jammed_hex(8, 6, seed=8)]):
        b = CellBatch(packings, PARAMS)
        c = len(packings) // 2
        steps = np.array([STEP * (1.0 + 0.5 * k) for k in range(len(packings))])
        steps[c] = STEP
        for _ in range(2):
            assert cell_solver.solve_step(b, steps).all_converged
            consistent_tangent(b)
            b.commit()
        rep = cell_solver.solve_step(b, steps)
        assert rep.all_converged and rep.predicted[c]
        out.append((rep.iterations[c], b.stress_voigt()[c], consistent_tangent(b)[c]))
    (i1, s1, t1), (i3, s3, t3) = out
    assert i1 == i3 and np.array_equal(s1, s3) and np.array_equal(t1, t3), (out,)
