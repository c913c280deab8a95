"""Boundary conditions and loads: Dirichlet by elimination, tractions, pressures, body force.

Signs (DESIGN.md section 2): displacements in mm along +x/+y; tractions are forces per
area (MPa = N/mm²) acting on the body; a pressure ``p > 0`` pushes the surface inward
(compression), i.e. the traction is ``-p n`` with ``n`` the outward normal of the edge.
Edge sets are oriented with the domain on the left (see :mod:`taichi_gem.macro.mesh`), so
``n = (dy, -dx) / L``.

Reactions are the forces the supports exert on the body at the constrained dofs,
``r = f_int - f_ext`` there, zero elsewhere; global equilibrium reads
``sum(f_ext + r)`` = 0 in each direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence, Union

import numpy as np

from taichi_gem.macro.assembly import assemble_body_force

__all__ = [
    "Dirichlet",
    "Traction",
    "Pressure",
    "NodalForce",
    "Loads",
    "constrained_dofs",
    "edge_forces",
    "external_force",
    "EDGE_GAUSS",
]

EDGE_GAUSS = np.array([-1.0, 1.0]) / np.sqrt(3.0)
"""Reference points of the 2-point Gauss rule on an edge ``s in [-1, 1]`` (weights 1)."""

FieldLike = Union[float, np.ndarray, Callable[[np.ndarray], np.ndarray]]


def _scaled(value: FieldLike, factor: float) -> FieldLike:
    if callable(value):
        return lambda x, _f=value: factor * np.asarray(_f(x))
    return factor * np.asarray(value, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Dirichlet:
    """Prescribed displacement of one component at a set of nodes.

    Attributes
    ----------
    nodes : str or (k,) int array
        Node ids, or the name of a node set of the mesh.
    dof : int
        Component: 0 for x, 1 for y.
    value : float or (k,) array
        Total prescribed displacement at the end of the step, mm.
    """

    nodes: Union[str, np.ndarray]
    dof: int
    value: Union[float, np.ndarray] = 0.0

    def __post_init__(self):
        if self.dof not in (0, 1):
            raise ValueError(f"Dirichlet dof must be 0 (x) or 1 (y), got {self.dof!r}")

    def scaled(self, factor: float) -> "Dirichlet":
        """The same condition with ``factor * value``."""
        return Dirichlet(self.nodes, self.dof, factor * np.asarray(self.value, dtype=float))


@dataclass(frozen=True, eq=False)
class Traction:
    """A traction vector on an edge set.

    Attributes
    ----------
    edges : str or (k, 2) int array
        Edge set name, or oriented node pairs.
    vector : (2,) array or callable
        Traction acting on the body, MPa (N/mm²); a callable maps points (q, 2) mm to (q, 2).
    """

    edges: Union[str, np.ndarray]
    vector: FieldLike

    def scaled(self, factor: float) -> "Traction":
        """The same load times ``factor``."""
        return Traction(self.edges, _scaled(self.vector, factor))

    def traction(self, x: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Traction at points ``x`` (q, 2) with outward normals (q, 2); returns (q, 2) MPa."""
        v = self.vector(x) if callable(self.vector) else self.vector
        return np.broadcast_to(np.asarray(v, dtype=np.float64), x.shape)


@dataclass(frozen=True, eq=False)
class Pressure:
    """A normal pressure on an edge set; ``p > 0`` pushes inward (compression).

    Attributes
    ----------
    edges : str or (k, 2) int array
        Edge set name, or node pairs oriented with the domain on their left.
    p : float or callable
        Pressure, MPa; a callable maps points (q, 2) mm to (q,).
    """

    edges: Union[str, np.ndarray]
    p: FieldLike

    def scaled(self, factor: float) -> "Pressure":
        """The same load times ``factor``."""
        return Pressure(self.edges, _scaled(self.p, factor))

    def traction(self, x: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Traction ``-p n`` at points ``x`` (q, 2) with outward normals (q, 2), MPa."""
        p = self.p(x) if callable(self.p) else self.p
        return -np.broadcast_to(np.asarray(p, dtype=np.float64), x.shape[:1])[:, None] * normal


@dataclass(frozen=True, eq=False)
class NodalForce:
    """A concentrated force component at a set of nodes.

    Attributes
    ----------
    nodes : str or (k,) int array
    dof : int
        0 for x, 1 for y.
    value : float or (k,) array
        Force per node, N (already including the thickness).
    """

    nodes: Union[str, np.ndarray]
    dof: int
    value: Union[float, np.ndarray]

    def scaled(self, factor: float) -> "NodalForce":
        """The same load times ``factor``."""
        return NodalForce(self.nodes, self.dof, factor * np.asarray(self.value, dtype=float))


Load = Union[Traction, Pressure, NodalForce]


@dataclass(frozen=True, eq=False)
class Loads:
    """The boundary conditions and loads of one load step (all totals, not increments).

    Attributes
    ----------
    dirichlet : sequence of Dirichlet
    forces : sequence of Traction, Pressure or NodalForce
        Surface and nodal loads (totals for the step).
    body_force : None, (2,) or (n_gp, 2) array, or callable
        N/mm³, see :func:`taichi_gem.macro.assembly.assemble_body_force`.
    """

    dirichlet: Sequence[Dirichlet] = field(default_factory=tuple)
    forces: Sequence[Load] = field(default_factory=tuple)
    body_force: Union[None, np.ndarray, Callable] = None

    def scaled(self, factor: float) -> "Loads":
        """Every prescribed displacement and load times ``factor`` (proportional loading)."""
        return Loads(
            tuple(d.scaled(factor) for d in self.dirichlet),
            tuple(f.scaled(factor) for f in self.forces),
            None if self.body_force is None else _scaled(self.body_force, factor),
        )


def constrained_dofs(mesh, dirichlet: Sequence[Dirichlet]) -> tuple[np.ndarray, np.ndarray]:
    """Constrained dof ids and their prescribed values.

    Parameters
    ----------
    mesh : Mesh
    dirichlet : sequence of Dirichlet

    Returns
    -------
    dofs : (c,) int array
        Sorted, unique global dof ids ``2*node + dof``.
    values : (c,) array
        Prescribed displacements, mm.

    Raises
    ------
    ValueError
        If one dof is prescribed twice with different values.
    """
    ids, vals = [np.zeros(0, np.int64)], [np.zeros(0)]
    for d in dirichlet:
        nodes = mesh.nodes_of(d.nodes)
        ids.append(2 * nodes + d.dof)
        vals.append(np.broadcast_to(np.asarray(d.value, dtype=np.float64), nodes.shape))
    ids, vals = np.concatenate(ids), np.concatenate(vals)
    dofs, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    values = vals[first]
    clash = np.flatnonzero(np.abs(vals - values[inverse]) > 1e-14 * (1 + np.abs(vals)))
    if clash.size:
        i = clash[0]
        raise ValueError(
            f"dof {ids[i]} (node {ids[i] // 2}, component {ids[i] % 2}) is prescribed twice: "
            f"{values[inverse[i]]:.6g} and {vals[i]:.6g} mm"
        )
    return dofs, values


def edge_forces(mesh, load: Union[Traction, Pressure], thickness: float = 1.0) -> np.ndarray:
    """Consistent nodal forces of a traction or pressure on an edge set (2-point Gauss).

    Parameters
    ----------
    mesh : Mesh
    load : Traction or Pressure
    thickness : float
        mm.

    Returns
    -------
    (n_dofs,) array
        N.

    Raises
    ------
    ValueError
        An edge that two elements share: a surface load acts on the boundary, and inside
        the mesh its outward normal and the side it acts from are undefined.
    """
    edges = mesh.edges(load.edges)
    inner = mesh.interior_edges(edges)
    if inner.size:
        name = repr(load.edges) if isinstance(load.edges, str) else "of the load"
        raise ValueError(f"edge set {name}: {inner.size} of its {len(edges)} edges lie inside "
                         f"the mesh (edge {edges[inner[0]].tolist()} is shared by two "
                         "elements); a pressure or traction acts on the boundary only")
    xa, xb = mesh.nodes[edges[:, 0]], mesh.nodes[edges[:, 1]]  # (k, 2)
    d = xb - xa
    length = np.hypot(d[:, 0], d[:, 1])
    normal = np.column_stack([d[:, 1], -d[:, 0]]) / length[:, None]
    N = np.column_stack([(1 - EDGE_GAUSS) / 2, (1 + EDGE_GAUSS) / 2])  # (2 gp, 2 nodes)
    x = np.einsum("ga,kai->kgi", N, np.stack([xa, xb], axis=1))  # (k, 2, 2)
    n_rep = np.repeat(normal[:, None, :], 2, axis=1)
    t = load.traction(x.reshape(-1, 2), n_rep.reshape(-1, 2)).reshape(x.shape)
    fe = np.einsum("ga,kgi,k->kai", N, t, 0.5 * length * thickness)  # weights 1, J = L/2
    dofs = np.stack([2 * edges, 2 * edges + 1], axis=-1)  # (k, 2 nodes, 2 comps)
    return np.bincount(dofs.ravel(), fe.ravel(), minlength=mesh.n_dofs)


def external_force(mesh, quad, loads: Loads, thickness: float = 1.0) -> np.ndarray:
    """Total external nodal force of a step: edge loads, nodal forces and body force.

    Parameters
    ----------
    mesh : Mesh
    quad : Quadrature
        Of the same mesh (for the body force).
    loads : Loads
    thickness : float
        mm.

    Returns
    -------
    (n_dofs,) array
        N.
    """
    f = np.zeros(mesh.n_dofs)
    for load in loads.forces:
        if isinstance(load, NodalForce):
            nodes = mesh.nodes_of(load.nodes)
            np.add.at(f, 2 * nodes + load.dof, np.broadcast_to(load.value, nodes.shape))
        else:
            f += edge_forces(mesh, load, thickness)
    if loads.body_force is not None:
        f += assemble_body_force(quad, loads.body_force, thickness)
    return f
