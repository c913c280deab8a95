"""taichi_gem.macro.elements / taichi_gem.macro.assembly: closed forms (patch test), rates (manufactured solution)."""

import dataclasses

import numpy as np
import pytest

from taichi_gem.macro import (
    Dirichlet,
    LinearElastic,
    Loads,
    assemble_internal_force,
    assemble_stiffness,
    b_matrices,
    gauss_strain,
    initial_state,
    quadrature,
    rectangle,
    shape_functions,
    solve_step,
)

LAM, MU = 1.5, 1.0  # MPa
C_PS = np.array([[LAM + 2 * MU, LAM, 0], [LAM, LAM + 2 * MU, 0], [0, 0, MU]])


def distorted_mesh(nx=3, ny=3, Lx=2.0, Ly=1.5, amount=0.3, seed=1):
    """A rectangle mesh whose interior nodes are moved irregularly (still convex quads)."""
    m = rectangle(Lx, Ly, nx, ny)
    rng = np.random.default_rng(seed)
    boundary = np.unique(np.concatenate(list(m.node_sets.values())))
    interior = np.setdiff1d(np.arange(m.n_nodes), boundary)
    h = np.array([Lx / nx, Ly / ny])
    nodes = m.nodes.copy()
    nodes[interior] += amount * h * rng.uniform(-1, 1, (len(interior), 2))
    return dataclasses.replace(m, nodes=nodes), boundary, interior


def test_shape_functions_partition_of_unity_and_b_of_rigid_motion():
    xi = np.random.default_rng(0).uniform(-1, 1, (7, 2))
    N = shape_functions(xi)
    assert np.allclose(N.sum(axis=1), 1.0), f"sum N = {N.sum(axis=1)}"
    mesh, _, _ = distorted_mesh()
    B, det = b_matrices(mesh.nodes, mesh.elements, xi)
    assert np.all(det > 0), f"min det J {det.min()}"
    x = mesh.nodes
    for u in (np.tile([0.3, -0.2], mesh.n_nodes), np.column_stack([-x[:, 1], x[:, 0]]).ravel()):
        E = np.einsum("mpij,mj->mpi", B, u[quadrature(mesh).dofs])
        assert np.abs(E).max() < 1e-13, f"rigid motion strains {np.abs(E).max():.3e}"


def test_tangent_is_symmetric_and_matches_internal_force():
    mesh, _, _ = distorted_mesh()
    quad = quadrature(mesh)
    K = assemble_stiffness(quad, C_PS)
    asym = abs(K - K.T).max()
    assert asym < 1e-12, f"|K - K^T| = {asym:.3e}"
    u = np.random.default_rng(2).normal(size=mesh.n_dofs)
    f = assemble_internal_force(quad, gauss_strain(quad, u) @ C_PS.T)
    err = np.abs(K @ u - f).max()
    assert err < 1e-12, f"K u vs f_int(C B u): {err:.3e}"


def test_patch_test_distorted_mesh():
    """Linear boundary displacement -> exact linear field, constant stress (to 1e-10)."""
    mesh, boundary, interior = distorted_mesh()
    assert len(interior) == 4
    G = np.array([[1.0e-3, -2.0e-3], [3.0e-3, 0.5e-3]])  # du_i/dx_j
    c = np.array([0.01, -0.02])
    exact = c + mesh.nodes @ G.T
    dirichlet = [Dirichlet(boundary, i, exact[boundary, i]) for i in (0, 1)]
    material = LinearElastic(mesh.n_gp, LAM, MU)
    res = solve_step(mesh, material, initial_state(mesh, material), Loads(dirichlet))
    assert res.converged, res.message
    err_u = np.abs(res.displacement - exact).max()
    assert err_u < 1e-10, f"patch test displacement error {err_u:.3e} mm"
    E = np.array([G[0, 0], G[1, 1], G[0, 1] + G[1, 0]])
    err_s = np.abs(res.stress - C_PS @ E).max()
    assert err_s < 1e-10, f"patch test stress error {err_s:.3e} MPa"
    err_e = np.abs(res.strain - E).max()
    assert err_e < 1e-10, f"patch test strain error {err_e:.3e}"


# manufactured solution u_i = A_i sin(a_i x + p_i) sin(b_i y + q_i), b = -div sigma(u)
PAR = np.array([[0.02, 2.1, 0.3, 1.7, 0.2], [-0.015, 1.4, 0.5, 2.6, 0.1]])  # A, a, p, b, q


def exact_u(x):
    A, a, p, b, q = PAR.T
    return A * np.sin(a * x[:, :1] + p) * np.sin(b * x[:, 1:] + q)


def exact_grad(x):
    """(k, 2, 2) du_i / dx_j."""
    A, a, p, b, q = PAR.T
    sx, cx = np.sin(a * x[:, :1] + p), np.cos(a * x[:, :1] + p)
    sy, cy = np.sin(b * x[:, 1:] + q), np.cos(b * x[:, 1:] + q)
    return np.stack([A * a * cx * sy, A * b * sx * cy], axis=-1)


def body_force(x):
    A, a, p, b, q = PAR.T
    u = exact_u(x)
    cx = np.cos(a * x[:, :1] + p)
    cy = np.cos(b * x[:, 1:] + q)
    u_xx, u_yy, u_xy = -(a**2) * u, -(b**2) * u, A * a * b * cx * cy
    div1 = (LAM + 2 * MU) * u_xx[:, 0] + MU * u_yy[:, 0] + (LAM + MU) * u_xy[:, 1]
    div2 = (LAM + 2 * MU) * u_yy[:, 1] + MU * u_xx[:, 1] + (LAM + MU) * u_xy[:, 0]
    return -np.column_stack([div1, div2])


GAUSS3 = np.sqrt(0.6) * np.array([-1.0, 0.0, 1.0])
W3 = np.array([5.0, 8.0, 5.0]) / 9.0
XI3 = np.array([[s, t] for t in GAUSS3 for s in GAUSS3])
WXI3 = np.array([ws * wt for wt in W3 for ws in W3])


def errors(mesh, u):
    """L2 displacement error and energy-norm error, with a 3x3 rule (no superconvergence)."""
    B, det = b_matrices(mesh.nodes, mesh.elements, XI3)
    N = shape_functions(XI3)
    X = mesh.nodes[mesh.elements]
    x = np.einsum("pa,mai->mpi", N, X).reshape(-1, 2)
    ue = u.reshape(-1, 2)[mesh.elements]  # (m, 4, 2)
    uh = np.einsum("pa,mai->mpi", N, ue).reshape(-1, 2)
    Eh = np.einsum("mpij,mj->mpi", B, ue.reshape(len(ue), 8)).reshape(-1, 3)
    g = exact_grad(x)
    E = np.column_stack([g[:, 0, 0], g[:, 1, 1], g[:, 0, 1] + g[:, 1, 0]])
    w = (det * WXI3).ravel()
    e_l2 = np.sqrt(np.sum(w * np.sum((exact_u(x) - uh) ** 2, axis=1)))
    dE = E - Eh
    e_en = np.sqrt(np.sum(w * np.einsum("ki,ij,kj->k", dE, C_PS, dE)))
    return e_l2, e_en


def test_manufactured_solution_convergence_rates():
    hs, l2, en = [], [], []
    for n in (4, 8, 16, 32):
        mesh = rectangle(1.0, 1.5, n, int(1.5 * n))
        boundary = np.unique(np.concatenate(list(mesh.node_sets.values())))
        ub = exact_u(mesh.nodes[boundary])
        loads = Loads([Dirichlet(boundary, i, ub[:, i]) for i in (0, 1)], body_force=body_force)
        material = LinearElastic(mesh.n_gp, LAM, MU)
        res = solve_step(mesh, material, initial_state(mesh, material), loads)
        assert res.converged and res.iterations == 1, (res.message, res.iterations)
        e = errors(mesh, res.u)
        hs.append(1.0 / n)
        l2.append(e[0])
        en.append(e[1])
    rate_l2 = np.polyfit(np.log(hs), np.log(l2), 1)[0]
    rate_en = np.polyfit(np.log(hs), np.log(en), 1)[0]
    assert 1.8 <= rate_l2 <= 2.3, f"L2 rate {rate_l2:.3f}, errors {l2}"
    assert 0.9 <= rate_en <= 1.2, f"energy rate {rate_en:.3f}, errors {en}"
    assert l2[-1] < 1e-3 * np.abs(PAR[:, 0]).max(), f"finest L2 error {l2[-1]:.3e}"


@pytest.mark.parametrize("thickness", [1.0, 2.5])
def test_body_force_total_equals_integral(thickness):
    from taichi_gem.macro import assemble_body_force

    mesh, _, _ = distorted_mesh()
    f = assemble_body_force(quadrature(mesh), np.array([0.3, -0.7]), thickness)
    area = 2.0 * 1.5
    got = np.array([f[0::2].sum(), f[1::2].sum()])
    assert np.allclose(got, np.array([0.3, -0.7]) * area * thickness), f"total {got}"
