"""``taichi-gem rve``: paths that flip or collapse the cell are refused before the work, and
no row is written with a residual above the bound it was held to (float32 included).

Kinds of truth: closed form (det(I + xi D) of a path, the cell after k composed steps),
invariants (every row's residual within its tolerance), and float32 runs in a separate
process (Taichi's precision is fixed per process) checked on the residuals they report.
"""

import math
import re
import subprocess
import sys

import numpy as np
import pytest

from taichi_gem.cell.contacts import CellTooSmall
from taichi_gem.cell.params import ContactParams, SolverSettings
from taichi_gem.cell.rve import COLUMNS, check_path, run_rve
from taichi_gem.cli.main import main
from taichi_gem.packing.disks import hexagonal_packing, read_packing, write_packing
from taichi_gem.packing.generate import default_packing_path

pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
SHIPPED = str(default_packing_path())
RES, TOL = COLUMNS.index("residual"), COLUMNS.index("tolerance")


def _curve(path):
    lines = open(path).read().strip().splitlines()
    assert lines[0] == ",".join(COLUMNS), lines[0]
    return np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])


def _one_line(text, cmd="rve"):
    err = text.strip().splitlines()
    err = [ln for ln in err if not ln.startswith("[Taichi]")]
    assert len(err) == 1 and err[0].startswith(f"taichi-gem {cmd}: error:"), err
    return err[0]


# ------------------------------------------------------------------ item 2: flips, collapses

@pytest.mark.parametrize("args, needle", [
    # the three of issue 26: E22 = -1.5 in 4 steps, --to 1e6, --to 3 in one step
    (["--strain", "0,-1,0", "--to", "1.5", "--steps", "4"],
     r"step 1 of 4 \(xi = 0\.375\): the cell's area would be [0-9.]+ mm\^2, less than its "
     r"disks' own area [0-9.]+ mm\^2 \(solid fraction 1\.[0-9]+ > 1\)"),
    (["--strain", "0,-1,0", "--to", "1e6"],
     r"step 1 of 10 \(xi = 100000\) passes det\(I \+ E\) = 0 at xi = 1: the strain flips"),
    (["--strain", "0,-1,0", "--to", "3", "--steps", "1"],
     r"step 1 of 1 \(xi = 3\) passes det\(I \+ E\) = 0 at xi = 1"),
    # det(I + E) = (1 - xi)(1 - 2 xi) is positive at the end (xi = 1.5) but not on (0.5, 1)
    (["--strain", "-1,-2,0", "--to", "1.5", "--steps", "1"],
     r"passes det\(I \+ E\) = 0 at xi = 0\.5"),
    # the area grows 3.1 times, the height falls to 1.39 mm < 2 r_max + 0.2 r_mean
    (["--strain", "30,-0.9,0", "--to", "1", "--steps", "1"],
     r"step 1 of 1 \(xi = 1\): the cell would be 1\.3[0-9]* mm wide, narrower than "
     r"2 r_max \+ skin = 1\.5[0-9]* mm"),
])
def test_paths_that_flip_or_collapse_the_cell_are_refused_before_taichi(
        monkeypatch, tmp_path, capsys, args, needle):
    import taichi_gem

    monkeypatch.setattr(taichi_gem, "init", lambda *a, **k: pytest.fail("Taichi was started"))
    out = tmp_path / "c.csv"
    assert main(["rve", SHIPPED, *args, "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert re.search(needle, line), line
    assert not out.exists()


def test_the_first_failing_step_is_named():
    """Composed steps: the cell after k steps is (I + dxi D)^k H; the area limit (the disks'
    own area) is crossed at the first k with det(I + dxi D)^k < phi0."""
    pk = read_packing(SHIPPED)
    phi0 = math.pi * np.sum(pk.r ** 2) / pk.area
    D = np.diag([0.0, -1.0])
    dxi = 0.01
    k_limit = math.ceil(math.log(phi0) / math.log(1.0 - dxi))  # first k below phi0
    check_path(pk, D, dxi * (k_limit - 1), k_limit - 1, 0.2)  # stops just before: allowed
    with pytest.raises(ValueError, match=rf"^step {k_limit} of {k_limit + 5} .*collapses"):
        check_path(pk, D, dxi * (k_limit + 5), k_limit + 5, 0.2)


def test_a_flip_within_a_trial_step_is_caught_by_the_solver(ti_runtime):
    """The cell-size check of the neighbour lists uses the signed det((I + dE) H0): a step
    that mirrors the cell is refused, not solved as the mirrored cell of the same area."""
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.solver import solve_step

    b = CellBatch([hexagonal_packing(4, 4, 0.5)], ContactParams(), SolverSettings())
    solve_step(b, np.zeros((2, 2)))
    b.commit()
    for e22 in (-1.5, -2.0):  # F22 = -0.5; F22 = -1: a mirror, which keeps every distance
        with pytest.raises(CellTooSmall, match=r"flipped by its strain: det\(\(I \+ dE\) H0\) = -"):
            solve_step(b, np.diag([0.0, e22]))
        b.revert()


@pytest.mark.float64_only(
    "its bounds are float64's: at rest float32 forces are exactly 0 (not at the rounding "
    "level), the 1e-6 step's forces (5e-5 N) lie below float32's contact rounding (tolerance "
    "about 1) and the shipped cell is held to 4.7e-4, not 1e-8; the float32 bounds are "
    "test_float32_rows_are_held_to_the_float32_floor's")
def test_every_row_is_within_its_tolerance(ti_runtime, tmp_path):
    """The bonded hexagon at rest has contact forces at the rounding level (residual 6.9 of
    that mean force): its tolerance says so; loaded rows are held to tol_eq + rounding."""
    hexp = tmp_path / "hex.csv"
    write_packing(hexp, hexagonal_packing(4, 4, 0.5))
    out = tmp_path / "h.csv"
    assert main(["rve", str(hexp), "--cn", "1", "--ct", "1", "--strain", "1,0,0", "--to", "1e-6",
                 "--steps", "1", "--out", str(out)]) == 0
    rows = _curve(out)
    assert np.all(rows[:, RES] <= rows[:, TOL]), rows[:, [RES, TOL]]
    assert abs(rows[0, 4]) < 1e-12 and rows[0, TOL] > 1.0, rows[0]  # forces at rounding level
    assert rows[1, TOL] < 1e-6 and rows[1, RES] < 1e-8, rows[1]
    res = run_rve(read_packing(SHIPPED), ContactParams(), (0.0, -1.0, 0.0), 0.004, 4)
    r = res.as_dict()
    assert np.all(r["residual"] <= r["tolerance"]) and np.all(r["tolerance"] < 1.01e-8), r


# ------------------------------------------------------------------ item 8: float32

def _rve32(tmp_path, *args):
    out = tmp_path / "c32.csv"
    r = subprocess.run([sys.executable, "-m", "taichi_gem.cli", "rve", SHIPPED, "--precision",
                        "float32", "--no-progress", *args, "--out", str(out)],
                       capture_output=True, text=True)
    return r, out


def test_float32_rows_are_held_to_the_float32_floor(tmp_path):
    """A float32 compression of the shipped 200-disk cell converges to its rounding floor:
    every reported residual is within its tolerance, which is CONTACT_ROUNDING eps kn 2 r_max
    over the mean contact force (about 4e-4 here), below the loose limit 1e-3."""
    r, out = _rve32(tmp_path, "--strain", "0,-1,0", "--to", "0.01", "--steps", "5")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "precision=float32" in r.stdout and "every residual within its tolerance" in r.stdout
    rows = _curve(out)
    assert np.all(rows[:, RES] <= rows[:, TOL]), rows[:, [RES, TOL]]
    assert rows[:, TOL].max() < 1e-3 and rows[:, RES].max() < 5e-4, rows[:, [RES, TOL]]
    pk = read_packing(SHIPPED)
    floor = 10.0 * float(np.finfo(np.float32).eps) * 50.0 * 2.0 * pk.r.max() / 0.17  # N / N
    assert rows[:, TOL].max() <= 1e-8 + floor, (rows[:, TOL].max(), floor)


def test_float32_step_above_its_tolerance_is_not_converged(tmp_path):
    """A shear of 10 % per step on the 200-disk cell stalls in float32 at about 1 % of the
    mean contact force: it is reported not converged (exit 2, one line giving the residual
    and the tolerance), not written as a curve."""
    r, out = _rve32(tmp_path, "--strain", "0,0,1", "--to", "0.5", "--steps", "5")
    assert r.returncode == 2, (r.returncode, r.stdout[-500:])
    line = _one_line(r.stderr)
    m = re.search(r"did not converge even after bisection \(residual ([0-9.e+-]+) of the mean "
                  r"contact force, tolerance ([0-9.e+-]+),", line)
    assert m, line
    assert float(m.group(1)) > float(m.group(2)), line
    assert not out.exists()
