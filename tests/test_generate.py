"""Packing generation: stress and balance against numpy oracles, invariants, errors, CLI.

Kinds of truth: closed form (hexagonal lattice through ``measure``), brute-force O(N^2)
oracles over periodic images (stress, net forces, contacts), invariants (determinism,
batch independence, both kernel layouts), regression on the shipped packings.
"""

import math
import os
import re

import numpy as np
import pytest
from conftest import tol

from taichi_gem.packing import generate as gen
from taichi_gem.packing.disks import Packing, hexagonal_packing, read_packing, write_packing
from taichi_gem.packing.grading import DEFAULT_GRADING, Grading, GradingError, diameters

P, KN = 0.2, 50.0

# stopping tolerance on stress and force balance (float32 cannot balance forces to 1e-4)
TOL = tol(1e-4, 1e-3)
STOP = dict(tol_pressure=TOL, tol_force=TOL)
# small packings: loose shape tolerances keep test time low; the defaults are exercised
# by the CLI test and the shipped files
FAST = dict(STOP, tol_shear=0.05, tol_aspect=0.05)


def brute_force(packing, kn):
    """Stress (2, 2) MPa, net forces (n, 2) N and contact count, O(N^2) over all images."""
    x, r, L = packing.x, packing.r, packing.cell
    n = packing.n
    K = np.ceil(2.0 * r.max() / L).astype(int) + 1
    W = np.zeros((2, 2))
    F = np.zeros((n, 2))
    pairs = 0
    for k1 in range(-K[0], K[0] + 1):
        for k2 in range(-K[1], K[1] + 1):
            l = x[None, :, :] + np.array([k1 * L[0], k2 * L[1]]) - x[:, None, :]  # i -> j + k
            d = np.linalg.norm(l, axis=2)
            delta = r[:, None] + r[None, :] - d
            on = delta > 0
            if k1 == 0 and k2 == 0:
                np.fill_diagonal(on, False)
            N = np.where(on, kn * delta, 0.0)
            nrm = l / np.where(d > 0, d, 1.0)[:, :, None]
            W += 0.5 * np.einsum("ij,ij,ija,ijb->ab", N, d, nrm, nrm)  # ordered pairs: twice
            F -= np.einsum("ij,ija->ia", N, nrm)
            pairs += int(on.sum())
    return -W / packing.area, F, pairs // 2


@pytest.fixture(scope="module")
def small(ti_runtime):
    """A 64-disk packing at p = 0.2 MPa (generated once for several tests)."""
    return gen.generate(64, P, KN, seed=3, tol_aspect=0.05, **STOP)


def test_small_packing_meets_pressure_and_balance(small):
    pk, rep = small
    assert pk.n == 64
    assert rep.pressure_error <= 1e-2, f"pressure error {rep.pressure_error:.3e}"
    assert rep.stress_error <= TOL, f"max |Sigma_aa + p|/p = {rep.stress_error:.3e}"
    assert rep.unbalanced_force_ratio <= TOL, f"unbalanced ratio {rep.unbalanced_force_ratio:.3e}"
    assert rep.shear_ratio <= 1e-2, f"|Sigma12|/p = {rep.shear_ratio:.3e}"
    assert 3.5 < rep.coordination < 5.0, f"coordination {rep.coordination}"
    assert 0.1 < rep.void_ratio < 0.3, f"void ratio {rep.void_ratio}"
    assert np.all((pk.x >= 0) & (pk.x <= pk.cell)), "centres not wrapped into the cell"


def test_stress_from_file_matches_brute_force(small, tmp_path):
    pk, rep = small
    path = write_packing(tmp_path / "p.csv", pk, **rep.as_meta())
    back = read_packing(path)
    sigma, F, ncontacts = brute_force(back, KN)
    err = np.abs(sigma + P * np.eye(2)).max() / P
    assert err <= 1e-2, f"Sigma = {sigma.tolist()} MPa, not -{P} I within 1% (max err {err:.2e})"
    assert abs(sigma[0, 0] - sigma[1, 1]) / P <= 1e-2, f"anisotropic Sigma {sigma.tolist()}"
    assert abs(sigma[0, 1] - sigma[1, 0]) <= 1e-12, f"Sigma not symmetric {sigma.tolist()}"
    assert np.isclose(sigma[0, 1], rep.sigma[2], rtol=1e-9, atol=1e-12), (sigma, rep.sigma)
    mean_n = -np.trace(sigma) * back.area  # sum N|l|
    ratio = np.linalg.norm(F, axis=1).max() / (mean_n / max(ncontacts, 1))
    assert ratio < 1e-2, f"max net force / mean N|l| = {ratio:.2e}"
    i, j, l = gen.find_contacts(back)
    n_fast = int(np.count_nonzero(back.r[i] + back.r[j] - np.linalg.norm(l, axis=1) > 0))
    assert n_fast == ncontacts == rep.n_contacts, (
        f"contacts: find_contacts {n_fast}, brute force {ncontacts}, report {rep.n_contacts}")


def test_measure_on_overlapping_hexagonal_lattice_closed_form():
    a = 1.0  # centre spacing, mm
    hexa = hexagonal_packing(6, 4, radius=a / 2)
    delta = 1e-3
    pk = Packing(hexa.x, hexa.r + delta / 2, hexa.cell)
    rep = gen.measure(pk, KN)
    p_exact = math.sqrt(3.0) * KN * delta / a  # 6 contacts, sum n(x)n over 3 directions = 3/2 I
    assert rep.pressure == pytest.approx(p_exact, rel=1e-6), (rep.pressure, p_exact)
    assert rep.sigma[0] == pytest.approx(rep.sigma[1], rel=1e-9), rep.sigma
    assert abs(rep.sigma[2]) < 1e-9 * p_exact, rep.sigma
    assert rep.coordination == pytest.approx(6.0), rep.coordination
    assert rep.rattler_fraction == 0.0 and rep.n_contacts == 3 * pk.n, rep
    assert rep.unbalanced_force_ratio < 1e-9, rep.unbalanced_force_ratio
    assert abs(rep.fabric_anisotropy) < 1e-9, rep.fabric_anisotropy


def test_find_contacts_in_a_cell_smaller_than_the_cutoff():
    # two disks in a cell narrower than a diameter: contacts with their own images
    pk = Packing(np.array([[0.2, 0.3], [0.7, 1.1]]), np.array([0.5, 0.45]), np.array([0.9, 1.6]))
    i, j, l = gen.find_contacts(pk)
    d = np.linalg.norm(l, axis=1)
    n_fast = int(np.count_nonzero(pk.r[i] + pk.r[j] - d > 0))
    _, _, n_brute = brute_force(pk, KN)
    assert n_fast == n_brute and n_brute > 0, (n_fast, n_brute)


def test_shipped_reference_a100_is_isotropic():
    path = gen.reference_packing_path()
    pk = read_packing(path)
    assert pk.n == 1600, pk.n
    rep = gen.measure(pk, KN, P)  # scipy contacts, independent of the kernels
    assert rep.stress_error <= 1e-3, f"max |Sigma_aa + p|/p = {rep.stress_error:.2e}"
    assert rep.shear_ratio <= 1e-2, f"|Sigma12|/p = {rep.shear_ratio:.2e}"
    assert rep.unbalanced_force_ratio <= 1e-3, rep.unbalanced_force_ratio
    assert rep.fabric_anisotropy <= 0.02, f"fabric Pi1/Pi2 - 1 = {rep.fabric_anisotropy:.4f}"
    assert abs(pk.cell[1] / pk.cell[0] - 1) <= 0.02, f"A100 not square: {pk.cell}"


def test_shipped_rve200():
    path = gen.default_packing_path()
    pk = read_packing(path)
    assert 180 <= pk.n <= 220, pk.n
    assert pk.meta.get("seed") == "1" and float(pk.meta["pressure_MPa"]) == P, pk.meta
    rep = gen.measure(pk, float(pk.meta["kn_N_per_mm"]), P)
    assert rep.pressure_error <= 1e-3, rep.pressure_error
    assert rep.shear_ratio <= 1e-2, rep.shear_ratio
    assert rep.unbalanced_force_ratio <= 1e-3, rep.unbalanced_force_ratio
    assert float(pk.meta["void_ratio"]) == pytest.approx(pk.void_ratio(), abs=1e-6)


def test_overflowing_lists_and_bins_start_again_to_the_same_packing(ti_runtime, monkeypatch):
    """Neighbour lists and bins too small for the packing: the kernels set ERR_OVERFLOW and
    ERR_BIN_OVERFLOW (the one vocabulary of taichi_gem.runtime.errors), the batch starts
    again with doubled slots, and the packing is the one of ample slots, to the bit."""
    from taichi_gem.runtime import errors

    kw = dict(FAST, max_attempts=50)
    ample = gen.generate(40, P, KN, seed=5, **kw)[0]
    seen = []
    real = gen._Overflow.__init__

    def record(self, bits):
        seen.append(bits)
        real(self, bits)

    monkeypatch.setattr(gen._Overflow, "__init__", record)
    monkeypatch.setattr(gen, "FIRST_NEIGHBOUR_SLOTS", 2)
    monkeypatch.setattr(gen, "FIRST_BIN_SLOTS", 1)
    tight = gen.generate(40, P, KN, seed=5, **kw)[0]
    assert any(b & errors.ERR_OVERFLOW for b in seen), seen
    assert any(b & errors.ERR_BIN_OVERFLOW for b in seen), seen
    assert not any(b & ~(errors.ERR_OVERFLOW | errors.ERR_BIN_OVERFLOW) for b in seen), seen
    assert np.array_equal(tight.x, ample.x) and np.array_equal(tight.cell, ample.cell)


def test_same_seed_same_packing(ti_runtime):
    kw = dict(FAST, max_attempts=50)
    a = gen.generate(40, P, KN, seed=5, **kw)[0]
    b = gen.generate(40, P, KN, seed=5, **kw)[0]
    assert np.array_equal(a.x, b.x) and np.array_equal(a.r, b.r) and np.array_equal(a.cell, b.cell)
    d = gen.generate(40, P, KN, seed=6, **kw)[0]
    assert not np.array_equal(a.r, d.r), "different seeds gave the same sizes"
    assert np.abs(a.x[:5] - d.x[:5]).max() > 1e-3, "different seeds gave the same positions"


def test_a_cell_gives_the_same_packing_alone_or_in_a_batch(ti_runtime):
    # eight 200-disk cells restarting and converging at different times (default criteria)
    batch = gen.generate_batch([gen.PackingSpec(200, seed=s) for s in range(1, 9)], **STOP)
    for seed in (3, 4):
        pk, rep = gen.generate(200, seed=seed, **STOP)
        pb, rb = batch[seed - 1]
        assert np.array_equal(pk.x, pb.x) and np.array_equal(pk.cell, pb.cell), (
            f"seed {seed}: alone {rep.iterations} iterations / {rep.attempts} attempts, "
            f"in batch {rb.iterations} / {rb.attempts}")
        assert rep.iterations == rb.iterations


def test_flat_and_per_cell_layouts_agree(ti_runtime):
    kw = dict(STOP, tol_shear=math.inf, tol_aspect=math.inf, max_attempts=1)
    specs = [gen.PackingSpec(24, seed=7), gen.PackingSpec(30, seed=8, aspect=1.5)]
    cells = gen.generate_batch(specs, mode="cells", **kw)
    flat = gen.generate_batch(specs, mode="flat", **kw)
    for (p1, r1), (p2, r2) in zip(cells, flat):
        assert np.array_equal(p1.x, p2.x) and np.array_equal(p1.cell, p2.cell), (
            f"layouts differ: max |dx| = {np.abs(p1.x - p2.x).max():.3e}")
        assert r1.iterations == r2.iterations, (r1.iterations, r2.iterations)


def test_aspect_two_cell(ti_runtime):
    pk, rep = gen.generate(60, P, KN, seed=2, aspect=2.0, **FAST)
    asp = pk.cell[1] / pk.cell[0]
    assert abs(asp / 2.0 - 1) <= FAST["tol_aspect"], f"aspect {asp:.4f}"
    assert rep.stress_error <= TOL, rep.stress_error


def test_subcells_keep_the_void_ratio(ti_runtime):
    ref = read_packing(gen.reference_packing_path())
    e_ref = ref.void_ratio()
    res = gen.subcell_batch(ref, [gen.SubcellSpec(0.4, 1.0), gen.SubcellSpec(0.4, 2.0)], P, KN,
                            **STOP)
    for (pk, rep), asp in zip(res, (1.0, 2.0)):
        assert abs(rep.void_ratio / e_ref - 1) <= 0.02, (
            f"aspect {asp}: void ratio {rep.void_ratio:.4f} vs reference {e_ref:.4f}")
        assert rep.stress_error <= TOL and rep.unbalanced_force_ratio <= TOL, rep
        assert abs((pk.cell[1] / pk.cell[0]) / asp - 1) <= 0.02, pk.cell
        lam = pk.cell.sum() / ref.cell.sum()
        assert abs(lam - 0.4) < 0.02, f"lambda after re-equilibration {lam:.4f}"
        assert pk.meta["lambda"] == "0.4", pk.meta
    n_a = res[0][0].n
    assert 0.12 * ref.n < n_a < 0.2 * ref.n, f"A040 has {n_a} disks"


def test_cut_window_keeps_the_reference_disks():
    ref = read_packing(gen.reference_packing_path())
    win = gen.cut_window(ref, 0.4, 2.0, origin=(3.0, 5.0))
    L = gen.window_lengths(ref, 0.4, 2.0)
    assert np.allclose(win.cell, L) and L[1] == pytest.approx(2 * L[0])
    assert L.sum() == pytest.approx(0.4 * ref.cell.sum())
    u = np.mod(ref.x - [3.0, 5.0], ref.cell)
    inside = (u[:, 0] < L[0]) & (u[:, 1] < L[1])
    assert win.n == np.count_nonzero(inside), (win.n, np.count_nonzero(inside))
    assert np.allclose(np.sort(win.r), np.sort(ref.r[inside]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(n=1), "n must be"),
    (dict(n=10, pressure=0.0), "pressure must be positive"),
    (dict(n=10, pressure=-0.2), "pressure must be positive"),
    (dict(n=10, kn=0.0), "kn must be positive"),
    (dict(n=10, aspect=0.0), "aspect must be positive"),
    (dict(n=10, sizes=[1.0, 1.0]), "got 2 diameters for n = 10"),
])
def test_bad_generate_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gen.generate(**kwargs)


@pytest.mark.parametrize("lam, aspect, match", [
    (0.0, 1.0, r"lambda must lie in \(0, 1\]"),
    (1.5, 1.0, r"lambda must lie in \(0, 1\]"),
    (0.4, 0.0, "aspect must be positive"),
    (0.9, 2.0, "does not fit"),
    (0.01, 1.0, "a sub-cell needs at least 2"),
])
def test_bad_subcell_arguments(lam, aspect, match):
    ref = read_packing(gen.default_packing_path())
    with pytest.raises(ValueError, match=match):
        gen.subcell(ref, lam, aspect)


def test_unconverged_packing_is_refused(ti_runtime):
    with pytest.raises(gen.ConvergenceError, match="not done.*FIRE iterations"):
        gen.generate(30, P, KN, seed=1, max_iter=50, **STOP)


def test_grading_sampling_reproduces_the_median(tmp_path):
    csv = tmp_path / "grading.csv"
    csv.write_text("# a made-up sand\ndiameter_mm,percent_passing\n1.4,100\n1.1,75\n0.9,30\n0.7,0\n")
    g = Grading.from_csv(csv)
    assert g.diameter_mm == (0.7, 0.9, 1.1, 1.4), g.diameter_mm
    d50 = g.median()
    assert 0.9 < d50 < 1.1, d50
    d, label = diameters(40000, csv, np.random.default_rng(1))
    assert label == "grading.csv"
    assert np.median(d) == pytest.approx(d50, rel=1e-2), (np.median(d), d50)
    assert np.mean(d < 0.9) == pytest.approx(0.30, abs=0.01), np.mean(d < 0.9)
    assert d.min() >= 0.7 and d.max() <= 1.4
    dd, _ = diameters(40000, None, np.random.default_rng(1))
    assert np.median(dd) == pytest.approx(DEFAULT_GRADING.median(), rel=1e-2)
    assert DEFAULT_GRADING.median() == pytest.approx(0.7 * math.sqrt(2.0), rel=1e-12)


@pytest.mark.parametrize("text, match", [
    ("diameter_mm,percent_passing\n0.7,0\n0.9,60\n1.1,40\n1.4,100\n", "not monotone"),
    ("size,passing\n0.7,0\n1.4,100\n", "header must name columns"),
    ("diameter_mm,percent_passing\n0.7,10\n1.4,100\n", "run from 0 to 100"),
    ("diameter_mm,percent_passing\n0.7,0\n0.7,50\n1.4,100\n", "repeated"),
    ("diameter_mm,percent_passing\n0.7,0\n1.4,abc\n", "non-numeric"),
])
def test_bad_grading_files(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(GradingError, match=match):
        Grading.from_csv(path)


def _cli_flags():
    return ["--arch", os.environ.get("TAICHI_GEM_ARCH", "cpu"),
            "--precision", os.environ.get("TAICHI_GEM_PRECISION", "float64")]


def test_cli_writes_a_readable_deterministic_file(ti_runtime, tmp_path, capsys):
    from taichi_gem.cli.main import main

    outs = [tmp_path / "a.csv", tmp_path / "b.csv"]
    for out in outs:
        rc = main(["pack", *_cli_flags(), "--n", "24", "--seed", "2", "--pressure", "0.2",
                   "--kn", "50", "--out", str(out), "--no-progress",
                   "--tol-pressure", str(TOL), "--tol-force", str(TOL)])
        assert rc == 0
    printed = capsys.readouterr().out
    assert "void ratio" in printed and "wrote" in printed, printed
    assert outs[0].read_bytes() == outs[1].read_bytes(), "same seed gave different files"
    pk = read_packing(outs[0])
    assert pk.n == 24
    for key in ("pressure_MPa", "kn_N_per_mm", "seed", "void_ratio", "coordination",
                "rattler_fraction", "unbalanced_force_ratio", "sizes"):
        assert key in pk.meta, f"metadata {key} missing: {sorted(pk.meta)}"
    assert pk.meta["seed"] == "2"
    assert float(pk.meta["void_ratio"]) == pytest.approx(pk.void_ratio(), abs=1e-6)
    rep = gen.measure(pk, 50.0, 0.2)
    assert rep.stress_error <= 1e-3 and rep.shear_ratio <= 1e-2, rep


@pytest.mark.parametrize("argv, match", [
    (["--n", "1", "--out", "x.csv"], "--n must be >= 2"),
    (["--n", "10"], "--out FILE is required"),
    (["--n", "10", "--pressure", "0", "--out", "x.csv"], "--pressure must be positive"),
    (["--n", "10", "--kn", "-5", "--out", "x.csv"], "--kn must be positive"),
    (["--from", "ref.csv", "--lambda", "1.5", "--out", "x.csv"], r"--lambda must lie in \(0, 1\]"),
    (["--from", "ref.csv", "--out", "x.csv"], "--from needs --lambda"),
    (["--out", "x.csv"], "exactly one of --n"),
])
def test_cli_bad_arguments(argv, match, capsys):
    from taichi_gem.cli.main import main

    assert main(["pack", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("taichi-gem pack: error:") and len(err.splitlines()) == 1, err
    assert re.search(match, err), err
