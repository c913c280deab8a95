"""taichi_gem.macro.mesh: structured mesher, Gmsh reading, validation, and the import boundary."""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taichi_gem import macro
from taichi_gem.macro.mesh import Mesh, read_mesh, rectangle, signed_areas

ROOT = Path(__file__).resolve().parents[1]


def outward_normals(mesh, name):
    e = mesh.edge_sets[name]
    d = mesh.nodes[e[:, 1]] - mesh.nodes[e[:, 0]]
    return np.column_stack([d[:, 1], -d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]


def test_rectangle_counts_sets_and_orientation():
    m = rectangle(3.0, 2.0, 3, 4, origin=(1.0, -1.0))
    assert (m.n_nodes, m.n_elements, m.n_dofs, m.n_gp) == (20, 12, 40, 48)
    area = signed_areas(m.nodes, m.elements)
    assert np.allclose(area, 0.5), f"element areas {area}"
    assert np.isclose(area.sum(), 6.0), f"total area {area.sum()}"
    where = {"left": (0, 1.0), "right": (0, 4.0), "bottom": (1, -1.0), "top": (1, 1.0)}
    normal = {"left": [-1, 0], "right": [1, 0], "bottom": [0, -1], "top": [0, 1]}
    for name, (axis, value) in where.items():
        on = np.flatnonzero(np.isclose(m.nodes[:, axis], value))
        assert np.array_equal(m.node_sets[name], on), f"{name}: {m.node_sets[name]} vs {on}"
        n = outward_normals(m, name)
        assert np.allclose(n, normal[name]), f"{name} normals {n}"
    assert len(m.edge_sets["top"]) == 3 and len(m.edge_sets["left"]) == 4


def test_mesh_is_frozen_and_validated():
    m = rectangle(1.0, 1.0, 1, 1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.nodes = np.zeros((4, 2))
    with pytest.raises(ValueError):
        m.nodes[0, 0] = 5.0  # read-only array
    with pytest.raises(ValueError, match="not counter-clockwise"):
        Mesh(m.nodes, m.elements[:, ::-1])
    with pytest.raises(ValueError, match="shape"):
        Mesh(m.nodes, m.elements[:, :3])
    with pytest.raises(KeyError, match="no edge set 'side'"):
        m.edges("side")


def _write_gmsh22(path, clockwise_second=True, reversed_left=True):
    import meshio

    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0],
                    [9, 9, 0]], float)  # the last point is used by no quad
    q2 = [1, 4, 5, 2] if clockwise_second else [1, 2, 5, 4]
    left = [[0, 3]] if reversed_left else [[3, 0]]
    cells = [("vertex", np.array([[5]])), ("line", np.array(left + [[0, 1], [1, 2]])),
             ("quad", np.array([[0, 1, 4, 3], q2]))]
    phys = [np.array([4]), np.array([1, 2, 2]), np.array([3, 3])]
    mesh = meshio.Mesh(
        pts, cells,
        cell_data={"gmsh:physical": phys, "gmsh:geometrical": [np.ones(len(p), int) for p in phys]},
        field_data={"left": np.array([1, 1]), "bottom": np.array([2, 1]),
                    "domain": np.array([3, 2]), "C": np.array([4, 0])},
    )
    meshio.write(path, mesh, file_format="gmsh22", binary=False)


def test_read_gmsh22_written_by_meshio(tmp_path):
    path = tmp_path / "two_quads.msh"
    _write_gmsh22(path)
    m = read_mesh(path)
    assert m.n_nodes == 6, f"unused node kept: {m.n_nodes} nodes"
    assert np.all(signed_areas(m.nodes, m.elements) > 0), f"elements {m.elements}"
    assert set(m.edge_sets) == {"left", "bottom"}, f"edge sets {list(m.edge_sets)}"
    assert m.edge_sets["left"].tolist() == [[3, 0]], f"left {m.edge_sets['left'].tolist()}"
    assert np.allclose(outward_normals(m, "bottom"), [0, -1]), outward_normals(m, "bottom")
    assert m.node_sets["bottom"].tolist() == [0, 1, 2], m.node_sets["bottom"]
    assert m.node_sets["C"].tolist() == [5], m.node_sets["C"]
    assert m.element_sets["domain"].tolist() == [0, 1], m.element_sets["domain"]
    assert np.allclose(m.nodes[m.node_sets["C"]], [[2, 1]]), m.nodes[m.node_sets["C"]]


GMSH41 = """$MeshFormat
4.1 0 8
$EndMeshFormat
$PhysicalNames
4
0 4 "C"
1 1 "bottom"
1 2 "left"
2 3 "domain"
$EndPhysicalNames
$Entities
4 4 1 0
1 0 0 0 1 4
2 2 0 0 0
3 2 1 0 0
4 0 1 0 0
1 0 0 0 2 0 0 1 1 2 1 -2
2 2 0 0 2 1 0 0 2 2 -3
3 0 1 0 2 1 0 0 2 3 -4
4 0 0 0 0 1 0 1 2 2 4 -1
1 0 0 0 2 1 0 1 3 4 1 2 3 4
$EndEntities
$Nodes
1 7 1 7
2 1 0 7
1
2
3
4
5
6
7
0 0 0
1 0 0
2 0 0
0 1 0
1 1 0
2 1 0
5 5 0
$EndNodes
$Elements
4 6 1 6
0 1 15 1
1 1
1 1 1 2
2 1 2
3 2 3
1 4 1 1
4 1 4
2 1 3 2
5 1 2 5 4
6 2 5 6 3
$EndElements
"""


def test_read_gmsh41_physical_groups(tmp_path):
    """A Gmsh 4.1 file as Gmsh writes it: sets come from meshio's cell_sets."""
    path = tmp_path / "gmsh41.msh"
    path.write_text(GMSH41)
    m = read_mesh(path)
    assert (m.n_nodes, m.n_elements) == (6, 2), (m.n_nodes, m.n_elements)
    assert np.all(signed_areas(m.nodes, m.elements) > 0), f"elements {m.elements}"
    assert m.edge_sets["left"].tolist() == [[3, 0]], m.edge_sets["left"].tolist()
    assert m.edge_sets["bottom"].tolist() == [[0, 1], [1, 2]], m.edge_sets["bottom"].tolist()
    assert m.node_sets["C"].tolist() == [0], m.node_sets["C"]
    assert m.element_sets["domain"].tolist() == [0, 1], m.element_sets["domain"]


def test_read_mesh_errors_name_the_file(tmp_path):
    import meshio

    tri = tmp_path / "triangles.msh"
    meshio.write(tri, meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]),
                 file_format="gmsh22", binary=False)
    with pytest.raises(ValueError, match="triangles.msh has no 4-node quadrilaterals") as e:
        read_mesh(tri)
    assert "\n" not in str(e.value), str(e.value)
    junk = tmp_path / "junk.msh"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="cannot read mesh file .*junk.msh") as e:
        read_mesh(junk)
    assert "\n" not in str(e.value), str(e.value)
    with pytest.raises(ValueError, match="missing.msh"):
        read_mesh(tmp_path / "missing.msh")


def test_import_macro_loads_no_heavy_backends():
    code = (
        "import sys, taichi_gem.macro; "
        "print(','.join(m for m in ('taichi', 'pyvista', 'meshio', 'matplotlib') "
        "if m in sys.modules))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import taichi_gem.macro loaded: {out.stdout.strip()}"


def test_public_names_exist():
    missing = [n for n in macro.__all__ if not hasattr(macro, n)]
    assert not missing, f"macro.__all__ names missing: {missing}"
