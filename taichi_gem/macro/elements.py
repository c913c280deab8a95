"""Bilinear quadrilateral (Q4) kinematics, vectorised over all elements.

Reference square ``[-1, 1]^2`` with corner nodes numbered counter-clockwise from
``(-1, -1)``. The 2x2 Gauss rule lists its points in the same order as the nodes (point g
is the one nearest node g), weights 1. Over a mesh, Gauss points are element-major:
element ``e``, point ``g`` is Gauss point ``4*e + g``.

Strain is small strain in Voigt order ``[E11, E22, gamma12]`` with engineering shear
``gamma12 = 2 E12 = u1,2 + u2,1`` (DESIGN.md section 2). Element dofs are ordered
``[u_x^0, u_y^0, u_x^1, u_y^1, ...]``; global dof of node ``a``, component ``i`` is ``2a + i``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "GAUSS_POINTS",
    "GAUSS_WEIGHTS",
    "NODE_XI",
    "shape_functions",
    "shape_gradients",
    "element_dofs",
    "b_matrices",
    "Quadrature",
    "quadrature",
    "gauss_strain",
]

NODE_XI = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
"""(4, 2) reference coordinates of the Q4 nodes, counter-clockwise."""

GAUSS_POINTS = NODE_XI / np.sqrt(3.0)
"""(4, 2) reference coordinates of the 2x2 Gauss points, in node order."""

GAUSS_WEIGHTS = np.ones(4)
"""(4,) weights of the 2x2 Gauss rule."""


def shape_functions(xi: np.ndarray) -> np.ndarray:
    """Q4 shape functions ``N_a = (1 + xi xi_a)(1 + eta eta_a) / 4``.

    Parameters
    ----------
    xi : (p, 2) array
        Reference coordinates.

    Returns
    -------
    (p, 4) array

    Examples
    --------
    >>> shape_functions(np.array([[0.0, 0.0]]))
    array([[0.25, 0.25, 0.25, 0.25]])
    """
    xi = np.atleast_2d(xi)
    return 0.25 * (1 + xi[:, None, 0] * NODE_XI[:, 0]) * (1 + xi[:, None, 1] * NODE_XI[:, 1])


def shape_gradients(xi: np.ndarray) -> np.ndarray:
    """Reference gradients ``dN_a / dxi_j`` of the Q4 shape functions.

    Parameters
    ----------
    xi : (p, 2) array
        Reference coordinates.

    Returns
    -------
    (p, 4, 2) array
    """
    xi = np.atleast_2d(xi)
    d_xi = 0.25 * NODE_XI[:, 0] * (1 + xi[:, None, 1] * NODE_XI[:, 1])
    d_eta = 0.25 * NODE_XI[:, 1] * (1 + xi[:, None, 0] * NODE_XI[:, 0])
    return np.stack([d_xi, d_eta], axis=-1)


def element_dofs(elements: np.ndarray) -> np.ndarray:
    """Global dof ids of each element, ``[2a0, 2a0+1, 2a1, 2a1+1, ...]``; shape (m, 8)."""
    elements = np.asarray(elements, dtype=np.int64)
    return np.stack([2 * elements, 2 * elements + 1], axis=-1).reshape(len(elements), 8)


def b_matrices(
    nodes: np.ndarray, elements: np.ndarray, xi: np.ndarray = GAUSS_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """Strain-displacement matrices and Jacobian determinants at reference points.

    Parameters
    ----------
    nodes : (n, 2) array
        Node coordinates, mm.
    elements : (m, 4) int array
        Counter-clockwise node ids.
    xi : (p, 2) array
        Reference points (default: the 2x2 Gauss points).

    Returns
    -------
    B : (m, p, 3, 8) array
        ``E_voigt = B @ u_e`` with rows ``[E11, E22, gamma12]``, 1/mm.
    det_J : (m, p) array
        ``det(dx/dxi)``, mm² per unit reference area.

    Raises
    ------
    ValueError
        If a Jacobian determinant is not positive (inverted or degenerate element).
    """
    dN = shape_gradients(xi)  # (p, 4, 2)
    X = np.asarray(nodes, dtype=np.float64)[elements]  # (m, 4, 2)
    J = np.einsum("mai,paj->mpij", X, dN)  # J_ij = dx_i / dxi_j
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    if not np.all(det > 0):
        e, p = np.argwhere(~(det > 0))[0]
        raise ValueError(
            f"element {e} has det J = {det[e, p]:.3g} <= 0 at reference point {p}: "
            "inverted or degenerate quadrilateral"
        )
    inv = np.empty_like(J)
    inv[..., 0, 0], inv[..., 1, 1] = J[..., 1, 1], J[..., 0, 0]
    inv[..., 0, 1], inv[..., 1, 0] = -J[..., 0, 1], -J[..., 1, 0]
    inv /= det[..., None, None]
    G = np.einsum("paj,mpji->mpai", dN, inv)  # dN_a / dx_i, (m, p, 4, 2)
    B = np.zeros(G.shape[:2] + (3, 8))
    B[..., 0, 0::2] = G[..., 0]
    B[..., 1, 1::2] = G[..., 1]
    B[..., 2, 0::2] = G[..., 1]
    B[..., 2, 1::2] = G[..., 0]
    return B, det


@dataclass(frozen=True, eq=False)
class Quadrature:
    """Everything the assembly needs at the integration points of a mesh.

    Attributes
    ----------
    B : (m, p, 3, 8) array
        Strain-displacement matrices, 1/mm.
    dA : (m, p) array
        Integration weights ``w_g det J``, mm² (multiply by the thickness for volume).
    x : (m, p, 2) array
        Physical coordinates of the integration points, mm.
    N : (p, 4) array
        Shape functions at the integration points.
    dofs : (m, 8) int array
        Global dof ids of each element.
    n_dofs : int
        Number of global dofs.
    """

    B: np.ndarray
    dA: np.ndarray
    x: np.ndarray
    N: np.ndarray
    dofs: np.ndarray
    n_dofs: int

    @property
    def n_gp(self) -> int:
        """Number of integration points, element-major (``e * p + g``)."""
        return self.dA.size


def quadrature(mesh, points: np.ndarray = GAUSS_POINTS, weights: np.ndarray = GAUSS_WEIGHTS):
    """Integration data of a :class:`~taichi_gem.macro.mesh.Mesh` (default: the 2x2 Gauss rule).

    Parameters
    ----------
    mesh : Mesh
    points : (p, 2) array
        Reference points of the rule.
    weights : (p,) array
        Weights of the rule.

    Returns
    -------
    Quadrature
    """
    B, det = b_matrices(mesh.nodes, mesh.elements, points)
    N = shape_functions(points)
    x = np.einsum("pa,mai->mpi", N, mesh.nodes[mesh.elements])
    return Quadrature(
        B=B,
        dA=det * np.asarray(weights)[None, :],
        x=x,
        N=N,
        dofs=element_dofs(mesh.elements),
        n_dofs=mesh.n_dofs,
    )


def gauss_strain(quad: Quadrature, u: np.ndarray) -> np.ndarray:
    """Small strain at all integration points from nodal displacements.

    Parameters
    ----------
    quad : Quadrature
    u : (n_dofs,) or (n, 2) array
        Nodal displacements, mm.

    Returns
    -------
    (n_gp, 3) array
        ``[E11, E22, gamma12]`` (tension-positive, engineering shear), element-major rows.
    """
    ue = np.asarray(u, dtype=np.float64).reshape(-1)[quad.dofs]  # (m, 8)
    return np.einsum("mpij,mj->mpi", quad.B, ue).reshape(-1, 3)
