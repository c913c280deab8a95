"""The bending example (paper 4.3) end to end in its reduced size (4 x 1 elements, 16
Gauss points with 200-disk bonded cells): loading by a displacement of the right face,
unloading to zero load, figures, and the physics the paper reports."""

import numpy as np
import pytest

from test_figures import assert_pictures

pytestmark = pytest.mark.float64_only(
    "the example's unloading to zero load: the macro Newton's float32 force floor (100 eps "
    "kn L = 0.095 N for the 80 mm beam at kn = 100 N/mm, fe2.force_floor) is above the "
    "beam's peak reaction (0.028 N), so near zero load the reaction is float32 noise (about "
    "5e-4 N) and never meets the zero-load tolerance 1e-3 of the peak (measured: 6.7e-3 "
    "after 18 unloading steps)")


@pytest.fixture(scope="module")
def bending(ti_runtime, tmp_path_factory):
    from taichi_gem.cli.example import run_bending

    out = run_bending(tmp_path_factory.mktemp("bending"), progress=False, log=lambda *a: None)
    rows = np.genfromtxt(out / "figures" / "load_curve.csv", delimiter=",", names=True)
    return out, rows


def test_every_promised_figure_is_written_and_not_blank(bending):
    out, rows = bending
    last = int(rows["step"][-1])
    fig = out / "figures"
    names = ["load_curve.png"] + [
        f"{kind}_step_{s:05d}.png" for s in (4, 7, 10, last)
        for kind in ("field_dev_strain", "field_dev_stress", "probe_A_cracks", "probe_B_cracks",
                     "probe_A_forces")]
    assert_pictures(fig, names)


def test_linear_then_jagged_loading_and_unloading_to_zero_load(bending):
    """Linear at first (cohesion delays slip: the first four steps on one line to 0.5 %),
    then the load drops at least once while the displacement still grows (bond breakage),
    and the unloading ends at zero load (1e-3 of the peak) with a residual displacement."""
    _, rows = bending
    lam, u, R = rows["load_factor"], rows["u"], rows["load"]
    peak = int(np.argmax(lam))
    assert lam[peak] == 1.0 and peak == 10
    k0 = R[1] / u[1]
    np.testing.assert_allclose(R[1:5] / u[1:5], k0, rtol=5e-3)
    dR = np.diff(R[:peak + 1])
    assert np.any(dR < -0.05 * R.max()), f"no drop in the loading curve: {R[:peak + 1]}"
    # the first crack where a four times finer load path puts it: that path rises to 0.066
    # N/mm at U = 0.181 mm, these ten steps to 0.0626 at 0.175 mm; cells started from the
    # extrapolated fluctuation cracked a step early, at 0.0598 (solver.predictor_of)
    assert R[:peak + 1].max() >= 0.061, R[:peak + 1]
    assert R[-1] <= 1e-3 * R[peak], R[-1]
    assert u[-1] > 0.1 * u[peak], f"no residual displacement: {u[-1]} of {u[peak]}"
    assert np.all(np.abs(np.diff(lam[peak:])) <= 0.1 + 1e-12), "unloading steps > loading steps"
    # unloading is much softer than the initial loading (damage), and close to linear
    k_un = (R[peak] - R[-1]) / (u[peak] - u[-1])
    assert k_un < 0.8 * k0


def test_bonds_break_and_more_at_the_stretched_point_b(bending):
    from taichi_gem.io.probes import read_snapshot

    out, rows = bending
    last = int(rows["step"][-1])
    n = {}
    for name in "AB":
        snap = read_snapshot(out / "probes" / name / f"step_{last:05d}.npz")
        n[name] = len(snap["cracks"])
    assert n["B"] > 0 and n["B"] > 2 * n["A"], n
