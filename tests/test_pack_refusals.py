"""``taichi-gem pack`` refuses, before any FIRE iteration, what no packing can reach.

Kinds of truth: the overlap estimate against the shipped packings (measured in numpy), and
refusals that must come before the work (the FIRE batch is replaced by a trap: building it
fails the test).
"""

import os
import re

import numpy as np
import pytest

from taichi_gem.cli.main import main
from taichi_gem.packing import generate as gen
from taichi_gem.packing.disks import read_packing

EPS64, EPS32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)


def _flags():
    return ["--arch", os.environ.get("TAICHI_GEM_ARCH", "cpu"),
            "--precision", os.environ.get("TAICHI_GEM_PRECISION", "float64")]


@pytest.fixture
def no_fire(monkeypatch):
    """Building a FIRE batch fails the test: a refusal must come before the work."""
    def trap(*args, **kwargs):
        pytest.fail("the FIRE batch was built: the refusal came after the work started")

    monkeypatch.setattr(gen, "_Batch", trap)


def _one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("taichi-gem pack: error:") and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("path", [gen.default_packing_path(), gen.reference_packing_path()])
def test_mean_overlap_estimate_matches_the_shipped_packings(path):
    """(34) with z = 4, phi = 0.85 gives the measured mean overlap of the shipped packings
    (0.2 MPa, kn = 50) to within 20 %."""
    pk = read_packing(path)
    rep = gen.measure(pk, 50.0, 0.2)
    measured = rep.mean_contact_force / 50.0
    est = gen.mean_overlap(pk.r, 0.2, 50.0)
    assert abs(est / measured - 1.0) < 0.2, (est, measured)
    L = gen.jammed_lengths(pk.r, pk.cell[1] / pk.cell[0])
    assert np.allclose(L, pk.cell, rtol=0.03), (L, pk.cell)


def test_overlap_limit_is_a_quarter_of_the_smallest_radius():
    r = np.array([0.35, 0.5, 0.7])
    L = np.array([10.0, 10.0])
    p_max = 0.25 * 0.35 / gen.mean_overlap(r, 1.0, 50.0)  # mean_overlap is linear in p
    gen.check_reachable(r, L, 0.99 * p_max, 50.0, EPS64, 1e-4)
    with pytest.raises(ValueError, match=r"above the limit 0\.25 x the smallest radius"):
        gen.check_reachable(r, L, 1.01 * p_max, 50.0, EPS64, 1e-4)


def test_float32_resolution_floor():
    """float32 positions (fractions of L) resolve 0.2 MPa overlaps to ~2e-4 of themselves in
    a 50-disk cell: a stopping tolerance of 1e-4 is refused, 1e-3 is not."""
    r = np.full(50, 0.5)
    L = gen.jammed_lengths(r, 1.0)
    gen.check_reachable(r, L, 0.2, 50.0, EPS32, 1e-3)
    gen.check_reachable(r, L, 0.2, 50.0, EPS64, 1e-4)
    with pytest.raises(ValueError, match=r"resolve only to .* above the stopping tolerance 0\.0001"):
        gen.check_reachable(r, L, 0.2, 50.0, EPS32, 1e-4)


@pytest.mark.parametrize("argv, needle", [
    (["--pressure", "1e9"], r"pressure 1e\+09 MPa needs a mean contact overlap of [0-9.e+]+ mm "
                            r"at kn = 50 N/mm, above the limit 0\.25 x the smallest radius = "
                            r"[0-9.]+ mm"),
    (["--pressure", "5"], r"above the limit 0\.25 x the smallest radius"),
    (["--pressure", "1e-12"], r"pressure 1e-12 MPa .* resolve only to"),
    (["--aspect", "1e-6"], r"narrower than its largest disk"),
])
def test_pack_refuses_unreachable_packings_before_the_work(ti_runtime, no_fire, tmp_path,
                                                           capsys, argv, needle):
    out = tmp_path / "p.csv"
    assert main(["pack", *_flags(), "--n", "50", "--no-progress", "--out", str(out), *argv]) == 2
    assert re.search(needle, _one_line(capsys))
    assert not out.exists()


def test_subcell_at_an_unreachable_pressure_is_refused(ti_runtime, no_fire, tmp_path, capsys):
    ref = str(gen.default_packing_path())
    assert main(["pack", *_flags(), "--from", ref, "--lambda", "0.6", "--pressure", "100",
                 "--no-progress", "--out", str(tmp_path / "s.csv")]) == 2
    assert "above the limit" in _one_line(capsys)


@pytest.mark.parametrize("argv, needle", [
    (["--n", "2000000000"], r"--n must be >= 2 and <= 10000000"),
    (["--n", "50", "--max-iter", "1000000000000"], r"--max-iter must be <= 2147483647"),
    (["--n", "50", "--pressure", "-1"], r"--pressure must be positive"),
    (["--n", "50", "--pressure", "nan"], r"--pressure must be positive"),
    (["--n", "50", "--pressure", "inf"], r"--pressure must be positive"),
    (["--n", "50", "--kn", "0"], r"--kn must be positive"),
    (["--n", "50", "--tol-pressure", "nan"], r"--tol-pressure must lie in \(0, 1\)"),
])
def test_nonsense_arguments_are_refused_before_taichi(monkeypatch, capsys, tmp_path, argv, needle):
    import taichi_gem

    monkeypatch.setattr(taichi_gem, "init", lambda *a, **k: pytest.fail("Taichi was started"))
    assert main(["pack", *argv, "--out", str(tmp_path / "p.csv")]) == 2
    assert re.search(needle, _one_line(capsys))


def test_out_that_is_a_folder_is_refused_before_taichi(monkeypatch, capsys, tmp_path):
    import taichi_gem

    monkeypatch.setattr(taichi_gem, "init", lambda *a, **k: pytest.fail("Taichi was started"))
    assert main(["pack", "--n", "50", "--out", str(tmp_path)]) == 2
    assert "is a folder" in _one_line(capsys)
    (tmp_path / "f").write_text("")
    assert main(["pack", "--n", "50", "--out", str(tmp_path / "f" / "p.csv")]) == 2
    assert "is a file, not a folder" in _one_line(capsys)


def test_generate_api_refuses_the_same(ti_runtime, no_fire):
    with pytest.raises(ValueError, match="above the limit"):
        gen.generate(50, 1e9, 50.0)
    with pytest.raises(ValueError, match="n must be <= 10000000"):
        gen.generate(10**8)
    with pytest.raises(ValueError, match="max_iter must be <="):
        gen.generate(50, max_iter=2**40)
