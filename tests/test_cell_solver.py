"""The batched cell solver against closed forms, a direct solver, finite differences
and invariants (DESIGN.md section 3; paper (34), (40), (A.23))."""

import math

import numpy as np
import pytest

from cells import brute_force_contacts, jammed_hex
from conftest import F64, eps_tol, force_tol, tol
from taichi_gem.cell.assemble import cell_ks, direct_increment
from taichi_gem.packing.disks import Packing, hexagonal_packing
from taichi_gem.cell.params import ContactParams, SolverSettings
from taichi_gem.cell import contacts
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import TANGENT_RTOL_EPS, consistent_tangent

pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
U11 = np.array([[1.0, 0.0], [0.0, 0.0]])
U22 = np.array([[0.0, 0.0], [0.0, 1.0]])
U12 = np.array([[0.0, 0.5], [0.5, 0.0]])  # engineering unit shear
UNITS = (U11, U22, U12)
TIGHT = SolverSettings(tol_eq=1e-11, tangent_rtol=1e-12)
# the Krylov solves' relative residual floor: 1e-12 in float64; in float32 the tangent's
# TANGENT_RTOL_EPS eps (1.2e-4), what float32 BiCGSTAB resolves on these cells
KRYLOV_FLOOR = eps_tol(1e-12, TANGENT_RTOL_EPS)


def batch_of(packings, params=ContactParams(), settings=TIGHT, **kw):
    from taichi_gem.cell.batch import CellBatch

    return CellBatch(packings, params, settings, **kw)


def equilibrated(packings, params=ContactParams(), settings=TIGHT, **kw):
    b = batch_of(packings, params, settings, **kw)
    rep = cell_solver.solve_step(b, np.zeros((2, 2)))
    assert rep.all_converged, f"initial equilibrium failed: {rep}"
    b.commit()
    return b


# central-difference strain step: in float32 the stresses carry the equilibrium floor
# (about 1e-4 of the force), so the step is 1e-4, where that gives 1e-4 of C (the
# truncation error, 0.25 h^2 relative on these cells, is 1e-9 there)
FD_STEP = tol(1e-6, 1e-4)


def fd_tangent(b, h=FD_STEP, cell=0):
    """Central finite differences of Sigma (Voigt) for the three unit strains."""
    C = np.zeros((3, 3))
    for a, U in enumerate(UNITS):
        cell_solver.solve_step(b, h * U)
        sp = b.stress_voigt()[cell]
        b.revert()
        cell_solver.solve_step(b, -h * U)
        sm = b.stress_voigt()[cell]
        b.revert()
        C[:, a] = (sp - sm) / (2 * h)
    return C


# ------------------------------------------------------------------ closed form
@pytest.mark.parametrize("nx,ny,kn,kt", [(4, 4, 50.0, 35.0), (6, 8, 100.0, 70.0), (4, 2, 50.0, 0.0)])
def test_bonded_hexagonal_tangent_is_the_closed_form(ti_runtime, nx, ny, kn, kt):
    b = batch_of([hexagonal_packing(nx, ny, 0.5)],
                 ContactParams(kn=kn, kt=kt, phi_deg=25, cn=1.0, ct=1.0))
    b.bond_initial_contacts()
    assert b.contact_counts()[0, 0] == 3 * nx * ny, "every disk has six bonded contacts"
    C = consistent_tangent(b)[0]
    lam = math.sqrt(3) / 4 * (kn - kt)
    mu = math.sqrt(3) / 4 * (kn + kt)
    Cex = np.array([[lam + 2 * mu, lam, 0], [lam, lam + 2 * mu, 0], [0, 0, mu]])
    err = np.abs(C - Cex).max() / np.abs(Cex).max()
    assert err < tol(1e-8, 1e-5), f"tangent {C} vs closed form {Cex}: rel err {err:.2e}"


# ------------------------------------------------------------------ oracles
def test_pcg_increment_equals_direct_solve(ti_runtime):
    from taichi_gem.cell import solver
    from taichi_gem.cell.krylov import StiffnessOperator, pcg

    b = batch_of([jammed_hex(6, 6, seed=3)])
    contacts.set_step(b, 1e-4 * U11 + 2e-4 * U12, np.ones(1, bool))
    contacts.update_contacts(b, np.ones(1, bool))
    st = b.settings
    contacts.prepare_operators(b, np.ones(1, bool))
    rhs = b.res.to_numpy().astype(np.float64)
    kr = pcg(b, StiffnessOperator(b, "KS", st.reg), b.res, b.work["x"], np.ones(1, bool),
             1e-13, 5000)
    assert kr.converged[0], f"PCG did not converge: {kr}"
    x = b.work["x"].to_numpy().astype(np.float64)
    x[:, :2] -= x[:, :2].mean(axis=0)
    K = cell_ks(b, 0)
    xd = direct_increment(K, rhs.ravel())
    err = np.abs(x - xd).max() / np.abs(xd).max()
    assert err < tol(1e-9, 1e-4), f"PCG vs spsolve: rel err {err:.2e} after {kr.iterations[0]} its"
    # and the assembled matrix is the operator itself: K x = rhs
    assert np.abs(K @ xd.ravel() - rhs.ravel()).max() < tol(1e-9, 1e-6) * np.abs(rhs).max()


def test_the_two_bicgstab_forms_give_the_same_bits(ti_runtime, monkeypatch):
    """backend.CELL_LOOPS: the whole-cell form (each cell's iterations in one thread, the
    CPU default) and the batch-wide form (two launches per iteration, for GPUs) do the
    same arithmetic in the same order: the same x, relres, iterations and converged flags
    for a masked batch of different cells, also when the iterations run out (maxit 3; the
    shipped cell's affine trial also stagnates over 500), and the same stress, counts and
    tangent after a sheared step."""
    from taichi_gem.cell import krylov, solver
    from taichi_gem.runtime import backend
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import read_packing

    cells = [read_packing(default_packing_path()), jammed_hex(6, 6, seed=3),
             jammed_hex(8, 6, seed=8)]
    out = {}
    for form in ("disks", "cells"):
        monkeypatch.setattr(backend, "CELL_LOOPS", form == "cells")
        b = equilibrated(cells, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0))
        mask = np.array([True, False, True])
        contacts.set_step(b, 1e-4 * U11 + 2e-4 * U12, mask)
        contacts.update_contacts(b, mask)
        contacts.prepare_operators(b, mask)
        op = krylov.StiffnessOperator(b, "KT", b.settings.reg)
        runs = []
        for maxit in (3, 500):
            kr = krylov.bicgstab(b, op, b.res, b.work["x"], mask, KRYLOV_FLOOR, maxit)
            runs.append((kr.iterations, kr.relres, kr.converged, b.work["x"].to_numpy()))
        contacts.set_step(b, np.zeros((2, 2)), np.ones(3, bool))
        rep = cell_solver.solve_step(b, -1e-3 * U22 + 1e-3 * U12)
        out[form] = runs, (rep.iterations, rep.krylov_iterations, b.stress_voigt(),
                           b.contact_counts(), consistent_tangent(b))
    short, full = out["disks"][0]
    assert not short[2].any() and full[2][2] and full[1][2] <= KRYLOV_FLOOR, full
    assert np.all(short[0][mask] == 3) and np.all(short[0][~mask] == 0), short[0]
    for a, c in zip([*out["disks"][0], out["disks"][1]], [*out["cells"][0], out["cells"][1]]):
        for x, y in zip(a, c):
            assert np.array_equal(x, y), (x, y)


def test_tangent_matches_finite_differences_on_a_prestressed_cell(ti_runtime):
    b = equilibrated([jammed_hex(6, 6, seed=1)])
    S = b.stress_voigt()[0]
    assert -S[0] > 0.5, f"cell must be prestressed, S = {S}"
    C = consistent_tangent(b)[0]
    Cfd = fd_tangent(b)
    err = np.abs(C - Cfd).max() / np.abs(Cfd).max()
    assert err < tol(1e-6, 1e-3), f"C {C}\nFD {Cfd}\nrel err {err:.2e}"
    # geometric (initial-stress) terms are present and large enough to matter
    kn, kt = 50.0, 35.0
    lam0 = math.sqrt(3) / 4 * (kn - kt)
    assert abs(C[0, 1] - lam0) / lam0 > 0.05, f"C12 {C[0,1]} shows no initial-stress term"


def test_tangent_after_a_loaded_step_matches_finite_differences(ti_runtime):
    """At a converged trial with tangential history the Jacobian is non-symmetric."""
    b = equilibrated([jammed_hex(6, 6, seed=2)], ContactParams(phi_deg=89.0))
    cell_solver.solve_step(b, 2e-4 * U12 - 1e-4 * U11)
    b.commit()
    C = consistent_tangent(b)[0]
    Cfd = fd_tangent(b)
    err = np.abs(C - Cfd).max() / np.abs(Cfd).max()
    assert err < tol(1e-6, 1e-3), f"C {C}\nFD {Cfd}\nrel err {err:.2e}"


def test_a_tangent_the_krylov_solves_miss_comes_from_a_sparse_lu(ti_runtime):
    """With settings.tangent_lu, when both Krylov methods miss the condensation tolerance
    (here: starved of iterations, as a collapsing cell's near-singular K_T starves them),
    the cell's three solves fall back to a sparse LU of its assembled K_T: the same C as the converged
    Krylov solves (to 1e-9 of its size), no ERR_KRYLOV, and the cells are marked."""
    from dataclasses import replace

    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.runtime.errors import ERR_KRYLOV
    from taichi_gem.packing.disks import read_packing

    Cs = []
    # starved cells: both in float64; in float32 the 48-disk cell's 20 iterations reach the
    # float32 floor (KRYLOV_FLOOR), so only the shipped cell needs the LU
    starved = np.array([True, F64])
    for starve in (False, True):
        b = equilibrated([read_packing(default_packing_path()), jammed_hex(8, 6, seed=8)],
                         ContactParams(kn=50.0, kt=35.0, phi_deg=25.0))
        rep = cell_solver.solve_step(b, -1e-3 * U22 + 1e-3 * U12)
        assert rep.all_converged and b.contact_counts()[0, 1] > 0, "no sliding contact"
        if starve:
            # 20 iterations for the tangent, and the LU on (settings.tangent_lu)
            b.settings = replace(b.settings, max_krylov=1, tangent_lu=True)
        Cs.append(consistent_tangent(b))
        assert (b.err_np & ERR_KRYLOV).max() == 0 and np.all(b.tangent_relres <= KRYLOV_FLOOR), \
            f"starved={starve}: relres {b.tangent_relres}"
        assert np.all(b.tangent_direct == (starve & starved)), f"direct solves: {b.tangent_direct}"
    err = np.abs(Cs[1] - Cs[0]).max() / np.abs(Cs[0]).max()
    assert err < tol(1e-9, 1e-4), f"LU tangent differs from the Krylov one by {err:.2e}"


def test_contacts_and_stress_match_a_brute_force_search(ti_runtime):
    """Frictionless: N = kn * overlap from positions alone; Sigma (34) and (40) recomputed."""
    kn = 50.0
    b = equilibrated([jammed_hex(6, 6, seed=4)], ContactParams(kn=kn, phi_deg=0.0))
    cell_solver.solve_step(b, -3e-4 * U22)
    x = b.positions()
    H = (np.eye(2) - 3e-4 * U22) @ b.H0_np[0]
    ref = brute_force_contacts(x, b.r_np, H, kn)
    con = b.contacts(0)
    assert len(ref) == len(con["N"]), f"{len(ref)} pressed pairs vs {len(con['N'])} contacts"
    S = np.zeros((2, 2))
    res = np.zeros((len(b.r_np), 2))
    for i, j, l, N in ref:
        f = N * l / np.linalg.norm(l)
        S -= np.outer(f, l)
        res[i] -= f
        res[j] += f
    S /= abs(np.linalg.det(H))
    fmean = np.mean([c[3] for c in ref])
    r_max = b.r_np.max()
    # float32: each N to the rounding of a contact force, stress and balance to the
    # equilibrium floor relative to the mean force (float64: 1e-14 N, 1e-9)
    assert np.allclose(np.sort(con["N"]), np.sort([c[3] for c in ref]), rtol=1e-9,
                       atol=force_tol(1e-14, kn, r_max))
    rel = force_tol(1e-9, kn, r_max, fmean)
    assert np.allclose(b.stress()[0], S, rtol=rel, atol=tol(1e-14, rel * np.abs(S).max())), \
        f"{b.stress()[0]} vs {S}"
    assert np.abs(res).max() < force_tol(1e-9, kn, r_max, fmean) * fmean, \
        f"equilibrium (40) violated: {np.abs(res).max():.2e} N"


# ------------------------------------------------------------------ invariants
def test_equilibrium_and_symmetry_at_every_converged_step(ti_runtime):
    b = equilibrated([jammed_hex(6, 6, seed=5)])
    for k in range(5):
        rep = cell_solver.solve_step(b, -2e-4 * U22 + 1e-4 * U12)
        assert rep.all_converged, f"step {k}: {rep}"
        res = np.linalg.norm(b.res.to_numpy(), axis=1).max()
        con = b.contacts(0)
        fbar = np.hypot(con["N"], con["T"]).mean()
        limit = 1e-11 * fbar + cell_solver.rounding_allowance(b)[0]  # the solver's criterion
        assert res <= limit, f"step {k}: residual {res:.2e} N vs criterion {limit:.2e} N"
        # Sigma (34) is symmetric up to the overlap term: with moment balance of every
        # disk, sum_c l x f = -sum_c delta_c T_c (the arms are r_i, r_j, not |l|)
        S = b.stress()[0]
        con = b.contacts(0)
        d = np.linalg.norm(con["l"], axis=1)
        delta = b.r_np[con["i"]] + b.r_np[con["j"]] - d
        area = abs(np.linalg.det((np.eye(2) + b.dE_np[0]) @ b.H0_np[0]))
        skew = S[0, 1] - S[1, 0]
        expect = -np.sum(delta * con["T"]) / area
        # float32 balances moments only to its floor, far above the overlap term (7 eps of
        # S here): there the check is Sigma symmetric to the floor
        floor = force_tol(1e-9, b.kn_np[0], b.r_np.max(), fbar)
        assert abs(expect) > 0 and abs(skew - expect) < floor * np.abs(S).max(), \
            f"step {k}: skew part {skew:.3e} vs overlap term {expect:.3e}"
        b.commit()


def test_a_cell_is_the_same_alone_or_in_a_batch(ti_runtime):
    a = jammed_hex(6, 6, seed=6)
    others = [jammed_hex(4, 6, seed=7), hexagonal_packing(4, 4, 0.5), jammed_hex(8, 6, seed=8)]
    params = [ContactParams(), ContactParams(kn=80.0, kt=20.0, phi_deg=10.0),
              ContactParams(), ContactParams(phi_deg=40.0)]
    dE = -3e-4 * U22 + 2e-4 * U12
    alone = equilibrated([a])
    cell_solver.solve_step(alone, dE)
    mixed = equilibrated([others[0], a, others[1], others[2]],
                         [params[1], params[0], params[2], params[3]])
    steps = np.zeros((4, 2, 2))
    steps[:] = 5e-4 * U11  # different loads for the other cells
    steps[1] = dE
    cell_solver.solve_step(mixed, steps)
    assert np.array_equal(alone.stress()[0], mixed.stress()[1]), "stress depends on the batch"
    sl = mixed.cell_slice(1)
    assert np.array_equal(alone.du.to_numpy(), mixed.du.to_numpy()[sl]), "du depends on the batch"
    assert np.array_equal(consistent_tangent(alone)[0], consistent_tangent(mixed)[1]), "tangent depends on the batch"


@pytest.mark.parametrize("serial", [True, False])
def test_the_batchs_transfers_equal_taichis(ti_runtime, monkeypatch, serial):
    """CellBatch.upload / host / fill / copy (copy kernels on the CPU, serialized in a
    serial batch and for the per-cell arrays of any batch) move exactly what from_numpy /
    to_numpy / fill / copy_from do, for scalar, integer, vector and matrix arrays, in a
    serial and in a parallel batch; a shape they do not cover falls back."""
    from taichi_gem.runtime import backend

    monkeypatch.setattr(backend, "SERIAL_BELOW_DISKS", 50000 if serial else 0)
    b = batch_of([jammed_hex(4, 4, seed=1), jammed_hex(4, 4, seed=2)])
    assert b.serial == (serial and ti_runtime.on_cpu)
    rng = np.random.default_rng(0)
    for arr, shape in ((b.shift, (2,)), (b.active, (2,)), (b.fire_coef, (2, 3)),
                       (b.bicg_state, (2, 6)), (b.fire_counters(), (2, 3)), (b.dE, (2, 2, 2)),
                       (b.du, (b.n, 3)), (b.Minv, (b.n, 3, 3)), (b.r, (b.n,))):
        vals = rng.uniform(-5, 5, shape)
        b.upload(arr, vals)
        ref = vals.astype(arr.to_numpy().dtype)
        assert np.array_equal(arr.to_numpy(), ref), arr
        assert np.array_equal(b.host(arr), ref) and b.host(arr).dtype == ref.dtype, arr
    b.fill(b.shift, 0.25)
    assert np.all(b.shift.to_numpy() == 0.25)
    b.fill(b.r, -1.5)
    assert np.all(b.r.to_numpy() == -1.5)
    b.copy(b.du, b.du_prev)
    assert np.array_equal(b.du_prev.to_numpy(), b.du.to_numpy())
    with pytest.raises(Exception):
        b.upload(b.shift, np.zeros(3))  # a wrong shape is Taichi's error, not a silent copy


def test_serial_and_parallel_loops_give_the_same_bits(ti_runtime):
    """A small batch runs its loops serialized on the CPU, a big one in parallel
    (backend.serial_launches). No kernel sums across threads, so both modes give the same
    bits: stress, fluctuations, tangent, iterations and contact counts, over steps with
    sliding, bond breaks in a weakly bonded cell and neighbour-list rebuilds."""
    cells = [jammed_hex(6, 6, seed=6), hexagonal_packing(4, 4, 0.5), jammed_hex(8, 6, seed=8)]
    params = [ContactParams(), ContactParams(kn=80.0, kt=20.0, phi_deg=10.0, cn=0.02, ct=0.02),
              ContactParams(phi_deg=40.0)]
    steps = [-3e-4 * U22 + 2e-4 * U12, 4e-3 * U11 - 2e-3 * U22] + [-4e-3 * U22 + 6e-3 * U12] * 3
    thin_skin = SolverSettings(tol_eq=1e-11, tangent_rtol=1e-12, skin=0.02)  # lists rebuilt
    runs = []
    for serial in (True, False):
        b = batch_of(cells, params, thin_skin)
        b.serial = serial
        b.bond_initial_contacts(cells=np.array([False, True, False]))
        out, rebuilds = [], 0
        for dE in steps:
            rep = cell_solver.solve_step(b, dE)
            rebuilds += rep.rebuilds
            out += [b.stress().copy(), b.du.to_numpy(), b.contact_counts(), rep.iterations,
                    rep.krylov_iterations, rep.converged]
            b.commit()
        out.append(consistent_tangent(b))
        runs.append((out, rebuilds))
    (ser, rb), (par, _) = runs
    counts = ser[2::6]
    assert counts[-1][1, 2] > 0 and counts[-1][:, 1].sum() > 0 and rb > 0, \
        f"the path must slide, break bonds and rebuild lists: counts {counts}, rebuilds {rb}"
    for k, (a, c) in enumerate(zip(ser, par)):
        assert np.array_equal(a, c), f"item {k} differs between serial and parallel loops"


def test_same_inputs_same_outputs(ti_runtime):
    out = []
    for _ in range(2):
        b = equilibrated([jammed_hex(6, 6, seed=9)])
        cell_solver.solve_step(b, -5e-4 * U22)
        out.append((b.stress().copy(), b.du.to_numpy().copy()))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


def test_rigid_wrap_of_a_disk_changes_nothing(ti_runtime):
    """Moving a disk by a whole cell vector is the same packing (periodicity, rule 5)."""
    p = jammed_hex(6, 6, seed=10)
    x = p.x.copy()
    x[3] += p.cell * np.array([1.0, -2.0])
    b1 = equilibrated([p])
    b2 = equilibrated([Packing(x, p.r, p.cell)])
    # float32: two solves from positions rounded differently, each to the equilibrium floor
    con = b1.contacts(0)
    rel = force_tol(1e-10, b1.kn_np[0], p.r.max(), np.hypot(con["N"], con["T"]).mean())
    assert np.allclose(b1.stress(), b2.stress(), rtol=rel,
                       atol=tol(1e-14, rel * np.abs(b1.stress()).max()))


# ------------------------------------------------------------------ friction and bonds
def test_sliding_contacts_carry_exactly_tan_phi_times_N(ti_runtime):
    phi = 5.0
    mu = math.tan(math.radians(phi))
    b = equilibrated([jammed_hex(6, 6, seed=11)], ContactParams(phi_deg=phi))
    slid = 0
    for k in range(6):  # well before the lattice's frictional limit
        rep = cell_solver.solve_step(b, 3e-4 * U12)
        assert rep.all_converged, f"shear step {k}: {rep}"
        con = b.contacts(0)
        s = con["status"] == 2
        slid += int(s.sum())
        # float32: mu and mu N each rounded once
        assert np.allclose(np.abs(con["T"][s]), mu * con["N"][s], rtol=eps_tol(1e-13, 4), atol=0)
        assert np.all(np.abs(con["T"]) <= mu * con["N"] * (1 + eps_tol(1e-13, 4))), \
            "outside the Coulomb cone"
        b.commit()
    assert slid > 0, "the shear path never made a contact slide"


@pytest.mark.parametrize("mode,dE,cn,ct", [("tension", 4e-4 * U11, 0.02, 1.0),
                                           ("shear", 1e-3 * U12, 1.0, 0.02)])
def test_bonds_break_at_their_strength_and_record_the_mode(ti_runtime, mode, dE, cn, ct):
    mu = math.tan(math.radians(25))
    b = batch_of([hexagonal_packing(4, 4, 0.5)],
                 ContactParams(kn=50, kt=35, phi_deg=25, cn=cn, ct=ct))
    b.bond_initial_contacts()
    limit_n, limit_t = cn * 1.0, ct * 1.0  # c * 2 r_min * t with r = 0.5 mm, t = 1 mm
    for k in range(40):
        rep = cell_solver.solve_step(b, dE)
        assert rep.all_converged, f"{mode} step {k}: {rep}"
        con = b.contacts(0)
        held = con["bond"] == 1
        assert np.all(con["N"][held] >= -limit_n * (1 + 1e-12)), "bond carries more than cn"
        assert np.all(np.abs(con["T"][held]) <= mu * con["N"][held] + limit_t * (1 + 1e-12)), \
            "bond carries more than ct + mu N"
        b.commit()
        if b.cracks:
            break
    assert b.cracks, f"no bond broke in {mode}"
    rows = np.concatenate(b.cracks)
    modes = set(rows[:, 4].astype(int))
    assert modes == {1 if mode == "tension" else 2}, f"{mode} loading broke bonds in modes {modes}"
    assert b.contact_counts()[0, 2] == len(rows), "broken count and crack log disagree"


# ------------------------------------------------------------------ stress cases
def test_rattler_is_handled(ti_runtime):
    p = jammed_hex(6, 6, seed=12)
    # a small disk in a void between three lattice disks touches nobody
    x = np.vstack([p.x, p.x[0] + np.array([0.5, 0.2887])])
    r = np.append(p.r, 0.05)
    b = equilibrated([Packing(x, r, p.cell)])
    rep = cell_solver.solve_step(b, -1e-3 * U22)
    assert rep.all_converged and np.all(np.isfinite(b.du.to_numpy()))
    assert np.abs(b.du.to_numpy()[-1]).max() < 1e-3, "the rattler was flung away"


def test_cell_losing_all_contacts_in_extension(ti_runtime):
    b = equilibrated([jammed_hex(6, 6, seed=13)])
    rep = cell_solver.solve_step(b, 0.05 * (U11 + U22))
    assert rep.all_converged, rep
    assert b.contact_counts()[0, 0] == 0 and np.all(b.stress() == 0.0)


@pytest.mark.parametrize("params", [ContactParams(phi_deg=0.0), ContactParams(kt=0.0),
                                    ContactParams(phi_deg=89.0), ContactParams(kt=50.0)])
def test_extreme_contact_parameters_converge(ti_runtime, params):
    b = equilibrated([jammed_hex(6, 6, seed=14)], params)
    for k in range(3):
        rep = cell_solver.solve_step(b, -5e-4 * U22 + 5e-4 * U12)
        assert rep.all_converged, f"{params}: step {k}: {rep}"
        assert np.all(np.isfinite(b.stress()))
        b.commit()


def test_one_huge_step_ends_converged_or_reports(ti_runtime):
    b = equilibrated([jammed_hex(6, 6, seed=15)])
    rep = cell_solver.solve_step(b, -0.02 * U22 + 0.02 * U12)
    assert np.all(np.isfinite(b.stress())), "NaN stress"
    if not rep.all_converged:
        # reported as failed, with the reason, and not a cell that tol_stall accepts
        from taichi_gem.runtime.errors import ERR_NONFINITE, ERR_NOT_CONVERGED

        err = int(rep.error[0])
        assert err & ERR_NOT_CONVERGED, rep
        assert err & ERR_NONFINITE or rep.residual[0] > b.settings.tol_stall, rep
    else:
        con = b.contacts(0)
        fbar = np.mean(np.hypot(con["N"], con["T"]))
        assert rep.residual[0] <= 1e-11 + b.force_noise[0] / fbar, rep


def test_bad_inputs_are_refused(ti_runtime):
    with pytest.raises(ValueError, match="overlap"):
        batch_of([Packing([[0.5, 0.5], [0.6, 0.5]], [0.5, 0.5], [3.0, 3.0])])
    with pytest.raises(ValueError, match="kn"):
        ContactParams(kn=-1.0)
    with pytest.raises(ValueError, match="friction angle"):
        ContactParams(phi_deg=90.0)
    b = batch_of([jammed_hex(4, 4)])
    with pytest.raises(ValueError, match="symmetric"):
        cell_solver.solve_step(b, np.array([[0.0, 1e-3], [0.0, 0.0]]))


@pytest.mark.float64_only(
    "the perturbation must stay below 1e-6 mm (at 1e-5 sliding contacts change status: "
    "2.6e-2 off in float64), and there float32 residuals, rounded to eps kn 2 r_max, give "
    "a difference quotient no better than 8e-3 (measured at 1e-6) against the 1e-6 checked")
def test_exact_jacobian_matches_finite_differences_with_sliding_contacts(ti_runtime):
    from taichi_gem.cell import solver
    from taichi_gem.cell.krylov import StiffnessOperator

    b = equilibrated([jammed_hex(6, 6, seed=11)], ContactParams(phi_deg=5.0))
    for _ in range(2):
        assert cell_solver.solve_step(b, 1e-3 * U12).all_converged
        b.commit()
    rep = cell_solver.solve_step(b, 1e-3 * U12)
    assert rep.all_converged
    con = b.contacts(0)
    assert (con["status"] == 2).sum() >= 5, "need sliding contacts"
    m = np.ones(1, bool)
    du0 = b.du.to_numpy().astype(np.float64)
    v = 1e-9 * np.random.default_rng(0).standard_normal(du0.shape)

    def residual(du):
        b.du.from_numpy(du)
        contacts.update_contacts(b, m)
        return b.res.to_numpy().astype(np.float64)

    fd = (residual(du0 + v) - residual(du0 - v)) / 2.0
    residual(du0)
    contacts.prepare_operators(b, m, slip_reg=0.0)
    b.work["p"].from_numpy(v)
    b.set_active(m.astype(np.int32))
    StiffnessOperator(b, "KT", 0.0).apply(b.work["p"], b.work["q"])
    err = np.abs(b.work["q"].to_numpy() + fd).max() / np.abs(fd).max()
    assert err < 1e-6, f"K_T v vs -dr: rel err {err:.2e}"


@pytest.mark.parametrize("slip_factor", [1.0, 0.3])
def test_assembled_ks_agrees_with_the_kernels_on_sliding_contacts(ti_runtime, slip_factor):
    """The NumPy twin (assemble.cell_ks) and the matrix-free K_S of the kernels give the
    same K_S v on a cell with sliding contacts, for the shipped slip_factor (1: sliding
    contacts keep kt) and others (a twin that drops sliding contacts' slip_factor * kt
    misses by ~kt |v| on them)."""
    from dataclasses import replace

    from taichi_gem.cell.krylov import StiffnessOperator

    b = equilibrated([jammed_hex(6, 6, seed=11)], ContactParams(phi_deg=5.0))
    b.settings = replace(b.settings, slip_factor=slip_factor)
    for _ in range(2):
        assert cell_solver.solve_step(b, 1e-3 * U12).all_converged
        b.commit()
    assert cell_solver.solve_step(b, 1e-3 * U12).all_converged
    assert (b.contacts(0)["status"] == 2).sum() >= 5, "need sliding contacts"
    m = np.ones(1, bool)
    contacts.prepare_operators(b, m)
    v = np.random.default_rng(1).standard_normal((b.n, 3))
    b.work["p"].from_numpy(v)
    b.set_active(m.astype(np.int32))
    StiffnessOperator(b, "KS", b.settings.reg).apply(b.work["p"], b.work["q"])
    kernel = b.work["q"].to_numpy().astype(np.float64).ravel()
    twin = cell_ks(b, 0) @ v.ravel()
    err = np.abs(kernel - twin).max() / np.abs(twin).max()
    # float32: the kernels' K_S v sums a disk's few contact terms in float32
    assert err < eps_tol(1e-12, 10), f"K_S v: kernels vs assembled, rel err {err:.2e}"


def test_checkpoint_restores_a_run_bitwise(ti_runtime):
    p = jammed_hex(6, 6, seed=16)
    prm = ContactParams(phi_deg=10.0, cn=0.3, ct=0.3)
    path = [-4e-4 * U22 + 6e-4 * U12] * 4
    ref = batch_of([p], prm)
    ref.bond_initial_contacts()
    for dE in path:
        assert cell_solver.solve_step(ref, dE).all_converged
        ref.commit()
    b1 = batch_of([p], prm)
    b1.bond_initial_contacts()
    for dE in path[:2]:
        cell_solver.solve_step(b1, dE)
        b1.commit()
    state = {k: np.array(v, copy=True) for k, v in b1.state_dict().items()}
    b2 = batch_of([p], prm)  # a fresh process would rebuild the batch like this
    b2.load_state(state)
    for dE in path[2:]:
        assert cell_solver.solve_step(b2, dE).all_converged
        b2.commit()
    assert np.array_equal(ref.stress(), b2.stress()), "resumed stress differs"
    assert np.array_equal(ref.s.to_numpy(), b2.s.to_numpy()), "resumed positions differ"
    assert np.array_equal(ref.T0.to_numpy(), b2.T0.to_numpy()), "resumed contact history differs"


def test_commit_and_revert_act_per_cell(ti_runtime):
    a, c = jammed_hex(6, 6, seed=17), jammed_hex(6, 6, seed=18)
    b = equilibrated([a, c])
    S0 = b.stress().copy()
    cell_solver.solve_step(b, -5e-4 * U22)
    S1 = b.stress().copy()
    b.commit(cells=[0])
    b.revert(cells=[1])
    # committing folds du into s (rounding only): the stress is the trial's to 1e-12; in
    # float32 positions, fractions of the cell, move by eps L: forces by eps kn L
    con = b.contacts(0)
    folded = eps_tol(1e-12, 1, b.kn_np[0] * a.cell.max() / np.hypot(con["N"], con["T"]).mean())
    assert np.allclose(b.stress()[0], S1[0], rtol=0, atol=folded * np.abs(S1[0]).max()), \
        f"committed cell changed its stress: {b.stress()[0]} vs {S1[0]}"
    assert np.array_equal(b.stress()[1], S0[1]), "reverted cell is back at its committed state"
    assert np.allclose(b.H0_np[0], (np.eye(2) - 5e-4 * U22) @ a.H) and np.allclose(b.H0_np[1], c.H)


def test_float32_run_tracks_float64(tmp_path):
    """A separate process (Taichi's precision is fixed per process): bonded hexagon in f32."""
    import subprocess
    import sys

    from taichi_gem.packing.disks import write_packing

    pk = tmp_path / "hex.csv"
    write_packing(pk, hexagonal_packing(4, 4, 0.5))
    r = subprocess.run([sys.executable, "-m", "taichi_gem.cli", "rve", str(pk), "--precision",
                        "float32", "--cn", "1", "--ct", "1", "--strain", "1,0,0", "--to", "1e-4",
                        "--steps", "2", "--tol", "1e-4", "--out", str(tmp_path / "c.csv"),
                        "--tangent", str(tmp_path / "t.csv")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "precision=float32" in r.stdout
    C = np.loadtxt(tmp_path / "t.csv", delimiter=",")
    lam, mu = math.sqrt(3) / 4 * 15, math.sqrt(3) / 4 * 85
    assert abs(C[0, 0] - (lam + 2 * mu)) / (lam + 2 * mu) < 1e-5, C


def test_step_cap_limits_each_disk(ti_runtime):
    """add_clamped caps translation and r*rotation at frac * r, leaves small steps alone."""
    from taichi_gem.cell.kernels import krylov as kk

    b = batch_of([jammed_hex(4, 4, seed=19)])
    n = b.n
    dx = np.zeros((n, 3))
    dx[0] = [3.0, 4.0, -2.0]  # far beyond 0.05 r
    dx[1] = [1e-4, -2e-4, 1e-4]  # well inside
    b.work["x"].from_numpy(dx)
    b.du.fill(0)
    b.set_active(np.ones(1, np.int32))
    kk.add_clamped(b.d_cell, b.active, b.r, 0.05, b.work["x"], b.du, b.serial)
    du = b.du.to_numpy()
    cap = 0.05 * b.r_np[0]
    assert np.allclose(du[0], [0.6 * cap, 0.8 * cap, -cap], rtol=1e-12), du[0]
    assert np.array_equal(du[1], dx[1].astype(b.npf)) and np.all(du[2:] == 0)


# ------------------------------------------------------------------ relaxation fallback
def _shaken(b, cell, amplitude, seed):
    """Set the trial du of one cell to random motions up to amplitude * r (mm)."""
    sl = b.cell_slice(cell)
    r = b.r.to_numpy()[sl].astype(np.float64)
    du = b.du.to_numpy()
    du[sl] = amplitude * r[:, None] * np.random.default_rng(seed).uniform(-1, 1, (len(r), 3))
    b.du.from_numpy(du)
    return sl


def test_relaxation_settles_a_shaken_cell_and_newton_finishes(ti_runtime, monkeypatch):
    """The pseudo-dynamic fallback (taichi_gem/cell/relax.py): every disk of the converged
    200-disk cell shaken by up to 0.2 % of its radius (below its contact overlaps; residual
    2.3x the mean contact force; FIRE settles 7 of 8 such shakes within 3000 steps, 5 of 8
    at 0.3 %, 2 of 8 at 0.5 %: docs/decisions/fire-mass-floor.md);
    FIRE brings the largest residual below 1e-3 of the mean contact force, the Newton
    iteration then reaches tol_eq; the result is the same bitwise alone and in a batch
    with a different cell, and with the FIRE steps run by the host loop or in chunks of
    one launch per cell (backend.CELL_LOOPS)."""
    from taichi_gem.cell import solver
    from taichi_gem.runtime import backend
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.relax import relax
    from taichi_gem.packing.generate import default_packing_path

    pk = read_packing(default_packing_path())
    out = []
    for per_cell, packs, c in ((False, [pk], 0), (False, [jammed_hex(4, 4, seed=3), pk], 1),
                               (True, [pk], 0), (True, [jammed_hex(4, 4, seed=3), pk], 1)):
        monkeypatch.setattr(backend, "CELL_LOOPS", per_cell)
        b = equilibrated(packs, ContactParams(50, 35, 25), SolverSettings())
        contacts.set_step(b, np.zeros((2, 2)), np.ones(b.C, bool))
        sl = _shaken(b, c, 0.002, seed=7)
        cells = np.zeros(b.C, bool)
        cells[c] = True
        contacts.update_contacts(b, cells)
        before, _ = contacts.residual_ratios(b, cells)
        steps = relax(b, cells, 1e-3, 3000)
        after, bad = contacts.residual_ratios(b, cells)
        assert before[c] > 0.1 and not bad[c], f"shaken residual ratio {before[c]}"
        assert after[c] <= 1e-3 and steps[c] < 3000, (
            f"relaxation left ratio {after[c]:.3g} after {steps[c]} steps")
        rep = solver.equilibrate(b, cells)
        assert rep.converged[c], f"Newton after relaxation: {rep.residual[c]:.3g}"
        out.append((steps[c], b.du.to_numpy()[sl].copy(), b.stress_voigt()[c]))
    for k in (1, 2, 3):
        assert out[0][0] == out[k][0], f"relaxation steps depend on the batch or form ({k})"
        assert np.array_equal(out[0][1], out[k][1]) and np.array_equal(out[0][2], out[k][2]), k


def test_stalled_cell_within_tol_stall_is_accepted_and_flagged(ti_runtime):
    """A cell out of iterations is converged-with-a-flag (ERR_LOOSE) when its residual
    ratio is within tol_stall, failed otherwise; the flag is cleared by the next solve."""
    from taichi_gem.runtime.errors import ERR_LOOSE, ERR_NOT_CONVERGED

    pk = jammed_hex(4, 4, seed=3)
    # float32: a tol_stall above 100 eps kn L of the mean force (3.6e-3 on this cell) gives
    # the cell the stress-free allowance (solver.rounding_allowance), which the affine trial
    # already meets: the default 1e-3 there
    for tol_stall, ok in ((tol(1.0, 1e-3), True), (1e-8, False)):
        st = SolverSettings(max_newton=1, max_relax=0, tol_stall=tol_stall)
        b = equilibrated([pk], ContactParams(50, 35, 25), SolverSettings())
        b.settings = st
        rep = cell_solver.solve_step(b, np.diag([0.0, -2e-3]))
        assert rep.converged[0] == ok and rep.residual[0] > st.tol_eq, rep
        assert bool(rep.error[0] & ERR_LOOSE) == ok
        assert bool(rep.error[0] & ERR_NOT_CONVERGED) != ok
        b.revert()
    b.settings = SolverSettings()
    rep = cell_solver.solve_step(b, np.diag([0.0, -2e-3]))
    assert rep.converged[0] and rep.error[0] == 0, rep.error
