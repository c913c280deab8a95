"""Renders and figures (taichi_gem.pictures.render, taichi_gem.pictures.figures, probes of taichi-gem run):
the geometry drawn is checked in numpy, the PNGs for content, the specimen curves against
elasticity."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from taichi_gem.pictures import render


def _ink(path, dark=0.8):
    """Fraction of pixels darker than ``dark`` (grey level, 1 = white), and the image's
    grey-level spread."""
    import matplotlib.image as mpimg

    img = mpimg.imread(path)[..., :3]
    grey = img.mean(axis=2)
    return float(np.mean(grey < dark)), float(grey.std())


def assert_pictures(fig, names):
    """Every PNG of ``names`` exists in ``fig`` and is not blank."""
    for name in names:
        assert (fig / name).is_file(), f"missing {name}: {sorted(p.name for p in fig.iterdir())}"
        ink, spread = _ink(fig / name)
        assert ink > 0.02 and spread > 0.05, f"{name} looks blank (ink {ink}, spread {spread})"


def _snapshot(n=4, N=None):
    """A square lattice of n x n unit disks (r = 0.5 mm) with horizontal and vertical
    contacts; N: normal forces of the contacts (default 1 N each)."""
    H = np.eye(2) * n
    s = np.array([[(i + 0.5) / n, (j + 0.5) / n] for j in range(n) for i in range(n)])
    ci, cj, l = [], [], []
    for j in range(n):
        for i in range(n):
            a = j * n + i
            ci += [a, a]
            cj += [j * n + (i + 1) % n, ((j + 1) % n) * n + i]
            l += [[1.0, 0.0], [0.0, 1.0]]
    m = len(ci)
    return {"H": H, "s": s, "r": np.full(n * n, 0.5), "theta": np.zeros(n * n),
            "ci": np.array(ci), "cj": np.array(cj), "l": np.array(l),
            "N": np.ones(m) if N is None else np.asarray(N, dtype=float),
            "T": np.zeros(m), "status": np.ones(m, int), "bond": np.zeros(m, int),
            "cracks": np.zeros((0, 6))}


def test_force_network_bars_have_widths_proportional_to_force():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 10, (30, 2))
    ci = rng.integers(0, 30, 40)
    l = rng.uniform(-1, 1, (40, 2))
    N = rng.uniform(-0.5, 2.0, 40)
    pts, faces, w, keep = render.force_network(x, ci, l, N, width_max=0.3)
    assert np.array_equal(keep, np.nonzero(N > 0)[0]), "only compressed contacts are drawn"
    assert w.max() == pytest.approx(0.3) and np.allclose(w / N[keep], 0.3 / N[keep].max())
    quads = pts[:, :2].reshape(-1, 4, 2)
    e1 = quads[:, 1] - quads[:, 0]
    e2 = quads[:, 3] - quads[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert np.allclose(area, w * np.linalg.norm(l[keep], axis=1), rtol=1e-12)
    mid = quads.mean(axis=1)
    assert np.allclose(mid, x[ci[keep]] + 0.5 * l[keep]), "bars run along the branch vectors"


def test_force_render_ink_grows_with_the_forces(tmp_path):
    """Same lattice: every contact at the largest force vs all but one at 5 % of it; the
    first render carries clearly more black."""
    strong = render.render_forces(_snapshot(), tmp_path / "strong.png", size=(400, 400))
    N = np.full(32, 0.05)
    N[0] = 1.0
    weak = render.render_forces(_snapshot(N=N), tmp_path / "weak.png", size=(400, 400))
    (ink_s, spread_s), (ink_w, _) = _ink(strong, 0.3), _ink(weak, 0.3)  # black bars
    assert spread_s > 0.1, "blank render"
    assert ink_s > 3.0 * ink_w, f"black {ink_s:.3f} (uniform forces) vs {ink_w:.3f} (weak)"


def test_motion_increment_is_the_non_affine_part():
    a = _snapshot()
    b = {k: np.array(v, copy=True) for k, v in a.items()}
    b["H"] = a["H"] @ np.array([[1.01, 0.0], [0.0, 0.98]])  # affine: no arrows
    b["s"][3] += [0.01, 0.0]
    b["theta"][5] = 0.2
    du, dth = render.motion_increment(a, b)
    assert np.allclose(du[3], b["H"] @ [0.01, 0.0]) and np.abs(np.delete(du, 3, 0)).max() == 0
    assert dth[5] == 0.2 and np.count_nonzero(dth) == 1


SCENE = """
[run]
title = "hex-biaxial"
render_steps = [1, 2]
magnify = 20.0

[mesh]
kind = "rectangle"
width_mm = 1.0
height_mm = 2.0
nx = 1
ny = 2

[cells]
packing = "hexagonal"
hex_nx = 4
hex_ny = 4
kn_N_per_mm = 50.0
kt_N_per_mm = 35.0
cn_MPa = 0.5
ct_MPa = 0.5
bonds = "initial"

[solver]
rtol = 1e-8

[path]
waypoints = [1.0]
steps = 2

[[displacement]]
set = "bottom"
component = "y"

[[displacement]]
set = "bottom"
component = "x"

[[displacement]]
set = "top"
component = "x"

[[displacement]]
set = "top"
component = "y"
value_mm = -0.01

[[probe]]
name = "A"
x_mm = 0.5
y_mm = 1.0
"""


def test_run_writes_every_promised_figure(ti_runtime, tmp_path, capsys):
    """A bonded hexagonal specimen compressed by 0.5 %: figures of both render steps exist
    and are not blank; the specimen curve lies between the uniaxial-stress and the
    constrained modulus of the hexagonal lattice, lambda + 2 mu = (sqrt 3 / 4)(3 kn + kt)."""
    from taichi_gem.cli.main import main
    from taichi_gem.pictures.figures import make_figures
    from taichi_gem.io.probes import read_snapshot

    scene = tmp_path / "s.toml"
    scene.write_text(SCENE)
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    assert "pictures in" in capsys.readouterr().out
    fig = out / "figures"
    names = ["specimen_curves.png"] + [
        f"{kind}_step_0000{s}.png" for s in (1, 2)
        for kind in ("field_eps_vol", "field_dev_strain", "probe_A_forces", "probe_A_motion",
                     "probe_A_cracks")]
    assert_pictures(fig, names)
    snap = read_snapshot(out / "probes" / "A" / "step_00002.npz")
    assert snap["step"] == 2 and snap["N"].shape == snap["ci"].shape and len(snap["r"]) == 16

    rows = np.loadtxt(fig / "specimen_curves.csv", delimiter=",", skiprows=1)
    eps, q = rows[1:, 2], rows[1:, 4]
    assert np.allclose(eps, [0.0025, 0.005]), eps
    kn, kt = 50.0, 35.0
    lam, mu = math.sqrt(3) / 4 * (kn - kt), math.sqrt(3) / 4 * (kn + kt)
    M = lam + 2 * mu
    E_uni = M - lam**2 / M
    assert np.all(q / eps >= E_uni * (1 - 1e-3)) and np.all(q / eps <= M), (q / eps, E_uni, M)
    assert make_figures(out, steps=[2]), "re-plotting one step"
    with pytest.raises(ValueError, match="not a run folder"):
        make_figures(tmp_path)


@pytest.mark.float64_only(
    "the example does not run in float32: it generates its 64-disk cell at the generator's "
    "default tolerance 1e-4, which float32 does not resolve in that cell (2.4e-4: refused), "
    "and given 1e-3 the isotropic compression to 0.4 MPa misses its target (S11, S22 = "
    "-0.418, -0.380 MPa after 200 steps, measured)")
def test_biaxial_example_end_to_end(ti_runtime, tmp_path):
    """The reduced biaxial example as the README runs it (1 x 2 elements, 64-disk cells,
    12 load steps to 2.4 %), at two of its three pressures to stay in CI time (0.3 and
    0.4 MPa: the 0.2 MPa run alone takes 3 min, the compressed cells 20-30 s): every run
    finishes with its figures, the Fig. 10 figure is written, each curve starts from
    q = 0 (cells in equilibrium with the confinement: they are the 0.2 MPa cell
    compressed frictionless to S11 = S22 = -p within 2e-3), the deviator is positive under
    compression, and the peak deviator rises with the confining pressure (paper Fig. 10;
    measured 0.625 and 0.737 MPa, 0.410 at 0.2 MPa, on an AMD EPYC; 0.687, 0.769 and
    0.585 on an Intel Xeon with fast_math on, docs/decisions/biaxial-example-cells.md)."""
    from taichi_gem.cli.example import run_biaxial
    from taichi_gem.pictures.figures import specimen_curves

    out = tmp_path / "biaxial"
    folders = run_biaxial(out, [0.3, 0.4], progress=False, log=lambda *a: None)
    assert (out / "figures" / "fig10_specimen_curves.png").is_file()
    peaks = []
    for f, p in zip(folders, (0.3, 0.4)):
        c = specimen_curves(f)
        assert c["lateral_MPa"] == p and np.allclose(c["eps_axial"][-1], 0.024)
        assert abs(c["q"][0]) < 5e-3 * p, f"q at step 0: {c['q'][0]}"
        assert np.all(c["q"][1:] > 0.2 * p), f"deviator under compression {c['q']}"
        peaks.append(c["q"].max())
        for name in ("probe_A_forces_step_00012.png", "probe_B_motion_step_00012.png",
                     "field_dev_strain_step_00012.png", "specimen_curves.png"):
            assert (f / "figures" / name).is_file(), f"{f.name}: missing {name}"
    assert peaks[1] > 1.05 * peaks[0], f"peak deviator does not rise with pressure: {peaks}"
    assert _ink(out / "figures" / "fig10_specimen_curves.png")[1] > 0.05
    # examples/plot_substeps.py draws a load step's sub-steps from the run's substeps.csv,
    # and its q is the one of the specimen curves at the step's end
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "examples" / "plot_substeps.py"
    spec = importlib.util.spec_from_file_location("plot_substeps", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    png = tmp_path / "subs.png"
    assert mod.main([str(folders[0]), "--step", "6", "--out", str(png)]) == 0
    assert _ink(png)[1] > 0.02
    assert mod.main([str(folders[0]), "--step", "99", "--out", str(png)]) == 2
    import csv

    last = [r for r in csv.DictReader(open(folders[0] / "substeps.csv"))
            if r["load_step"] == "6"][-1]
    q6 = -float(last["top_Ry_N"]) / 50.0 - 0.3  # the reduced specimen is 50 mm wide
    assert q6 == pytest.approx(specimen_curves(folders[0])["q"][6], rel=1e-9, abs=1e-12)


def test_the_biaxial_examples_share_one_retry_policy():
    """The shipped scenes' [solver] holds at most rtol and max_bisections and their [cells]
    only physics: the reduced example (the README's) and the full one (512 Gauss points)
    run with the same defaults of every retry mechanism, only rtol differs."""
    import tomllib

    from taichi_gem.cli.example import biaxial_scene, scene_path
    from taichi_gem.io.scene import CELL_SOLVER_KEYS, parse_scene

    for name in ("biaxial", "bending"):
        data = tomllib.loads(scene_path(name).read_text())
        assert set(data.get("solver", {})) <= {"rtol", "max_bisections"}, (name, data["solver"])
        assert not set(data["cells"]) & set(CELL_SOLVER_KEYS), (name, data["cells"])
    full = parse_scene(biaxial_scene(0.2, "default", True), "full", ".")
    small = parse_scene(biaxial_scene(0.2, "default", False), "reduced", ".")
    assert (full.mesh.nx, full.mesh.ny, full.path.steps) == (8, 16, (24,))
    assert (small.mesh.nx, small.mesh.ny, small.path.steps) == (1, 2, (12,))
    assert (full.solver.rtol, small.solver.rtol) == (3e-4, 1e-6)
    assert replace(full.solver, rtol=0, utol=0) == replace(small.solver, rtol=0, utol=0)
    assert full.cells.tangent_lu and small.cells.tangent_lu
    assert (full.solver.backtracks, full.solver.max_strain_growth, full.solver.cell_substeps,
            full.solver.carry_substep, full.solver.path_following,
            full.solver.rescue_tol_stall) == (3, 2.0, 8, True, 40, 0.05)
    assert full.solver.strain_tol == 0.0
