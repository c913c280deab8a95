"""End-to-end check of the RVE qualification study (paper 4.1), reduced size.

Runs examples/rve_qualification.py with reduced=True (A100 + lambdas 0.2, 0.3, 0.4 of
Series A and B, |xi| up to 0.003) and checks the physics it can.
"""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import ARCH
from taichi_gem.cell import solver as cell_solver

ROOT = Path(__file__).resolve().parents[1]

# the tests of the study itself
STUDY = pytest.mark.float64_only(
    "the study cuts its sub-cells from the 1600-disk reference at the generator's default "
    "tolerance 1e-4, below what float32 resolves in them (2.4e-4 in the 8 mm sub-cells: "
    "refused)")


def _load_example():
    spec = importlib.util.spec_from_file_location(
        "rve_qualification", ROOT / "examples" / "rve_qualification.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def study(ti_runtime, tmp_path_factory):
    mod = _load_example()
    res = mod.run(reduced=True, arch=ARCH, log=lambda *a: None)
    out = tmp_path_factory.mktemp("rveq")
    files = mod.render(res, out)
    return mod, res, files


@STUDY
def test_layout(study):
    _, res, files = study
    assert res["models"][0] == "A100"
    assert res["n_disks"][0] == 1600
    assert len(res["xi"]) == 3
    assert {"A", "B"} <= set(res["series"])
    for f in files:
        assert Path(f).exists() and Path(f).stat().st_size > 0


@STUDY
def test_fabric_of_reference_is_isotropic(study):
    _, res, _ = study
    assert 0.0 <= res["fabric_anisotropy"][0] < 0.03
    # both copies of a cell carry the same contacts
    np.testing.assert_allclose(res["fabric_anisotropy"], res["fabric_anisotropy_copy"],
                               atol=1e-12)


@STUDY
def test_stresses_compressive_and_growing(study):
    _, res, _ = study
    SV = np.array(res["stress_V"])  # (T, M, 2, 2)
    SH = np.array(res["stress_H"])
    ok = ~np.isnan(SV[:, :, 0, 0]).any(axis=0) & ~np.isnan(SH[:, :, 0, 0]).any(axis=0)
    assert ok.sum() >= 4, "most cells must reach the end of the reduced path"
    for S, k in ((SV, 0), (SH, 1)):
        s = S[:, ok]
        assert np.all(s[:, :, 0, 0] < 0) and np.all(s[:, :, 1, 1] < 0)
        # the loaded component grows in magnitude with |xi|
        comp = -s[:, :, k, k]
        assert np.all(np.diff(comp, axis=0) > 0)
        assert np.all(comp[-1] > 0.2)
    norms = np.array(res["S_bar"])[:, ok]
    assert np.all(np.diff(norms, axis=0) > 0)


@STUDY
def test_indicators(study):
    _, res, _ = study
    Sdim = np.array(res["Sigma_dim"])
    Siso = np.array(res["Sigma_iso"])
    reached = ~np.isnan(np.array(res["S_bar"]))
    assert np.all(np.isfinite(Sdim[reached])) and np.all(Sdim[reached] >= 0)
    assert np.all(np.isfinite(Siso[reached])) and np.all(Siso[reached] >= 0)
    names = res["models"]
    for t, ref in enumerate(res["reference_model"]):
        assert Sdim[t, names.index(ref)] == 0.0
    assert all(reached[:, 0]), (
        "A100 did not reach |xi| = 0.003 (the 1600-disk reference cell stalled); "
        f"Sigma_dim then refers to {res['reference_model'][-1]}")
    assert np.all(Sdim[:, 0] == 0.0)
    assert math.isfinite(Siso[-1, 0]) and Siso[-1, 0] < 0.05


def test_loading_resumes_bitwise_from_its_progress_file(ti_runtime, tmp_path):
    """A study killed after some |xi| targets and started again with the same progress
    file ends with the same stresses, bit for bit, as one that never stopped."""
    from taichi_gem.packing import disks as packing, generate
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings

    mod = _load_example()
    pk = packing.read_packing(generate.default_packing_path())
    dirs = np.zeros((2, 2, 2))
    dirs[0, 0, 0] = dirs[1, 1, 1] = 1.0
    targets = [1e-3, 2e-3, 3e-3]

    def batch():
        b = CellBatch([pk, pk], ContactParams(kn=50.0, kt=35.0, phi_deg=25.0),
                      SolverSettings(tol_eq=1e-6))
        assert all(cell_solver.solve_step(b, np.zeros((2, 2))).converged)
        b.commit()
        return b

    quiet = lambda *a: None  # noqa: E731
    S_ref = mod._load_path(batch(), dirs, targets, quiet)[0]
    prog = tmp_path / "progress.npz"
    mod._load_path(batch(), dirs, targets[:2], quiet, progress=prog, key="k")  # "killed"
    lines = []
    S, _, _, n_sub, _, failed = mod._load_path(batch(), dirs, targets, lines.append,
                                               progress=prog, key="k")
    assert any("resumed after |xi| = 0.0020" in s for s in lines)
    assert not failed.any() and n_sub.min() >= 3
    np.testing.assert_array_equal(S, S_ref)
    # a progress file of another study (other key) is not used
    lines.clear()
    mod._load_path(batch(), dirs, targets[:1], lines.append, progress=prog, key="other")
    assert not any("resumed" in s for s in lines)
