"""A pressure or traction acts on the boundary: an edge set inside the mesh (a Gmsh physical
line that two elements share) is refused, naming it (taichi_gem.macro.bc, cli.run)."""

import numpy as np
import pytest

from taichi_gem.macro import Pressure, Traction, edge_forces, read_mesh


def _write_two_quads(path):
    """Two unit quads side by side; physical lines 'middle' (the shared edge x = 1) and
    'right' (x = 2), physical point-free; the surface 'domain'."""
    import meshio

    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    cells = [("line", np.array([[1, 4], [2, 5], [0, 1], [1, 2]])),
             ("quad", np.array([[0, 1, 4, 3], [1, 2, 5, 4]]))]
    phys = [np.array([1, 2, 3, 3]), np.array([4, 4])]
    meshio.write(path, meshio.Mesh(
        pts, cells,
        cell_data={"gmsh:physical": phys,
                   "gmsh:geometrical": [np.ones(len(p), int) for p in phys]},
        field_data={"middle": np.array([1, 1]), "right": np.array([2, 1]),
                    "bottom": np.array([3, 1]), "domain": np.array([4, 2])}),
        file_format="gmsh22", binary=False)


@pytest.mark.parametrize("load", [Pressure("middle", 0.5), Traction("middle", [0.1, 0.0])])
def test_a_load_on_an_interior_line_is_refused(tmp_path, load):
    _write_two_quads(tmp_path / "m.msh")
    mesh = read_mesh(tmp_path / "m.msh")
    assert mesh.interior_edges("middle").tolist() == [0], mesh.edge_sets["middle"]
    with pytest.raises(ValueError) as e:
        edge_forces(mesh, load)
    msg = str(e.value)
    assert msg.startswith("edge set 'middle': 1 of its 1 edges lie inside the mesh") and \
        "\n" not in msg, msg


def test_a_load_on_a_boundary_line_of_the_same_mesh_is_applied(tmp_path):
    _write_two_quads(tmp_path / "m.msh")
    mesh = read_mesh(tmp_path / "m.msh")
    assert mesh.interior_edges("right").size == 0
    f = edge_forces(mesh, Pressure("right", 0.5)).reshape(-1, 2)
    assert np.allclose(f.sum(axis=0), [-0.5, 0.0]), f


def test_a_scene_load_on_an_interior_physical_line_names_the_group(tmp_path):
    from taichi_gem.coupling.problem import build_problem
    from taichi_gem.io.scene import load_scene

    _write_two_quads(tmp_path / "m.msh")
    (tmp_path / "s.toml").write_text(
        '[mesh]\nkind = "gmsh"\nfile = "m.msh"\n[cells]\npacking = "hexagonal"\n'
        '[path]\nwaypoints = [1.0]\n[[displacement]]\nset = "bottom"\ncomponent = "y"\n'
        '[[traction]]\nset = "right"\nt_MPa = [0.0, 0.1]\nfollow = "path"\n'
        '[[pressure]]\nset = "middle"\np_MPa = 0.2\nfollow = "constant"\n')
    with pytest.raises(ValueError) as e:
        build_problem(load_scene(tmp_path / "s.toml"))
    msg = str(e.value)
    assert "s.toml: [[pressure]] #1 set = 'middle': 1 of the 1 edges of physical group " \
           "'middle' lie inside the mesh" in msg and "\n" not in msg, msg
