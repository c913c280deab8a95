"""Packing CSV (DESIGN.md section 6): round trip, the hexagonal constructor, clear errors."""

import numpy as np
import pytest

from taichi_gem.packing.disks import Packing, PackingError, hexagonal_packing, read_packing, write_packing


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    p = Packing(rng.random((7, 2)) * 3, 0.1 + rng.random(7) * 0.2, [3.0, 2.5], {"seed": "4"})
    path = write_packing(tmp_path / "p.csv", p, pressure_MPa=0.2)
    q = read_packing(path)
    assert np.array_equal(p.x, q.x) and np.array_equal(p.r, q.r) and np.array_equal(p.cell, q.cell)
    assert q.meta["seed"] == "4" and q.meta["pressure_MPa"] == "0.2"


def test_cell_from_the_command_line_and_column_order(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("r,y,x\n0.5,1.0,2.0\n")
    with pytest.raises(PackingError, match="--cell"):
        read_packing(f)
    p = read_packing(f, cell=(4.0, 3.0))
    assert p.x.tolist() == [[2.0, 1.0]] and p.r.tolist() == [0.5] and p.cell.tolist() == [4.0, 3.0]


@pytest.mark.parametrize("text,needle", [
    ("# cell 4 4\nx,y\n1,1\n", "x,y,r"),
    ("# cell 4 4\nx,y,r\n1,1,abc\n", "non-numeric"),
    ("# cell 4 4\nx,y,r\n1,1,-0.5\n", "non-positive radius"),
    ("# cell 4\nx,y,r\n1,1,0.5\n", "two lengths"),
    ("# cell 4 -1\nx,y,r\n1,1,0.5\n", "positive"),
    ("# cell 4 4\nx,y,r\n", "no disks"),
    ("# cell 4 4\nx,y,r\n1,1\n", "expected 3 values"),
])
def test_bad_files_give_one_line_errors(tmp_path, text, needle):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(PackingError) as err:
        read_packing(f)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg and str(f) in msg, msg


def test_hexagonal_packing_geometry():
    p = hexagonal_packing(4, 6, 0.5)
    assert p.n == 24 and np.allclose(p.cell, [4.0, 6 * np.sqrt(3) / 2])
    # every disk has exactly six neighbours at distance 2r (periodic images included)
    d = p.x[:, None, :] - p.x[None, :, :]
    d -= np.round(d / p.cell) * p.cell
    dist = np.linalg.norm(d, axis=2)
    assert np.all(np.sum(np.isclose(dist, 1.0, atol=1e-12), axis=1) == 6)
    with pytest.raises(PackingError, match="even"):
        hexagonal_packing(4, 3)
