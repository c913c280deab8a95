"""Numerical stability stress tests of the cell solver (issue 6, item 4).

Each case must end converged, or not converged with an error bit set and every number
finite; none may hang (every loop in the solver is bounded) or return NaN. Rattlers, a
cell losing all its contacts, friction 0 and 89 degrees, kt = 0 and kt = kn and one huge
step are in tests/test_cell_solver.py; here: near-singular cells, stiffness ratios of
1e6, steps 100x the usual, float32 on a long path, and a path of 10,000 small steps.
"""

import subprocess
import sys

import numpy as np
import pytest

from cells import jammed_hex
from conftest import eps_tol
from taichi_gem.packing.disks import Packing, hexagonal_packing, read_packing
from taichi_gem.cell.params import ContactParams, SolverSettings
from taichi_gem.cell import contacts
from taichi_gem.cell import solver as cell_solver
from taichi_gem.runtime import errors

pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
U22 = np.array([[0.0, 0.0], [0.0, 1.0]])
U12 = np.array([[0.0, 0.5], [0.5, 0.0]])
MIXED = np.array([[1.0, 0.5], [0.5, -0.5]])  # extension, compression and shear at once
# the tests whose scenario needs FIRE with the old mass to stall
OLD_MASS = pytest.mark.float64_only(
    "the scenario needs FIRE with the old mass (relax_mass_floor = 0) to stall: in float32 "
    "that mass of a disk with one contact is regularised only by reg = 1e-9 kn, below eps, "
    "its inverse overflows and FIRE goes non-finite (the cell is flagged ERR_NONFINITE); "
    "with a mass floor of 1e-5 to 1e-3 kn the float32 cells converge without the restarts "
    "or sub-steps under test (measured)")


def _batch(packings, params=ContactParams(), settings=SolverSettings(tol_eq=1e-8), **kw):
    from taichi_gem.cell.batch import CellBatch

    return CellBatch(packings, params, settings, **kw)


def _rve200():
    from taichi_gem.packing.generate import default_packing_path

    return read_packing(default_packing_path())


def _converged_or_flagged(b, rep, what):
    assert np.all(np.isfinite(b.stress())), f"{what}: NaN stress"
    assert np.all(np.isfinite(rep.residual)), f"{what}: NaN residual"
    from taichi_gem.runtime.errors import ERR_NONFINITE, ERR_NOT_CONVERGED

    bad = ~np.asarray(rep.converged, dtype=bool)
    err = np.asarray(rep.error)[bad]
    assert np.all(err & ERR_NOT_CONVERGED), f"{what}: a failed cell not marked not converged"
    # a failed cell is one that tol_stall does not accept (or one gone non-finite)
    within = np.asarray(rep.residual)[bad] <= b.settings.tol_stall
    assert not np.any(within & ((err & ERR_NONFINITE) == 0)), f"{what}: failed within tol_stall"
    return not bad.any()


def test_a_cell_gone_non_finite_is_never_reported_converged(ti_runtime):
    """A trial whose every disk has a NaN displacement: every residual is NaN, so the
    largest disk residual reads 0 (max ignores NaN), which passed the equilibrium test (the
    swollen cell of the next test did so in float32, its FIRE with the old mass gone
    non-finite). It must be not converged, with ERR_NONFINITE and ERR_NOT_CONVERGED."""
    from taichi_gem.runtime.errors import ERR_NONFINITE, ERR_NOT_CONVERGED

    b = _batch([jammed_hex(4, 4, seed=3)])
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    du = b.du.to_numpy()
    du[:, 0] = np.nan
    b.du.from_numpy(du)
    rep = cell_solver.equilibrate(b)
    assert not rep.converged[0], rep
    assert rep.error[0] & ERR_NONFINITE and rep.error[0] & ERR_NOT_CONVERGED, rep.error


@OLD_MASS
def test_near_singular_cell_collapses_by_restarts_and_reverts_bitwise(ti_runtime):
    """The shipped 200-disk cell (0.2 MPa) swollen by 0.3 %: a fifth of its contacts open
    and the rest are close to a mechanism; it must collapse to a new arrangement at about
    0.07 MPa. One Newton solve and the FIRE fallback with the old mass (relax_mass_floor
    = 0) stall there; the equilibrium restarts (settings.max_restarts, off by default)
    follow the collapse, and so does one relaxation with the mass floor (the default). Asserted: with
    restarts the cell reaches a true equilibrium, at zero strain and under a compressive
    step; without them (max_restarts = 0) it fails cleanly (error bits, finite); revert
    after a restarted solve restores the committed state bit for bit; and the restarted
    cell's result is the same alone and beside another cell."""
    pk = _rve200()
    swollen = Packing(pk.x * 1.003, pk.r, pk.cell * 1.003)
    restarting = SolverSettings(tol_eq=1e-8, max_restarts=10, relax_mass_floor=0.0)
    b = _batch([swollen], settings=restarting)
    before = b.state_dict()
    for dE in (np.zeros((2, 2)), -5e-4 * np.eye(2)):
        rep = cell_solver.solve_step(b, dE)
        assert rep.all_converged and rep.restarts[0] >= 1, rep
        assert np.all(np.isfinite(b.stress()))
        S = b.stress()[0].copy()
        b.revert()
        after = b.state_dict()
        for k, v in before.items():  # rebuilds counts work (lists rebuilt), not state
            if k != "rebuilds":
                assert np.array_equal(np.asarray(v), np.asarray(after[k])), f"revert changed {k}"
    # the last solve again, beside the unswollen cell: the same stress, bit for bit
    pair = _batch([swollen, pk], settings=restarting)
    rep = cell_solver.solve_step(pair, -5e-4 * np.eye(2))
    assert rep.all_converged
    assert np.array_equal(pair.stress()[0], S)
    # without restarts: a clean failure
    b0 = _batch([swollen], settings=SolverSettings(tol_eq=1e-8, max_restarts=0,
                                                   relax_mass_floor=0.0))
    rep = cell_solver.solve_step(b0, np.zeros((2, 2)))
    assert not _converged_or_flagged(b0, rep, "swollen cell without restarts")
    # with FIRE's mass floor (the default) one relaxation finds the collapse, no restart
    b1 = _batch([swollen], settings=SolverSettings(tol_eq=1e-8, max_restarts=0))
    rep = cell_solver.solve_step(b1, np.zeros((2, 2)))
    assert rep.all_converged and rep.relaxation_steps[0] > 0 and rep.residual[0] <= 1e-8, rep


@OLD_MASS
def test_fe2_rescue_switches_restarts_on_for_a_collapsing_cell(ti_runtime):
    """The macro model's last resort at the bisection floor (CellMaterial.escalate, the
    ``on_floor`` of macro.solve_path): the swollen cell above fails as a Gauss point
    (MaterialFailure, restarts off); escalate() grants it the rescue restarts (sub-steps
    off here: a zero step has nothing to cut) and the same trial converges; a second
    escalate() has nothing more to give (False); relax() gives the trials the settings'
    retries back; the batch's settings are never changed; the rescue is counted. The default ladder is sub-steps, then restarts too."""
    from taichi_gem.macro import MaterialFailure
    from taichi_gem.cell.solver import RetryPolicy
    from taichi_gem.coupling.fe2 import CellMaterial

    pk = _rve200()
    swollen = Packing(pk.x * 1.003, pk.r, pk.cell * 1.003)
    own = SolverSettings(tol_eq=1e-8, max_restarts=0, relax_mass_floor=0.0)  # it stalls
    mat = CellMaterial(_batch([swollen], settings=own), prepare=False, rescue_restarts=10,
                       rescue_substeps=1)
    with pytest.raises(MaterialFailure, match="did not reach equilibrium"):
        mat.trial(np.zeros((1, 3)))
    mat.revert()
    assert mat.escalate() and mat.retry_policy.max_restarts == 10
    assert mat.batch.settings is own, "the rescue is a policy of the trials, not a setting"
    assert not mat.escalate(), "a second escalation must report nothing more to try"
    stress, tangent = mat.trial(np.zeros((1, 3)))
    assert mat.last_report.restarts[0] >= 1 and np.all(np.isfinite(tangent))
    assert -0.2 < stress[0, 0] < -0.01, f"collapsed stress {stress[0]} MPa"
    mat.relax()
    assert mat.retry_policy.max_restarts == 0 and mat.stats.rescues == 1
    off = CellMaterial(_batch([swollen], settings=own), prepare=False, rescue_restarts=0,
                       rescue_substeps=1)
    assert not off.escalate(), "rescue_restarts = 0 and rescue_substeps = 1: no rescue"
    # the default ladder: sub-steps first, then restarts as well, then nothing
    two = CellMaterial(mat.batch, prepare=False)
    got = []
    while two.escalate():
        got.append((two.retry_policy.max_substeps, two.retry_policy.max_restarts))
    assert got == [(8, 0), (8, 10)], got
    two.relax()
    assert two.retry_policy == RetryPolicy.of(own) and two.stats.rescues == 2
    # a load step resumed mid-way in the rescue it had reached (cmd_run, checkpoint_minutes)
    two.escalate_to(1)
    assert two.rescue_stage == 1 and two.retry_policy.max_restarts == 10
    assert two.retry_policy.max_substeps == 8
    two.relax()
    assert two.rescue_stage == -1 and two.retry_policy == RetryPolicy.of(own)
    assert two.batch.settings is own


@OLD_MASS
def test_fe2_rescue_lets_a_cell_without_equilibrium_flow_with_its_error_stated(ti_runtime):
    """The last stage of the rescue (``rescue_tol_stall``): the swollen cell above, with
    no restarts to follow its collapse, stalls out of balance; escalate() raises the cells'
    tol_stall to the rescue's and the same trial is accepted, flagged ERR_LOOSE, its
    largest disk residual between the cells' own tol_stall and the rescue's. Only a
    committed trial counts in the stated error (CellStats.flowed_cells, max_flow_residual),
    which a checkpoint carries (state_dict / load_state). With the tolerance at 0 the
    ladder has no such stage; with it, the default ladder ends with it."""
    from taichi_gem.macro import MaterialFailure
    from taichi_gem.coupling.fe2 import CellMaterial
    from taichi_gem.runtime.errors import ERR_LOOSE

    pk = _rve200()
    swollen = Packing(pk.x * 1.003, pk.r, pk.cell * 1.003)
    own = SolverSettings(tol_eq=1e-8, max_restarts=0, relax_mass_floor=0.0)  # it stalls
    mat = CellMaterial(_batch([swollen], settings=own), prepare=False, rescue_restarts=0,
                       rescue_substeps=1, rescue_tol_stall=0.5)
    with pytest.raises(MaterialFailure, match="did not reach equilibrium"):
        mat.trial(np.zeros((1, 3)))
    stalled = float(mat.last_report.residual[0])
    assert own.tol_stall < stalled <= 0.5, f"the stalled residual {stalled:.3g}"
    mat.revert()
    assert mat.escalate() and mat.rescue_stage == 2 and mat.retry_policy.tol_stall == 0.5
    assert mat.retry_policy.max_restarts == 0 and mat.retry_policy.max_substeps == 1
    assert not mat.escalate()
    stress, tangent = mat.trial(np.zeros((1, 3)))
    rep = mat.last_report
    assert rep.converged[0] and rep.error[0] & ERR_LOOSE, rep
    flowed = float(rep.residual[0])
    assert own.tol_stall < flowed <= 0.5 and np.all(np.isfinite(stress)), (flowed, stress)
    mat.revert()  # a trial thrown away states nothing
    assert mat.stats.flowed_cells == 0 and mat.stats.max_flow_residual == 0.0
    mat.trial(np.zeros((1, 3)))
    mat.commit()
    assert mat.stats.flowed_cells == 1, mat.stats
    assert mat.stats.max_flow_residual == float(mat.last_report.residual[0]) > own.tol_stall
    state = mat.state_dict()
    again = CellMaterial(_batch([swollen], settings=own), prepare=False)
    again.load_state(state)
    assert (again.stats.flowed_cells, again.stats.max_flow_residual) == \
        (1, mat.stats.max_flow_residual)
    mat.relax()
    assert mat.batch.settings is own
    ladder = CellMaterial(mat.batch, prepare=False, rescue_tol_stall=0.02)
    got = []
    while ladder.escalate():
        s = ladder.retry_policy
        got.append((s.max_substeps, s.max_restarts, s.tol_stall))
    assert got == [(8, 0, 1e-3), (8, 10, 1e-3), (8, 10, 0.02)], got
    ladder.relax()


def test_substep_strains_compose_to_the_step_exactly():
    """The k sub-step strains of solver.substep_strains, and the uneven parts of a step
    (solver.segment_strain), are symmetric and their cell matrices compose to (I + dE) H0
    to roundoff, for a step of 1 % mixed strain."""
    from taichi_gem.cell.solver import segment_strain, substep_strains

    dE = 1e-2 * MIXED
    for k in (2, 3, 8):
        prod = np.eye(2)
        for d in substep_strains(dE, k):
            assert np.array_equal(d, d.T)
            prod = (np.eye(2) + d) @ prod
        assert np.max(np.abs(prod - np.eye(2) - dE)) <= 4e-16, (k, prod - np.eye(2) - dE)
    batched = substep_strains(np.stack([dE, -dE]), 4)
    assert np.allclose(batched[2][1], substep_strains(-dE, 4)[2], rtol=0, atol=1e-18)
    # the uneven parts of an adaptive path compose as exactly
    ts = [0.0, 0.25, 0.375, 0.5, 0.75, 1.0]
    prod = np.eye(2)
    for t0, t1 in zip(ts[:-1], ts[1:]):
        d = segment_strain(dE, t0, t1)
        assert np.array_equal(d, d.T)
        prod = (np.eye(2) + d) @ prod
    assert np.max(np.abs(prod - np.eye(2) - dE)) <= 4e-16, prod - np.eye(2) - dE


@pytest.mark.float64_only(
    "sub-stepping changes this cell's stress by 6e-6 of it, which float32 does not resolve "
    "between two solves: committing folds du into positions that move by eps L (2e-6 of "
    "the stress between the two paths, measured) and each solve stops at the float32 floor")
def test_a_substepped_cell_is_k_committed_steps_and_reverts_bitwise(ti_runtime):
    """A cell set to 2 sub-steps (batch.cell_path, as solve_step keeps it after a whole-
    step failure) gives the stress of two committed solves along the sub-step strains (to
    1e-13: summation order) and commits to the same positions and cell matrix; revert restores the committed state bitwise;
    the cell beside another (whole-step) cell gives the same bits; the other cell is not
    touched. A jammed 64-disk cell, 2e-3 compression with shear: sub-stepping changes the
    answer (the incremental springs see two steps instead of one) by 6e-6 of the stress,
    far above the roundoff."""
    from taichi_gem.cell.solver import substep_strains

    pk = jammed_hex(8, 8, seed=3)
    dE = -2e-3 * U22 + 2e-3 * U12
    ref = _batch([pk])
    assert cell_solver.solve_step(ref, np.zeros((2, 2))).all_converged
    ref.commit()
    for d in substep_strains(dE, 2):
        assert cell_solver.solve_step(ref, d).all_converged
        ref.commit()
    b = _batch([pk, pk])
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    before = b.state_dict()
    b.cell_path[0] = [0.5, 1.0]
    rep = cell_solver.solve_step(b, np.stack([dE, dE]))
    assert rep.all_converged and list(rep.substeps) == [2, 1], rep.substeps
    scale = np.abs(ref.stress()[0]).max()
    # the same operations up to summation order: 1e-13 of the stress (measured 7e-15)
    assert np.max(np.abs(b.stress()[0] - ref.stress()[0])) <= 1e-13 * scale
    assert np.max(np.abs(b.stress()[0] - b.stress()[1])) > 1e-6 * scale, "sub-steps changed nothing"
    sub, whole = b.stress()[0].copy(), b.stress()[1].copy()
    b.revert()
    assert 0 not in b.cell_path, "revert must end the sub-stepping"
    after = b.state_dict()
    for k, v in before.items():
        assert np.array_equal(np.asarray(v), np.asarray(after[k])), f"revert changed {k}"
    alone = _batch([pk])
    assert cell_solver.solve_step(alone, np.zeros((2, 2))).all_converged
    alone.commit()
    alone.cell_path[0] = [0.5, 1.0]
    assert cell_solver.solve_step(alone, dE).all_converged
    assert np.array_equal(alone.stress()[0], sub), "a sub-stepped cell depends on its batch"
    b.cell_path[0] = [0.5, 1.0]
    assert cell_solver.solve_step(b, np.stack([dE, dE])).all_converged
    assert np.array_equal(b.stress()[0], sub) and np.array_equal(b.stress()[1], whole)
    # a zero step has nothing to cut: the cell is solved whole even at level 2
    rep = cell_solver.solve_step(b, np.stack([np.zeros((2, 2)), dE]))
    assert rep.all_converged and list(rep.substeps) == [1, 1], rep.substeps
    assert b.cell_path[0] == [0.5, 1.0] and cell_solver.solve_step(b, np.stack([dE, dE])).all_converged
    assert np.array_equal(b.stress()[0], sub)
    b.commit()
    n = pk.n
    assert np.max(np.abs(b.positions()[:n] - ref.positions())) <= 1e-12 * pk.cell.max()
    assert np.allclose(b.H0_np[0], ref.H0_np[0], rtol=0, atol=1e-15 * pk.cell.max())


@OLD_MASS
def test_a_cell_that_fails_its_whole_step_gets_through_in_substeps(ti_runtime):
    """The bending example's cell (bend200: bonded stress free, strengths 0.1 MPa x
    U[0.5, 1.5]) under one 1e-3 step of mixed tension: the bonds break in a cascade that
    one Newton solve from the committed state does not follow (it stalls). With 10
    equilibrium restarts the whole step converges but keeps the breaks of its
    overshooting trials (91 bonds on the Intel Xeon with fast_math, 95 on the AMD EPYC
    without); with max_substeps = 4 as well, the restarts wait for the floor: the whole
    step fails, the first half converges, and the cell ends in equilibrium along an
    increasing path ending at 1, with no restart and fewer breaks (Xeon: path 0.5, 0.75,
    1, 38 broken; EPYC: 0.5, 1, 64 -- the second half converged at once, through more of
    the cascade; uniform 4 to 64 sub-steps gave 31-37, docs/decisions/cell-substeps.md). The bending
    cell comes from the shared helper below."""
    dE = 1e-3 * np.array([[1.0, 0.3], [0.3, -0.2]])
    b = _bend200_batch(1, SolverSettings(tol_eq=1e-8))
    committed = b.state_dict()
    out = {}
    for substeps in (1, 4):
        b.load_state(committed)
        b.settings = SolverSettings(tol_eq=1e-8, max_restarts=10, max_substeps=substeps,
                                    relax_mass_floor=0.0)
        rep = cell_solver.solve_step(b, dE)
        assert _converged_or_flagged(b, rep, f"max_substeps {substeps}"), rep
        out[substeps] = (rep, int(b.contact_counts()[0, 2]))
    (rep1, restarted), (rep4, stepped) = out[1], out[4]
    assert rep1.restarts[0] >= 1 and rep1.substeps[0] == 1, rep1
    assert rep4.substeps[0] >= 2 and rep4.restarts[0] == 0, rep4
    path = b.cell_path[0]
    assert len(path) == rep4.substeps[0] and path[0] == 0.5 and path[-1] == 1.0, path
    assert np.all(np.diff(path) > 0), path
    assert rep4.residual[0] <= 1e-8
    assert 0 < stepped < restarted, (stepped, restarted)


@OLD_MASS
def test_a_collapsing_cell_gets_through_at_the_substep_floor(ti_runtime, monkeypatch):
    """gp 170 of the full biaxial run (8 x 16 Q4, 0.2 MPa, the shipped 200-disk cell) in
    step 12 (1.1 to 1.2 % axial strain), as it stood at the start of the macro trial in
    which it failed (tests/data/collapse_gp170.npz: its committed state and neighbour
    lists, its step strain, and the sub-step path an earlier trial of the step kept,
    0.5, 0.75, 0.875, 1). A force chain of the forming shear band buckles: at the floor
    sub-step (1/8 of the step) one relaxation of 500 pseudo-time steps stalls, and the
    whole mesh had to bisect its step; the floor's 4 relaxations of up to 2000 steps get
    it to tol_eq. Sub-steps above the floor keep the fail-fast 1 x 500."""
    from pathlib import Path

    from taichi_gem.cell import solver

    data = np.load(Path(__file__).parent / "data" / "collapse_gp170.npz")
    state = {k[len("state_"):]: data[k] for k in data.files if k.startswith("state_")}
    path = [float(t) for t in data["path"]]
    E = data["E"]
    calls = []
    real = solver.equilibrate

    def spy(batch, mask=None, max_relax=None, relax_steps=None, **kw):
        size = np.abs(batch.dE_np[0]).max() / np.abs(E).max()  # sub-step / step
        calls.append((size, max_relax, relax_steps))
        return real(batch, mask, max_relax, relax_steps, **kw)

    monkeypatch.setattr(solver, "equilibrate", spy)
    out = {}
    for floor in ((1, 500), (4, 2000)):
        b = _batch([_rve200()], ContactParams(50.0, 35.0, 25.0),
                   SolverSettings(max_substeps=8, floor_relax=floor[0], floor_relax_steps=floor[1],
                                  relax_mass_floor=0.0),
                   max_neighbours=int(state["M"]))
        b.load_state(state)
        b.cell_path[0] = list(path)
        calls.clear()
        rep = cell_solver.solve_step(b, E)
        _converged_or_flagged(b, rep, f"floor {floor}")  # finite, and flagged if failed
        out[floor] = rep, list(calls)
    (stalled, _), (rep, seen) = out[(1, 500)], out[(4, 2000)]
    assert not stalled.converged[0] and stalled.error[0] & errors.ERR_STALLED, stalled
    assert rep.converged[0] and rep.residual[0] <= 1e-8 and rep.substeps[0] == 4, rep
    assert rep.error[0] & (errors.ERR_STALLED | errors.ERR_LOOSE) == 0, rep
    assert rep.relaxation_steps[0] > 2 * 500  # the floor's relaxations were needed
    assert b.cell_path[0] == path
    # the kept path skips the whole-step solve; (I + t0 dE)^-1 makes the parts uneven by 1e-3
    assert np.allclose([c[0] for c in seen], [0.5, 0.25, 0.125, 0.125], rtol=2e-3), seen
    assert [tuple(np.ravel(c[1])) + tuple(np.ravel(c[2])) for c in seen] == \
        [(1, 500), (1, 500), (4, 2000), (4, 2000)], seen


def _bend200_batch(copies, settings):
    """``copies`` bend200 cells, bonded stress free (strengths 0.1 MPa x U[0.5, 1.5])."""
    from pathlib import Path

    pk = read_packing(Path(__file__).parents[1] / "taichi_gem" / "data" / "bend200.csv")
    params = ContactParams(kn=100.0, kt=70.0, phi_deg=25.0, cn=0.1, ct=0.1)
    b = _batch([pk] * copies, params, settings, bonds=True)
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    f = np.random.default_rng(1).uniform(0.5, 1.5, b.n * b.M)
    b.bond_initial_contacts(factors=f, zero_at_bonding=True)
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    return b


@OLD_MASS
def test_substeps_in_a_compact_batch_give_the_same_bits(ti_runtime):
    """Five bonded bend200 cells; cell 2 takes the bond-cascade step of the test above
    (fails whole, gets through in sub-steps, with restarts allowed at the finest level), the
    others a fifth of it (whole step). Cell 2 holds a fifth of the disks, so its sub-steps
    run in a compact batch of its own (settings.compact_fraction = 0.25, taichi_gem.cell.compact).
    A small skin (0.05) makes its lists rebuild during the sub-steps (40 rebuilds). Against
    the same sequence in the big batch (compact_fraction = 0) -- the step, a re-solve at
    1.01 times it (a macro Newton iteration: cell 2 goes straight to its sub-steps, from the
    state its restarts kept, lists as rebuilt), a commit -- the same reports, the same
    stress bits, the same state kept for the restarts, the same committed state and crack
    log, bit for bit."""
    from dataclasses import replace

    dE = 1e-3 * np.array([[1.0, 0.3], [0.3, -0.2]])
    steps = np.stack([0.2 * dE] * 5)
    steps[2] = dE
    on = SolverSettings(tol_eq=1e-8, max_restarts=10, max_substeps=4, skin=0.05,
                        relax_mass_floor=0.0)  # the old FIRE mass: cell 2 fails whole
    b = _bend200_batch(5, on)
    committed = b.state_dict()
    out = {}
    for frac in (0.0, 0.25):
        b.load_state(committed)
        b.settings = replace(on, compact_fraction=frac)
        rep = cell_solver.solve_step(b, steps)
        subs = list(rep.substeps)
        assert rep.all_converged and subs[2] >= 2 and subs[:2] + subs[3:] == [1] * 4, subs
        assert rep.rebuilds > 0
        stress = b.stress().copy()
        kept = dict(b._pre_restart[2])  # the committed state its restarts keep, lists as rebuilt
        again = cell_solver.solve_step(b, 1.01 * steps)
        assert again.all_converged and again.substeps[2] >= 2, again.substeps
        b.commit()
        out[frac] = ((rep, again), stress, b.state_dict(), kept)
    (r0, s0, c0, k0), (r1, s1, c1, k1) = out[0.0], out[0.25]
    for k, v in k0.items():
        assert np.array_equal(np.asarray(v), np.asarray(k1[k])), f"kept {k} differs"
    for k in ("converged", "iterations", "krylov_iterations", "restarts", "substeps", "error"):
        for a, b_ in zip(r0, r1):
            assert np.array_equal(getattr(a, k), getattr(b_, k)), k
    assert np.array_equal(s0, s1), "the compact batch changed the stress"
    assert len(c0["cracks"]) > 0
    assert np.array_equal(c0["e_cnt"], c1["e_cnt"])
    M, n = int(c0["M"]), len(c0["e_cnt"])
    live = (np.arange(M)[:, None] < c0["e_cnt"][None, :]).ravel()  # entry e = q n + i
    for k, v in c0.items():  # a slot past its disk's count holds no state (a stale value)
        a, b_ = np.asarray(v), np.asarray(c1[k])
        if a.ndim and a.shape[0] == M * n:
            a, b_ = a[live], b_[live]
        assert np.array_equal(a, b_), f"committed {k} differs"


def test_growing_the_neighbour_slots_keeps_every_cells_trial_state(ti_runtime):
    """Two bonded cells in a trial state (under a step, with tangential forces); a rebuild
    of cell 0 alone overflows its slots (forced by the overflow bit) and grows them: cell
    1, outside the rebuild, keeps its trial contacts, mates and residual (before, the
    reallocation cleared them and a commit would have folded zero forces and no bonds in),
    and both cells commit to the same state as without the growth."""
    from taichi_gem.cell import solver

    pk = jammed_hex(6, 6, seed=5)
    b, ref = (_batch([pk, pk], ContactParams(cn=0.1, ct=0.1)) for _ in range(2))
    dE = 1e-3 * MIXED
    for x in (b, ref):
        x.bond_initial_contacts()
        assert cell_solver.solve_step(x, np.stack([dE, 2 * dE])).all_converged
    stress, res = b.stress().copy(), b.res.to_numpy().copy()
    err = b.err.to_numpy()
    b.err.from_numpy(err | np.array([errors.ERR_OVERFLOW, 0], dtype=err.dtype))
    M0 = b.M
    contacts.rebuild_neighbours(b, np.array([True, False]))
    contacts.update_contacts(b, np.array([True, False]))
    contacts.compute_stress(b, np.ones(2, dtype=bool))
    assert b.M > M0
    n = pk.n
    assert np.array_equal(b.stress()[1], stress[1])
    assert np.array_equal(b.res.to_numpy()[n:], res[n:])
    # cell 0's new list may hold its pairs in another order: the same sums to roundoff
    # (float32: a few eps of the stress)
    roundoff = eps_tol(1e-13, 16, np.abs(stress).max())
    assert np.allclose(b.stress()[0], stress[0], rtol=0, atol=roundoff)
    for x in (b, ref):
        x.commit()
    cnt = ref.e_cnt.to_numpy()[n:]
    valid = np.arange(M0)[None, :] < cnt[:, None]
    for k in ("T0", "bond0", "e_j", "cnf"):
        assert np.array_equal(b.entries(getattr(b, k))[n:, :M0][valid],
                              ref.entries(getattr(ref, k))[n:][valid]), k
    assert np.array_equal(b.positions()[n:], ref.positions()[n:])
    broken = b.contact_counts()[:, 2]
    assert np.array_equal(broken, ref.contact_counts()[:, 2])
    assert np.allclose(b.stress(), ref.stress(), rtol=0, atol=roundoff)


def test_compact_write_back_grows_the_neighbour_slots(ti_runtime):
    """A compact batch whose neighbour lists outgrew the big batch's slots (forced here)
    writes back into a batch with as many slots, every cell's lists and history unchanged,
    and the written-back cells solve to the same bits as before."""
    from taichi_gem.cell import compact, solver

    b = _batch([jammed_hex(6, 6, seed=s) for s in (1, 2, 3, 4)])
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    dE = -1e-3 * U22 + 1e-3 * U12
    before = {k: b.entries(getattr(b, k)) for k in ("e_j", "T0", "bond0", "e_k")}
    cnt = b.e_cnt.to_numpy()
    assert cell_solver.solve_step(b, dE).all_converged
    ref = b.stress().copy()
    b.revert()
    sub = compact.extract(b, [1, 3])
    contacts.grow_entries(sub, contacts.snapshot_entries(sub), sub.M + 3)
    M0 = b.M
    compact.write_back(b, sub, [1, 3])
    assert b.M == M0 + 3 == sub.M
    valid = np.arange(b.M)[None, :] < cnt[:, None]
    for k, v in before.items():
        a = b.entries(getattr(b, k))
        assert np.array_equal(a[:, :M0][valid[:, :M0]], v[valid[:, :M0]]), k
    assert cell_solver.solve_step(b, dE).all_converged
    assert np.array_equal(b.stress(), ref)


@pytest.mark.parametrize("params", [ContactParams(kn=50.0, kt=5e-5),
                                    ContactParams(kn=5e7, kt=3.5e7)],
                         ids=["kt/kn=1e-6", "kn=1e6x"])
def test_stiffness_ratios_of_a_million(ti_runtime, params):
    b = _batch([jammed_hex(6, 6, seed=21)], params)
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    for k in range(3):
        rep = cell_solver.solve_step(b, -5e-4 * U22 + 5e-4 * U12)
        assert rep.all_converged, f"{params}: step {k}: {rep}"
        b.commit()
    assert np.all(np.isfinite(b.stress()))


def test_steps_100x_the_usual_end_converged_or_flagged(ti_runtime):
    """The examples load cells in steps of ~1e-4; here 1e-2 compression and shear on the
    200-disk frictional cell, and 1e-2 of mixed extension on a bonded one."""
    b = _batch([_rve200()])
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    rep = cell_solver.solve_step(b, -1e-2 * U22 + 1e-2 * U12)
    _converged_or_flagged(b, rep, "1e-2 step, frictional")
    b = _batch([hexagonal_packing(6, 6, 0.5)],
               ContactParams(kn=50.0, kt=35.0, phi_deg=25.0, cn=0.5, ct=0.5))
    b.bond_initial_contacts()
    rep = cell_solver.solve_step(b, 1e-2 * MIXED)
    _converged_or_flagged(b, rep, "1e-2 step, bonded")
    assert b.contact_counts()[0, 2] > 0, "bonds must break at 1 % strain"


@pytest.mark.float64_only(
    "float32 accumulates its per-step equilibrium floor in the incremental tangential "
    "springs: 1000 steps of 1e-6 move the end stress by 4e-3 of it from 100 steps "
    "(measured), against the first-order step effect of 1e-6 to 1e-4 and the 1e-8 checked")
def test_ten_thousand_small_steps_do_not_drift(ti_runtime):
    """A bonded hexagonal cell (elastic, no slip) driven to E = 1e-3 MIXED in 10, 100,
    1000 and 10,000 equal steps. The incremental tangential springs make the end stress
    depend on the step size to first order (6.8e-4 relative between 1 and 1000 steps:
    O(E) geometric terms), so the four results must follow n^-1 convergence: the 10,000-
    step stress equals the extrapolation of the 100 -> 1000 trend to 1e-8 of |Sigma|
    (accumulated rounding would show as a departure), and every end state re-evaluated
    from scratch is still an equilibrium (a zero step needs no iteration)."""
    tol_eq = 1e-10

    def run(n):
        b = _batch([hexagonal_packing(4, 4, 0.5)],
                   ContactParams(kn=50.0, kt=35.0, phi_deg=25.0, cn=1.0, ct=1.0),
                   SolverSettings(tol_eq=tol_eq))
        b.bond_initial_contacts()
        for _ in range(n):
            rep = cell_solver.solve_step(b, 1e-3 / n * MIXED)
            assert rep.all_converged, rep
            b.commit()
        assert b.contact_counts()[0, 2] == 0, "no bond may break on this path"
        S = b.stress()[0]
        # the committed end state, re-evaluated from scratch, is an equilibrium: a zero
        # step needs no iteration and leaves Sigma as it is
        rep = cell_solver.solve_step(b, np.zeros((2, 2)))
        assert rep.all_converged and rep.iterations[0] == 0, f"{n} steps: drifted off {rep}"
        np.testing.assert_allclose(b.stress()[0], S, rtol=0, atol=1e-14 * np.abs(S).max())
        return S

    S = {n: run(n) for n in (100, 1000, 10000)}
    scale = np.abs(S[10000]).max()
    d1 = np.abs(S[1000] - S[100]).max() / scale
    assert 1e-6 < d1 < 1e-4, f"the step-size effect is not first order as measured: {d1}"
    # Sigma(n) = Sigma* + c / n: Sigma(10^4) - Sigma(10^3) = (Sigma(10^3) - Sigma(10^2)) / 10
    pred = S[1000] + (S[1000] - S[100]) / 10.0
    dev = np.abs(S[10000] - pred).max() / scale
    print(f"d1 {d1:.3e} dev {dev:.3e}")
    assert dev < 1e-8, (S[10000], pred, dev)


def test_float32_on_a_long_path_tracks_float64(tmp_path):
    """The 200-disk frictional cell, 40 steps of 2.5e-4 under E_V (to 1 %), in float32
    at tol 1e-4 and in float64 at tol 1e-8 (separate processes: Taichi's precision is
    per process). Float32 must converge at every step and its stress path stay within
    5e-3 of the float64 one (of max |S11|; measured 1.4e-3, against 3.5e-4 for float64 at
    the same loose tolerance: the slip history of a frictional cell amplifies the 7-digit
    rounding, without a drift: the error is not larger at the end than midway)."""
    from taichi_gem.packing.generate import default_packing_path

    curves = {}
    for prec, tol_eq in (("float64", "1e-8"), ("float32", "1e-4")):
        out = tmp_path / f"{prec}.csv"
        r = subprocess.run([sys.executable, "-m", "taichi_gem.cli", "rve",
                            str(default_packing_path()), "--precision", prec,
                            "--strain", "-1,0,0", "--to", "0.01", "--steps", "40",
                            "--tol", tol_eq, "--out", str(out)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        curves[prec] = np.genfromtxt(out, delimiter=",", names=True)
    a, b = curves["float64"], curves["float32"]
    assert len(a) == len(b) == 41
    scale = np.abs(a["S11"]).max()
    err = np.max([np.abs(a[k] - b[k]) for k in ("S11", "S22", "S12")], axis=0) / scale
    assert np.all(np.isfinite(err)) and err.max() < 5e-3, f"float32 off float64 by {err.max():.2e}"
    assert err[-10:].max() < 2 * err[:31].max() + 1e-4, f"float32 error drifts: {err}"


@pytest.mark.float64_only(
    "the scenario needs cell B to fail at the sub-step floor: in float32 its 10 Newton "
    "iterations reach its tolerance (the float32 equilibrium floor, about 1e-4 of the mean "
    "force, not tol_eq 1e-10), so no cell fails and nothing is abandoned")
def test_a_trial_past_its_allowance_of_failed_cells_abandons_the_rest(ti_runtime):
    """solve(..., give_up=n): once more than n cells have failed for good, the cells still
    sub-stepping are abandoned (not converged, ERR_ABANDONED, their kept path untouched),
    so a trial its caller will throw away stops early; within the allowance the solve is
    the one without it, bit for bit. Two cells (max_newton 10, 4 sub-steps at most): A
    needs three sub-steps of its step, B fails at the floor while A is still going."""
    from taichi_gem.runtime.errors import ERR_ABANDONED

    P = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    shape = np.array([[-1.0, 0.3], [0.3, -0.5]])
    dE = np.stack([3e-3 * shape, 1e-2 * shape])
    b = _batch([jammed_hex(4, 4, seed=3)] * 2, P, SolverSettings(tol_eq=1e-10))
    cell_solver.solve_step(b, np.zeros((2, 2)))
    b.commit()
    b.settings = SolverSettings(tol_eq=1e-10, max_newton=10, max_relax=0, tol_stall=1e-10,
                                max_substeps=4)
    free = cell_solver.solve_step(b, dE)
    assert list(free.converged) == [True, False] and free.substeps[0] == 3, free
    S, path = b.stress().copy(), {c: list(p) for c, p in b.cell_path.items()}
    b.revert()
    within = cell_solver.solve_step(b, dE, give_up=1)
    assert np.array_equal(b.stress(), S) and b.cell_path == path
    assert np.array_equal(within.iterations, free.iterations)
    b.revert()
    doomed = cell_solver.solve_step(b, dE, give_up=0)
    assert not doomed.converged.any() and doomed.error[0] & ERR_ABANDONED, doomed
    assert not doomed.error[1] & ERR_ABANDONED, "B failed on its own"
    assert doomed.iterations[0] < free.iterations[0], (doomed.iterations, free.iterations)
    assert 0 not in b.cell_path and b.cell_path[1] == path[1], b.cell_path
