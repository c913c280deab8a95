"""Input files as users write them: a byte-order mark, a scene packing without '# cell', a
file that is no mesh (taichi_gem.io.scene, taichi_gem.macro.mesh)."""

import pytest

from taichi_gem.io.scene import load_scene
from taichi_gem.macro import read_mesh

from test_fe2_io import TINY


def test_a_scene_with_a_utf8_byte_order_mark_reads_like_one_without(tmp_path):
    plain, bom = tmp_path / "plain.toml", tmp_path / "bom.toml"
    plain.write_text(TINY)
    bom.write_bytes(b"\xef\xbb\xbf" + TINY.encode())
    a, b = load_scene(plain), load_scene(bom)
    assert (a.fingerprint, a.mesh, a.cells, a.loads) == (b.fingerprint, b.mesh, b.cells, b.loads)


def test_a_scene_that_is_not_utf8_is_one_line_naming_it(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(TINY.replace('"tiny"', '"caf\xe9"').encode("latin-1"))
    with pytest.raises(ValueError) as e:
        load_scene(p)
    assert str(e.value).startswith(f"{p}: not UTF-8 text"), str(e.value)


def test_a_scene_packing_without_a_cell_line_names_the_scene_key(tmp_path):
    (tmp_path / "p.csv").write_text("x,y,r\n0.5,0.5,0.25\n")
    text = TINY.replace('packing = "hexagonal"\nhex_nx = 4\nhex_ny = 4\n', 'packing = "p.csv"\n')
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(ValueError) as e:
        load_scene(tmp_path / "s.toml")
    msg = str(e.value)
    assert msg.endswith("s.toml: [cells] packing = 'p.csv': the file has no '# cell L1 L2' "
                        "line; give the cell lengths as [cells] cell_mm = [L1, L2] (mm)"), msg
    assert "--cell" not in msg, msg
    (tmp_path / "s.toml").write_text(text.replace('packing = "p.csv"\n',
                                                  'packing = "p.csv"\ncell_mm = [1.0, 1.0]\n'))
    assert load_scene(tmp_path / "s.toml").cells.cell_mm == (1.0, 1.0)
    (tmp_path / "p.csv").write_text("# cell 1 1\nx,y,r\n0.5,0.5,0.25\n")
    (tmp_path / "s.toml").write_text(text)
    assert load_scene(tmp_path / "s.toml").cells.cell_mm is None


def test_a_file_that_is_no_mesh_prints_nothing_but_our_line(tmp_path, capsys):
    junk = tmp_path / "junk.msh"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="cannot read mesh file .*junk.msh"):
        read_mesh(junk)
    said = capsys.readouterr()
    assert said.out == "" and said.err == "", said
