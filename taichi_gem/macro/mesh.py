"""Q4 meshes of the macro specimen: a frozen container, a structured mesher and a Gmsh reader.

Conventions (see ``docs/macro.md``):

- ``nodes`` are (n, 2) coordinates in mm; ``elements`` are (m, 4) node ids of bilinear
  quadrilaterals, numbered counter-clockwise (positive signed area).
- Degree of freedom ``2*a + i`` is displacement component ``i`` (0: x, 1: y) of node ``a``.
- An edge set is a (k, 2) array of node pairs ``(a, b)`` oriented so that the domain lies on
  the left of ``a -> b`` (counter-clockwise around the domain); the outward unit normal of
  the edge is then ``(dy, -dx) / L`` with ``(dx, dy) = x_b - x_a``.
- :func:`rectangle` names the sets ``'left'``, ``'right'``, ``'bottom'``, ``'top'``; node sets
  list the nodes of the corresponding edges (corners belong to two sets).
"""

from __future__ import annotations

import contextlib
import io
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["Mesh", "rectangle", "read_mesh", "signed_areas", "edge_uses"]


def _frozen_sets(sets: Mapping[str, np.ndarray] | None, width: int | None) -> Mapping:
    out = {}
    for name, ids in (sets or {}).items():
        a = np.array(ids, dtype=np.int64)
        a = a.reshape(-1, width) if width else a.reshape(-1)
        a.setflags(write=False)
        out[str(name)] = a
    return types.MappingProxyType(out)


def signed_areas(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Signed areas of quadrilaterals by the shoelace formula.

    Parameters
    ----------
    nodes : (n, 2) float array
        Node coordinates, mm.
    elements : (m, 4) int array
        Node ids of each quadrilateral.

    Returns
    -------
    (m,) float array
        Areas, mm²; positive for counter-clockwise numbering.

    Examples
    --------
    >>> signed_areas(np.array([[0., 0], [2, 0], [2, 1], [0, 1]]), np.array([[0, 1, 2, 3]]))
    array([2.])
    """
    x = nodes[elements]  # (m, 4, 2)
    xn = np.roll(x, -1, axis=1)
    return 0.5 * np.sum(x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1], axis=1)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A plane mesh of 4-node quadrilaterals (Q4).

    Attributes
    ----------
    nodes : (n, 2) float64 array
        Node coordinates, mm.
    elements : (m, 4) int64 array
        Node ids of each element, counter-clockwise.
    node_sets : Mapping[str, (k,) int64 array]
        Named sets of node ids (sorted, unique).
    edge_sets : Mapping[str, (k, 2) int64 array]
        Named sets of element edges, each oriented with the domain on its left.
    element_sets : Mapping[str, (k,) int64 array]
        Named sets of element ids (from 2D physical groups of a Gmsh file).

    Notes
    -----
    Arrays are made read-only; use :func:`dataclasses.replace` to derive a mesh with other
    coordinates (e.g. a distorted one), which re-runs the validation.
    """

    nodes: np.ndarray
    elements: np.ndarray
    node_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    edge_sets: Mapping[str, np.ndarray] = field(default_factory=dict)
    element_sets: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        nodes = np.array(self.nodes, dtype=np.float64)
        elements = np.array(self.elements, dtype=np.int64)
        if nodes.ndim != 2 or nodes.shape[1] != 2:
            raise ValueError(f"mesh nodes must have shape (n, 2), got {nodes.shape}")
        if elements.ndim != 2 or elements.shape[1] != 4:
            raise ValueError(f"mesh elements must have shape (m, 4), got {elements.shape}")
        if elements.size and (elements.min() < 0 or elements.max() >= len(nodes)):
            raise ValueError(
                f"mesh element node ids must lie in [0, {len(nodes)}), "
                f"got [{elements.min()}, {elements.max()}]"
            )
        area = signed_areas(nodes, elements)
        bad = np.flatnonzero(~(area > 0))
        if bad.size:
            raise ValueError(
                f"mesh element {bad[0]} is not counter-clockwise (signed area {area[bad[0]]:.3g} "
                f"mm^2; {bad.size} such elements)"
            )
        nodes.setflags(write=False)
        elements.setflags(write=False)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "elements", elements)
        node_sets = {k: np.unique(v) for k, v in (self.node_sets or {}).items()}
        object.__setattr__(self, "node_sets", _frozen_sets(node_sets, None))
        object.__setattr__(self, "edge_sets", _frozen_sets(self.edge_sets, 2))
        object.__setattr__(self, "element_sets", _frozen_sets(self.element_sets, None))

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        """Number of elements."""
        return len(self.elements)

    @property
    def n_dofs(self) -> int:
        """Number of displacement degrees of freedom, ``2 * n_nodes``."""
        return 2 * len(self.nodes)

    @property
    def n_gp(self) -> int:
        """Number of Gauss points (2x2 per element), ``4 * n_elements``."""
        return 4 * len(self.elements)

    def edges(self, edge_set: str | np.ndarray) -> np.ndarray:
        """The (k, 2) node pairs of a named edge set (or the array itself, checked)."""
        if isinstance(edge_set, str):
            if edge_set not in self.edge_sets:
                raise KeyError(
                    f"mesh has no edge set {edge_set!r}; it has {sorted(self.edge_sets)}"
                )
            return self.edge_sets[edge_set]
        return np.asarray(edge_set, dtype=np.int64).reshape(-1, 2)

    def interior_edges(self, edge_set: str | np.ndarray) -> np.ndarray:
        """Indices into an edge set of its edges that two elements share (an interior line,
        where no load acts from outside); empty for a set on the boundary.

        Examples
        --------
        >>> m = rectangle(2.0, 1.0, 2, 1)
        >>> m.interior_edges("bottom").tolist(), m.interior_edges([[1, 4]]).tolist()
        ([], [0])
        """
        return np.flatnonzero(edge_uses(self.elements, self.n_nodes, self.edges(edge_set)) > 1)

    def nodes_of(self, node_set: str | np.ndarray) -> np.ndarray:
        """The node ids of a named node set (or the array itself)."""
        if isinstance(node_set, str):
            if node_set not in self.node_sets:
                raise KeyError(
                    f"mesh has no node set {node_set!r}; it has {sorted(self.node_sets)}"
                )
            return self.node_sets[node_set]
        return np.asarray(node_set, dtype=np.int64).reshape(-1)


def rectangle(
    Lx: float, Ly: float, nx: int, ny: int, origin: tuple[float, float] = (0.0, 0.0)
) -> Mesh:
    """A structured ``nx`` x ``ny`` Q4 mesh of the rectangle ``origin + [0, Lx] x [0, Ly]``.

    Parameters
    ----------
    Lx, Ly : float
        Side lengths, mm (> 0).
    nx, ny : int
        Number of elements along x and y (>= 1).
    origin : (2,) float
        Lower-left corner, mm.

    Returns
    -------
    Mesh
        Node ``i + j*(nx+1)`` sits at ``origin + (i*Lx/nx, j*Ly/ny)`` (x runs fastest);
        element ``i + j*nx`` has nodes ``[n, n+1, n+nx+2, n+nx+1]`` with ``n = i + j*(nx+1)``.
        Node and edge sets ``'left'``, ``'right'``, ``'bottom'``, ``'top'``.

    Examples
    --------
    >>> m = rectangle(2.0, 1.0, 2, 1)
    >>> m.n_nodes, m.n_elements, m.edge_sets['bottom'].tolist()
    (6, 2, [[0, 1], [1, 2]])
    """
    nx, ny = int(nx), int(ny)
    if nx < 1 or ny < 1:
        raise ValueError(f"rectangle needs nx, ny >= 1, got nx={nx}, ny={ny}")
    if not (Lx > 0 and Ly > 0):
        raise ValueError(f"rectangle needs Lx, Ly > 0 mm, got Lx={Lx}, Ly={Ly}")
    xs = origin[0] + np.linspace(0.0, Lx, nx + 1)
    ys = origin[1] + np.linspace(0.0, Ly, ny + 1)
    X, Y = np.meshgrid(xs, ys)  # (ny+1, nx+1), x fastest after ravel
    nodes = np.column_stack([X.ravel(), Y.ravel()])
    ids = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    n0 = ids[:-1, :-1].ravel()
    elements = np.column_stack([n0, n0 + 1, n0 + nx + 2, n0 + nx + 1])
    bottom, top = ids[0, :], ids[-1, ::-1]
    right, left = ids[:, -1], ids[::-1, 0]
    chains = {"bottom": bottom, "right": right, "top": top, "left": left}
    edge_sets = {k: np.column_stack([c[:-1], c[1:]]) for k, c in chains.items()}
    return Mesh(nodes, elements, node_sets=chains, edge_sets=edge_sets)


def edge_uses(elements: np.ndarray, n_nodes: int, edges: np.ndarray) -> np.ndarray:
    """How many elements have each edge, in either orientation.

    Parameters
    ----------
    elements : (m, 4) int array
    n_nodes : int
    edges : (k, 2) int array
        Node pairs.

    Returns
    -------
    (k,) int array
        1 on the boundary, 2 inside the mesh, 0 for a pair that is no element edge.
    """
    a, b = elements.ravel(), np.roll(elements, -1, axis=1).ravel()
    keys = np.sort(np.minimum(a, b) * n_nodes + np.maximum(a, b))
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    q = e.min(axis=1) * n_nodes + e.max(axis=1)
    return np.searchsorted(keys, q, side="right") - np.searchsorted(keys, q, side="left")


def _oriented(elements: np.ndarray, n_nodes: int, edges: np.ndarray, name: str) -> np.ndarray:
    """Flip each edge ``(a, b)`` so that it matches a counter-clockwise element edge."""
    a, b = elements, np.roll(elements, -1, axis=1)
    keys = np.sort((a * n_nodes + b).ravel())

    def found(k):
        i = np.clip(np.searchsorted(keys, k), 0, len(keys) - 1)
        return keys[i] == k

    same = found(edges[:, 0] * n_nodes + edges[:, 1])
    flip = found(edges[:, 1] * n_nodes + edges[:, 0])
    missing = np.flatnonzero(~(same | flip))
    if missing.size:
        raise ValueError(
            f"edge set {name!r}: edge {edges[missing[0]].tolist()} is not an edge of any quad"
        )
    return np.where(same[:, None], edges, edges[:, ::-1])


def _physical_sets(m) -> dict[str, list[np.ndarray]]:
    """Per physical name, the indices of its cells in each cell block (meshio layout)."""
    sets = {
        k: [np.asarray(v if v is not None else [], dtype=np.int64) for v in blocks]
        for k, blocks in (m.cell_sets or {}).items()
        if not k.startswith("gmsh:") and any(v is not None and len(v) for v in blocks)
    }
    phys = m.cell_data.get("gmsh:physical")
    if sets or phys is None or len(phys) != len(m.cells):
        return sets
    for name, (tag, dim) in ((k, np.asarray(v)[:2]) for k, v in m.field_data.items()):
        blocks = [
            np.flatnonzero(np.asarray(p) == tag) if _cell_dim(c.type) == dim else np.zeros(0, int)
            for c, p in zip(m.cells, phys)
        ]
        if any(len(b) for b in blocks):
            sets[name] = blocks
    return sets


def _cell_dim(cell_type: str) -> int:
    if cell_type == "vertex":
        return 0
    if cell_type.startswith("line"):
        return 1
    if cell_type.startswith(("triangle", "quad", "polygon")):
        return 2
    return 3


def _meshio_read(path: Path):
    """``meshio.read``, its own messages held back: on a file it cannot read, meshio prints
    a line per format it tried and exits (``sys.exit(1)``); the one line is then ours. On
    success what it printed (warnings) is passed on to stderr."""
    import meshio  # imported here: `import taichi_gem.macro` stays light

    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            m = meshio.read(path)
    except (Exception, SystemExit) as err:  # meshio raises many kinds, and sys.exit(1)
        text = " ".join(str(err).split()) if not isinstance(err, SystemExit) else ""
        raise ValueError(
            f"cannot read mesh file {path}: {text or 'not a mesh format meshio knows'}"
        ) from None
    if said.getvalue().strip():
        sys.stderr.write(said.getvalue())
    return m


def read_mesh(path: str | Path) -> Mesh:
    """Read a Q4 mesh with meshio (typically a Gmsh ``.msh`` file).

    Only 4-node quadrilaterals become elements; lines and points serve the named sets. Each
    physical group (meshio ``cell_sets`` or ``gmsh:physical`` with ``field_data``) of
    dimension 1 becomes an edge set and a node set, of dimension 0 a node set, of
    dimension 2 an element set. Nodes not used by a quad are dropped and the rest renumbered
    in their file order; clockwise quads are renumbered counter-clockwise; edges are oriented
    with the domain on their left. The z coordinate is discarded.

    Parameters
    ----------
    path : str or Path
        Mesh file, coordinates in mm.

    Returns
    -------
    Mesh

    Raises
    ------
    ValueError
        One line naming the file, if it cannot be read or holds no 4-node quadrilaterals.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"cannot read mesh file {path}: no such file")
    m = _meshio_read(path)
    quad_blocks = [i for i, c in enumerate(m.cells) if c.type == "quad"]
    if not quad_blocks:
        types_ = sorted({c.type for c in m.cells})
        raise ValueError(f"mesh file {path} has no 4-node quadrilaterals (cell types: {types_})")
    offsets = np.cumsum([0] + [len(m.cells[i].data) for i in quad_blocks])
    elements = np.concatenate([np.asarray(m.cells[i].data, dtype=np.int64) for i in quad_blocks])
    used = np.unique(elements)
    renumber = np.full(len(m.points), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    nodes = np.asarray(m.points, dtype=np.float64)[used, :2]
    elements = renumber[elements]
    cw = signed_areas(nodes, elements) < 0
    elements[cw] = elements[cw][:, ::-1]

    node_sets, edge_sets, element_sets = {}, {}, {}
    for name, blocks in _physical_sets(m).items():
        for i, idx in enumerate(blocks):
            if not len(idx):
                continue
            cell = m.cells[i]
            conn = renumber[np.asarray(cell.data, dtype=np.int64)[idx]]
            if np.any(conn < 0):
                raise ValueError(
                    f"mesh file {path}: physical group {name!r} uses nodes of no quadrilateral"
                )
            if cell.type == "quad":
                k = quad_blocks.index(i)
                element_sets.setdefault(name, []).append(offsets[k] + idx)
            elif cell.type == "line":
                edge_sets.setdefault(name, []).append(conn)
                node_sets.setdefault(name, []).append(conn.ravel())
            elif cell.type == "vertex":
                node_sets.setdefault(name, []).append(conn.ravel())
    n = len(nodes)
    try:
        edge_sets = {
            k: _oriented(elements, n, np.concatenate(v).reshape(-1, 2), k)
            for k, v in edge_sets.items()
        }
        return Mesh(
            nodes,
            elements,
            node_sets={k: np.concatenate(v) for k, v in node_sets.items()},
            edge_sets=edge_sets,
            element_sets={k: np.concatenate(v) for k, v in element_sets.items()},
        )
    except ValueError as err:
        raise ValueError(f"mesh file {path}: {err}") from None
