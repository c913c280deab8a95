"""Cached kernel launches (taichi_gem/runtime/launch.py): the same kernel on the same data as
Taichi's own launch path, bit for bit, and no stale entry."""

import gc

import numpy as np
import pytest
import taichi as ti

from taichi_gem.runtime import backend
import launch_kernels as lk
from conftest import tol
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent


@pytest.fixture
def counted(ti_runtime, monkeypatch):
    """Count the calls of each test kernel that go through Taichi's own path."""
    if not ti_runtime.on_cpu:
        pytest.skip("cached launches are a CPU-backend path")
    calls = {}
    for k in (lk.axpy_k, lk.scaled_copy):
        k.cache.clear()
        inner = k.wrapped

        def wrapped(*args, _inner=inner, _name=k.__name__, **kw):
            calls[_name] = calls.get(_name, 0) + 1
            return _inner(*args, **kw)

        monkeypatch.setattr(k, "wrapped", wrapped)
    monkeypatch.setattr(backend, "FAST_LAUNCH", True)
    return calls


def test_repeated_launches_skip_taichis_path_and_compute_the_same(ti_runtime, counted,
                                                                   monkeypatch):
    """Only the first launch with given arrays goes through Taichi; later ones, with
    other float and int arguments, give exactly Taichi's numbers (and NumPy's)."""
    rng = np.random.default_rng(1)
    xv = rng.uniform(-1, 1, 37)
    out = {}
    for fast in (True, False):
        monkeypatch.setattr(backend, "FAST_LAUNCH", fast)
        x = ti.ndarray(ti.f64, shape=37)
        y = ti.ndarray(ti.f64, shape=37)
        x.from_numpy(xv)
        y.fill(0.0)
        for a, k in ((0.5, 1), (-1.25, 3), (2.0, -7)):
            lk.axpy_k(x, y, a, k, True)
        out[fast] = y.to_numpy()
    assert counted["axpy_k"] == 1 + 3, counted  # fast: the first call only; Taichi: all
    ref = np.zeros(37)
    for a, k in ((0.5, 1), (-1.25, 3), (2.0, -7)):
        ref += a * xv + k
    assert np.array_equal(out[True], out[False])
    assert np.array_equal(out[True], ref)


def test_numpy_arguments_are_set_at_every_launch(ti_runtime, counted):
    """A NumPy argument is keyed by dtype and number of dimensions, its pointer and shape
    set at every launch: a fresh output array gets the values (the old one keeps its
    own), a shorter one only its length; another dtype compiles its own instance."""
    src = ti.ndarray(ti.f64, shape=5)
    src.from_numpy(np.arange(5.0))
    first = np.zeros(5)
    lk.scaled_copy(src, first, 2.0)
    second = np.zeros(5)
    lk.scaled_copy(src, second, 3.0)
    guard = np.full(6, -1.0)
    three = guard[1:4]  # a view: the launch must not write past its 3 values
    lk.scaled_copy(src, three, 0.5)
    assert counted["scaled_copy"] == 1, counted
    assert np.array_equal(first, 2.0 * np.arange(5)) and np.array_equal(second, 3.0 * np.arange(5))
    assert np.array_equal(guard, [-1.0, 0.0, 0.5, 1.0, -1.0, -1.0])
    ints = np.zeros(5, dtype=np.int32)
    lk.scaled_copy(src, ints, 1.0)
    assert counted["scaled_copy"] == 2 and np.array_equal(ints, np.arange(5))
    srcv = np.array([3.0, 1.0, 2.0])
    dst = ti.ndarray(ti.f64, shape=3)
    for a in (1.0, -2.0):  # a NumPy source, a Taichi destination
        lk.scaled_copy(srcv, dst, a)
        assert np.array_equal(dst.to_numpy(), a * srcv)
    assert counted["scaled_copy"] == 3
    strided = np.arange(6.0)[::2]  # not contiguous: Taichi's path (which refuses it)
    with pytest.raises(ValueError):
        lk.scaled_copy(strided, dst, 1.0)
    assert counted["scaled_copy"] == 4


def test_an_entry_goes_with_its_ndarray(ti_runtime, counted):
    """An entry holding a collected Taichi ndarray is dropped, so a new array that
    reuses its id can never launch with the old one's memory."""
    x = ti.ndarray(ti.f64, shape=8)
    y = ti.ndarray(ti.f64, shape=8)
    x.fill(1.0)
    y.fill(0.0)
    lk.axpy_k(x, y, 1.0, 0, True)
    assert len(lk.axpy_k.cache) == 1
    del x
    gc.collect()
    assert len(lk.axpy_k.cache) == 0
    for _ in range(3):  # new arrays, possibly at the old ids: always the right data
        x = ti.ndarray(ti.f64, shape=8)
        x.fill(2.0)
        y.fill(0.0)
        lk.axpy_k(x, y, 1.0, 1, True)
        assert np.array_equal(y.to_numpy(), np.full(8, 3.0))
        del x
        gc.collect()


def test_switched_off_every_launch_goes_through_taichi(ti_runtime, counted, monkeypatch):
    monkeypatch.setattr(backend, "FAST_LAUNCH", False)
    x = ti.ndarray(ti.f64, shape=4)
    y = ti.ndarray(ti.f64, shape=4)
    x.fill(1.0)
    y.fill(0.0)
    for _ in range(3):
        lk.axpy_k(x, y, 1.0, 0, False)
    assert counted["axpy_k"] == 3 and not lk.axpy_k.cache
    assert np.array_equal(y.to_numpy(), np.full(4, 3.0))


def test_a_sub_stepped_batch_gives_the_same_bits(ti_runtime, monkeypatch):
    """The whole cell solver with cached launches and with Taichi's own: a step that
    sends cells into sub-steps in a compact batch (one of them failing at the last), the
    tangent after it and a FIRE relaxation of shaken cells: the same bits."""
    from cells import jammed_hex

    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.cell.params import ContactParams, SolverSettings
    from taichi_gem.cell.relax import relax

    cells = [jammed_hex(6, 6, seed=3), jammed_hex(8, 6, seed=8), jammed_hex(6, 6, seed=6)]
    settings = SolverSettings(max_substeps=2, compact_fraction=0.9, max_newton=25)
    # float32 (other floors, other paths): 1.2e-2 gives the same mix, a cell sub-stepped
    # and one failing (measured; 1e-2 and 1.4e-2 do not)
    step = tol(2e-2, 1.2e-2)
    out = {}
    for fast in (True, False):
        monkeypatch.setattr(backend, "FAST_LAUNCH", fast)
        b = CellBatch(cells, ContactParams(kn=50.0, kt=35.0, phi_deg=25.0), settings)
        assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
        b.commit()
        rep = cell_solver.solve_step(b, step * np.array([[1.0, 0.8], [0.8, -2.0]]))
        got = [b.stress_voigt(), rep.iterations, rep.converged, rep.substeps, consistent_tangent(b)]
        b.revert()
        du = b.du.to_numpy()
        du += 0.02 * b.r.to_numpy()[:, None] * np.random.default_rng(4).uniform(-1, 1, du.shape)
        b.du.from_numpy(du)
        got.append(relax(b, np.ones(3, bool), 1e-6, np.array([300, 57, 1000])))
        got += [b.du.to_numpy(), b.res.to_numpy()]
        out[fast] = got
    assert out[True][3].max() > 1 and not out[True][2].all(), out[True][2:4]
    for x, y in zip(out[True], out[False]):
        assert np.array_equal(x, y), (x, y)


def test_a_failing_entry_build_falls_back_to_taichis_path(ti_runtime, counted, monkeypatch):
    """Should Taichi's internals not be what the cache expects, the kernel warns once and
    goes through Taichi from then on, with the right results."""
    def broken(*args, **kw):
        raise AttributeError("no such internal")

    monkeypatch.setattr(lk.axpy_k, "_store", broken)
    monkeypatch.setattr(lk.axpy_k, "usable", True)
    x = ti.ndarray(ti.f64, shape=4)
    y = ti.ndarray(ti.f64, shape=4)
    x.fill(1.0)
    y.fill(0.0)
    with pytest.warns(RuntimeWarning, match="cached launches off for axpy_k"):
        lk.axpy_k(x, y, 1.0, 0, True)
    for _ in range(2):
        lk.axpy_k(x, y, 1.0, 0, True)
    assert counted["axpy_k"] == 3 and not lk.axpy_k.cache and not lk.axpy_k.usable
    assert np.array_equal(y.to_numpy(), np.full(4, 3.0))
