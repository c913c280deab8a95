"""Vectorised assembly of the global tangent and force vectors (scipy.sparse).

All per-point arrays are element-major: row ``e*p + g`` belongs to element ``e``, Gauss
point ``g`` (``p = 4`` for the 2x2 rule), the order of :func:`taichi_gem.macro.elements.gauss_strain`.
Thickness ``t`` (mm) multiplies every integral; DESIGN.md fixes t = 1 mm.

With ``B`` the strain-displacement matrices and ``dA`` the area weights:

- tangent           ``K = sum_gp  B^T C B  dA t``          (N/mm)
- internal force    ``f_int = sum_gp  B^T Sigma dA t``      (N), Sigma tension-positive MPa
- body force        ``f_b,a = sum_gp  N_a b dA t``          (N), b in N/mm³
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp

from taichi_gem.macro.elements import Quadrature

__all__ = ["assemble_stiffness", "assemble_internal_force", "assemble_body_force"]


def _per_point(a: np.ndarray, quad: Quadrature, tail: tuple, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    m, p = quad.dA.shape
    if a.shape == tail:
        a = np.broadcast_to(a, (m * p,) + tail)
    if a.shape != (m * p,) + tail:
        raise ValueError(f"{what} must have shape {(m * p,) + tail}, got {a.shape}")
    return a.reshape((m, p) + tail)


def assemble_stiffness(quad: Quadrature, C: np.ndarray, thickness: float = 1.0) -> sp.csr_matrix:
    """Global tangent stiffness from per-Gauss-point tangents.

    Parameters
    ----------
    quad : Quadrature
    C : (n_gp, 3, 3) or (3, 3) array
        Tangent ``dSigma/dE`` in Voigt order [11, 22, 12] (engineering shear), MPa.
    thickness : float
        Out-of-plane thickness, mm.

    Returns
    -------
    (n_dofs, n_dofs) scipy.sparse.csr_matrix
        N/mm. Symmetric when every C is.
    """
    C = _per_point(C, quad, (3, 3), "tangent C")
    Ke = np.einsum("mpki,mpkl,mplj,mp->mij", quad.B, C, quad.B, quad.dA * thickness)
    rows = np.broadcast_to(quad.dofs[:, :, None], Ke.shape).ravel()
    cols = np.broadcast_to(quad.dofs[:, None, :], Ke.shape).ravel()
    n = quad.n_dofs
    return sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def assemble_internal_force(
    quad: Quadrature, stress: np.ndarray, thickness: float = 1.0
) -> np.ndarray:
    """Internal nodal forces ``f_int = sum B^T Sigma dA t``.

    Parameters
    ----------
    quad : Quadrature
    stress : (n_gp, 3) array
        Cauchy stress ``[S11, S22, S12]``, MPa, tension-positive.
    thickness : float
        mm.

    Returns
    -------
    (n_dofs,) array
        N; the force the body's stress exerts on the nodes (equals external force plus
        reactions at equilibrium).
    """
    S = _per_point(stress, quad, (3,), "stress")
    fe = np.einsum("mpki,mpk,mp->mi", quad.B, S, quad.dA * thickness)
    return np.bincount(quad.dofs.ravel(), fe.ravel(), minlength=quad.n_dofs)


def assemble_body_force(
    quad: Quadrature,
    b: np.ndarray | Callable[[np.ndarray], np.ndarray],
    thickness: float = 1.0,
) -> np.ndarray:
    """Consistent nodal forces of a body force density.

    Parameters
    ----------
    quad : Quadrature
    b : (n_gp, 2) or (2,) array, or callable
        Body force per unit volume, N/mm³; a callable maps Gauss-point coordinates
        (n_gp, 2) mm to (n_gp, 2).
    thickness : float
        mm.

    Returns
    -------
    (n_dofs,) array
        N.
    """
    if callable(b):
        b = b(quad.x.reshape(-1, 2))
    b = _per_point(b, quad, (2,), "body force")
    fe = np.einsum("pa,mpi,mp->mai", quad.N, b, quad.dA * thickness).reshape(len(quad.dofs), 8)
    return np.bincount(quad.dofs.ravel(), fe.ravel(), minlength=quad.n_dofs)
