"""taichi_gem.macro.bc: load signs, consistent edge forces, reactions and closed-form columns."""

import numpy as np
import pytest

from taichi_gem.macro import (
    Dirichlet,
    LinearElastic,
    Loads,
    NodalForce,
    Pressure,
    Traction,
    constrained_dofs,
    edge_forces,
    initial_state,
    lame_parameters,
    rectangle,
    solve_path,
    solve_step,
)

LAM, MU = lame_parameters(100.0, 0.3)  # MPa


def totals(f):
    return np.array([f[0::2].sum(), f[1::2].sum()])


@pytest.mark.parametrize(
    "side, expected", [("left", [1, 0]), ("right", [-1, 0]), ("bottom", [0, 1]), ("top", [0, -1])]
)
def test_positive_pressure_pushes_inward(side, expected):
    mesh = rectangle(2.0, 3.0, 4, 3)
    length = 3.0 if side in ("left", "right") else 2.0
    f = edge_forces(mesh, Pressure(side, 0.2), thickness=1.5)
    got = totals(f)
    assert np.allclose(got, 0.2 * length * 1.5 * np.array(expected)), f"{side}: total {got} N"


def test_linear_traction_gives_exact_consistent_forces():
    """2-point Gauss integrates linear x linear exactly: total force and moment."""
    mesh = rectangle(1.0, 2.0, 1, 5)
    p = lambda x: 0.1 + 0.3 * x[:, 1]  # MPa, hydrostatic-like along the right face
    f = edge_forces(mesh, Pressure("right", p))
    F = -(0.1 * 2.0 + 0.3 * 2.0**2 / 2)  # x force, N
    M = -(0.1 * 2.0**2 / 2 + 0.3 * 2.0**3 / 3)  # moment about the origin of f_x * y (sign -)
    got_F = f[0::2].sum()
    got_M = np.sum(mesh.nodes[:, 1] * f[0::2])
    assert np.isclose(got_F, F) and np.isclose(got_M, M), f"F {got_F} vs {F}, M {got_M} vs {M}"
    assert np.allclose(f[1::2], 0.0), "pressure on a vertical face gave y forces"
    g = edge_forces(mesh, Traction("right", lambda x: np.column_stack([0 * x[:, 0], p(x)])))
    assert np.isclose(g[1::2].sum(), -F), f"shear traction total {g[1::2].sum()}"


def test_constrained_dofs_and_conflicts():
    mesh = rectangle(1.0, 1.0, 2, 2)
    dofs, vals = constrained_dofs(
        mesh, [Dirichlet("bottom", 1, 0.0), Dirichlet("left", 1, 0.0), Dirichlet([0], 0, 0.5)]
    )
    assert dofs.tolist() == [0, 1, 3, 5, 7, 13], dofs
    assert vals.tolist() == [0.5, 0, 0, 0, 0, 0], vals
    with pytest.raises(ValueError, match="prescribed twice"):
        constrained_dofs(mesh, [Dirichlet("bottom", 1, 0.0), Dirichlet("left", 1, 0.1)])


def column_loads(p, W):
    return Loads([Dirichlet("bottom", 1, 0.0), Dirichlet([0], 0, 0.0)], [Pressure("top", p)])


@pytest.mark.parametrize("thickness", [1.0, 2.0])
def test_uniaxial_stress_column_closed_form(thickness):
    """Plane strain, lateral faces free, bottom on rollers: S22 = -p, S11 = 0 exactly."""
    W, H, p = 1.0, 3.0, 0.25
    mesh = rectangle(W, H, 2, 6)
    material = LinearElastic(mesh.n_gp, LAM, MU)
    res = solve_step(mesh, material, initial_state(mesh, material), column_loads(p, W),
                     thickness=thickness)
    assert res.converged, res.message
    det = 4 * MU * (LAM + MU)
    e22, e11 = -p * (LAM + 2 * MU) / det, p * LAM / det
    exact = mesh.nodes * np.array([e11, e22])
    err = np.abs(res.displacement - exact).max()
    assert err < 1e-12, f"column displacement error {err:.3e} mm (top uy {res.displacement[-1]})"
    assert np.allclose(res.stress, [0, -p, 0], atol=1e-12), f"stress {res.stress[:2]}"
    R = totals(res.reactions)
    assert np.allclose(R, [0, p * W * thickness], atol=1e-12), f"reactions {R} N"


def test_reactions_balance_loads_force_and_moment():
    """Clamped base, mixed loads: sum(f_ext + r) = 0 and zero net moment."""
    mesh = rectangle(2.0, 1.0, 6, 3)
    loads = Loads(
        [Dirichlet("bottom", 0, 0.0), Dirichlet("bottom", 1, 0.0)],
        [Traction("top", [0.05, -0.1]), Pressure("right", lambda x: 0.2 * x[:, 1]),
         NodalForce([mesh.n_nodes - 1], 0, 0.03)],
        body_force=np.array([0.0, -0.02]),
    )
    material = LinearElastic(mesh.n_gp, LAM, MU)
    res = solve_step(mesh, material, initial_state(mesh, material), loads)
    assert res.converged, res.message
    f = (res.f_ext + res.reactions).reshape(-1, 2)
    net = f.sum(axis=0)
    moment = np.sum(mesh.nodes[:, 0] * f[:, 1] - mesh.nodes[:, 1] * f[:, 0])
    scale = np.abs(res.reactions).sum()
    assert scale > 0.1, f"reactions too small to test: {scale}"
    assert np.allclose(net, 0, atol=1e-12 * scale), f"net force {net} N"
    assert abs(moment) < 1e-12 * scale, f"net moment {moment} N mm"
    free = np.setdiff1d(np.arange(mesh.n_dofs), constrained_dofs(mesh, loads.dirichlet)[0])
    assert np.all(res.reactions[free] == 0), "reactions on free dofs"


def test_prestressed_biaxial_path_closed_form():
    """Confined at p (stress0 = -p I, pressure p on right and top): equilibrium at u = 0;
    then the top moves down with the side pressure held: S11 = -p, S22 from plane strain."""
    W, H, p, strain = 1.0, 2.0, 0.2, 0.01
    mesh = rectangle(W, H, 2, 4)
    material = LinearElastic(mesh.n_gp, LAM, MU, stress0=[-p, -p, 0.0])
    base = [Dirichlet("bottom", 1, 0.0), Dirichlet("left", 0, 0.0)]
    confined = Loads(base, [Pressure("right", p), Pressure("top", p)])
    res0 = solve_step(mesh, material, initial_state(mesh, material), confined)
    assert res0.converged and np.abs(res0.u).max() < 1e-14, (res0.message, np.abs(res0.u).max())
    assert res0.iterations == 1, res0.iterations
    material.commit()

    def loading(lam):
        top = Dirichlet("top", 1, -lam * strain * H)
        return Loads(base + [top], [Pressure("right", p)])

    path = solve_path(mesh, material, loading, [0.5, 1.0], state=res0.state)
    last = path.results[-1]
    d_s22 = -strain * 4 * MU * (LAM + MU) / (LAM + 2 * MU)
    assert np.allclose(last.stress[:, 0], -p, atol=1e-12), f"S11 {last.stress[:4, 0]}"
    assert np.allclose(last.stress[:, 1], -p + d_s22, atol=1e-12), f"S22 {last.stress[:4, 1]}"
    top_force = last.reactions[2 * mesh.node_sets["top"] + 1].sum()  # N, on the body
    axial = -top_force / W  # compression-positive axial stress
    assert np.isclose(axial, p - d_s22), f"axial stress from reactions {axial} MPa"
