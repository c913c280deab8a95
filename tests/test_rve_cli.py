"""The ``taichi-gem rve`` contract: file formats, the first row, the tangent file, and
one-line errors for bad input (run in-process through taichi_gem.cli.main.main)."""

import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import eps_tol, tol
from taichi_gem.cli.main import main
from taichi_gem.packing.disks import hexagonal_packing, write_packing
from taichi_gem.cell.rve import COLUMNS
from taichi_gem.cell import solver as cell_solver

SHIPPED = None


@pytest.fixture(scope="module")
def shipped():
    from taichi_gem.packing.generate import default_packing_path

    return str(default_packing_path())


def read_curve(path):
    lines = open(path).read().strip().splitlines()
    assert lines[0] == ",".join(COLUMNS), f"header {lines[0]!r}"
    return np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])


def test_rve_curve_and_tangent(ti_runtime, tmp_path, shipped):
    out, tan = tmp_path / "c.csv", tmp_path / "t.csv"
    rc = main(["rve", shipped, "--kn", "50", "--kt", "35", "--phi", "25", "--strain", "0,-1,0",
               "--to", "0.002", "--steps", "4", "--out", str(out), "--tangent", str(tan)])
    assert rc == 0
    rows = read_curve(out)
    assert rows.shape == (5, len(COLUMNS)), rows.shape
    assert rows[0, 0] == 0.0 and np.all(rows[0, 1:4] == 0.0), "first row is the initial state"
    assert rows[0, 4] == pytest.approx(-0.2, rel=2e-2) and rows[0, 5] == pytest.approx(-0.2, rel=2e-2), \
        f"initial stress {rows[0, 4:7]} should be the packing's -0.2 MPa"
    assert np.allclose(rows[:, 0], np.linspace(0, 0.002, 5)) and np.allclose(rows[:, 2], -rows[:, 0])
    assert np.all(np.diff(rows[:, 5]) < 0), f"S22 must grow in compression: {rows[:, 5]}"
    # float32: each row to the bound it reports (the float32 floor)
    bound = tol(1e-8 + 1e-9, rows[:, COLUMNS.index("tolerance")])
    assert np.all(rows[:, 8] <= bound), "every row converged"
    C = np.loadtxt(tan, delimiter=",")
    assert C.shape == (3, 3)
    # the first increment follows the initial tangent to first order
    dS = rows[1, 4:7] - rows[0, 4:7]
    pred = C @ np.array([0.0, -0.0005, 0.0])
    assert np.abs(dS - pred).max() < 0.1 * np.abs(pred).max(), f"{dS} vs tangent prediction {pred}"


def test_rve_bonded_hexagonal_matches_closed_form(ti_runtime, tmp_path):
    pk = tmp_path / "hex.csv"
    write_packing(pk, hexagonal_packing(4, 4, 0.5))
    out, tan = tmp_path / "c.csv", tmp_path / "t.csv"
    rc = main(["rve", str(pk), "--kn", "50", "--kt", "35", "--cn", "1", "--ct", "1",
               "--strain", "1,0,0", "--to", "1e-6", "--steps", "1", "--out", str(out),
               "--tangent", str(tan)])
    assert rc == 0
    C = np.loadtxt(tan, delimiter=",")
    lam, mu = math.sqrt(3) / 4 * 15, math.sqrt(3) / 4 * 85
    # float32: the affine lattice condenses nothing, C is its rounding only
    rel = eps_tol(1e-8, 10)
    assert C[0, 0] == pytest.approx(lam + 2 * mu, rel=rel) and C[2, 2] == pytest.approx(mu, rel=rel)
    # float32: the strain 1e-6 moves the branch vectors by 1e-6 of their length, which
    # float32 resolves to eps: the stress to eps / 1e-6 (12 %)
    assert read_curve(out)[1, 4] == pytest.approx((lam + 2 * mu) * 1e-6,
                                                  rel=eps_tol(1e-5, 1, 1 / 1e-6))


@pytest.mark.parametrize("args,needle", [
    (["missing.csv"], "no such packing file"),
    (["{hex}", "--kn", "-5"], "kn"),
    (["{hex}", "--phi", "95"], "friction angle"),
    (["{hex}", "--strain", "1,0"], "E11,E22,E12"),
    (["{hex}", "--steps", "0"], "steps"),
    (["{bad}"], "overlap"),
    (["{hex}", "--bogus", "1"], "unrecognized arguments"),
])
def test_bad_input_gets_one_line_error(ti_runtime, tmp_path, capsys, args, needle):
    hexp = tmp_path / "hex.csv"
    write_packing(hexp, hexagonal_packing(4, 4, 0.5))
    bad = tmp_path / "bad.csv"
    bad.write_text("# cell 4 4\nx,y,r\n1,1,0.5\n1.2,1,0.5\n")
    argv = ["rve"] + [a.format(hex=hexp, bad=bad) for a in args]
    if "--strain" not in args:
        argv += ["--strain", "1,0,0"]
    argv += ["--to", "0.001", "--out", str(tmp_path / "o.csv")]
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"exit {rc}"
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err


def test_console_script_runs_without_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "taichi_gem.cli", "rve", str(tmp_path / "nope.csv"),
                        "--strain", "1,0,0", "--to", "1e-3", "--out", str(tmp_path / "o.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "no such packing file" in r.stderr


def test_a_compressive_strain_may_be_written_with_a_leading_minus():
    """``--strain -1,0,0`` (what a user types for compression) is the value of --strain,
    not an unknown option."""
    from taichi_gem.cli.main import _glue_negative_values, build_parser

    argv = _glue_negative_values(["rve", "p.csv", "--strain", "-1,0,-.5", "--to", "0.01",
                                  "--steps", "2", "--out", "c.csv"])
    args = build_parser().parse_args(argv)
    assert args.strain == "-1,0,-.5" and args.xi == 0.01
    assert _glue_negative_values(["rve", "--strain", "-x"]) == ["rve", "--strain", "-x"]


def test_isotropic_compression_keeps_the_assembly_and_reaches_the_pressure(ti_runtime):
    """The shipped 0.2 MPa cell compressed to 0.3 MPa, frictionless: the
    pressure is met to the tolerance, the radii and disk order are kept (the same
    assembly), the cell shrank by the strain reported, and a batch built from the written
    packing re-equilibrates under the frictional law to S11 = S22 = -0.3 MPa within the
    tolerance (frictionless: there is no tangential history to lose)."""
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.generate import default_packing_path
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.rve import compress_isotropically

    pk = read_packing(default_packing_path())
    law = ContactParams(kn=50.0, kt=35.0, phi_deg=25.0)
    out, rep = compress_isotropically(pk, 0.3, ContactParams(kn=50.0, kt=35.0, phi_deg=0.0),
                                      tol=2e-3)
    assert abs(rep["pressure"] - 0.3) <= 2e-3 * 0.3 and max(rep["strain"]) < 0, rep
    assert rep["deviator"] <= 2e-3, rep
    assert np.array_equal(out.r, pk.r)
    np.testing.assert_allclose(out.cell, pk.cell * (1 + np.array(rep["strain"])), rtol=1e-12)
    assert np.all((out.x >= 0) & (out.x < out.cell)), "positions wrapped into the cell"
    b = CellBatch([out], law, SolverSettings())
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    S = b.stress()[0]
    assert np.abs(np.diag(S) + 0.3).max() <= 2e-3 * 0.3, S
    with pytest.raises(ValueError, match="pressure must be > 0"):
        compress_isotropically(pk, 0.0, law)


def test_backend_flags_default_to_the_process_runtime(monkeypatch):
    """Without --arch / --precision a command runs on the backend the process already
    has (so a script or a float32 test session can call main), else on cpu / float64."""
    from types import SimpleNamespace

    from taichi_gem.runtime import backend
    from taichi_gem.cli.main import fill_backend_defaults

    monkeypatch.setattr(backend, "_runtime", None)
    a = SimpleNamespace(arch=None, precision=None)
    fill_backend_defaults(a)
    assert (a.arch, a.precision) == ("cpu", "float64")
    monkeypatch.setattr(backend, "_runtime", backend.Runtime("cpu", "float32", "x64"))
    a = SimpleNamespace(arch=None, precision=None)
    fill_backend_defaults(a)
    assert (a.arch, a.precision) == ("cpu", "float32")
    a = SimpleNamespace(arch="cuda", precision="float64")  # given flags win
    fill_backend_defaults(a)
    assert (a.arch, a.precision) == ("cuda", "float64")
