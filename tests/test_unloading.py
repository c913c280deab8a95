"""Unloading to zero load under displacement control (taichi_gem.coupling.unloading)."""

import numpy as np
import pytest

from taichi_gem.coupling.unloading import MAX_EXTRA, UnloadingError, next_factor, projected_load


def drive(load_of, peak_factors, steps, tol=1e-3):
    """Run the unloading loop on a synthetic structure: load_of(lam, history) -> (2,) R."""
    lams = list(peak_factors)
    R = [load_of(l, lams[:i]) for i, l in enumerate(lams)]
    peak = len(lams) - 1
    while True:
        nxt = next_factor(lams, R, peak, steps, tol)
        if nxt is None:
            return np.array(lams), np.array(R), peak
        R.append(load_of(nxt, lams))
        lams.append(nxt)


def test_projected_load_is_signed_along_the_peak_direction():
    Rp = np.array([3.0, -4.0])
    np.testing.assert_allclose(projected_load([[3.0, -4.0], [-0.6, 0.8], [4.0, 3.0]], Rp),
                               [5.0, -1.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("lam_r", [0.0, 0.3, 0.6])
def test_linear_unloading_with_residual_ends_at_zero_load_in_capped_steps(lam_r):
    """Load k lam up to lam = 1, then unloading along a straight line to zero load at
    lam_r (a softer unloading for a larger residual). The first step is capped at
    dl = 1 / steps, the secant is exact from then on: ceil((1 - lam_r) / dl) steps, the
    last one landing on lam_r."""
    k, direction = 2.0, np.array([0.6, -0.8])

    def load(lam, hist):
        if len(hist) <= 10:  # loading steps 0..10
            return k * lam * direction
        return k * (lam - lam_r) / (1 - lam_r) * direction

    lams, R, peak = drive(load, [0.1 * i for i in range(11)], steps=5)
    r = projected_load(R, R[peak])
    n_un = len(lams) - 1 - peak
    assert abs(r[-1]) <= 1e-12 * np.linalg.norm(R[peak])
    np.testing.assert_allclose(lams[-1], lam_r, atol=1e-12)
    assert n_un == int(np.ceil((1 - lam_r) / 0.2 - 1e-9)), (n_un, lams[peak:])
    assert np.all(np.diff(lams[peak:]) < 0) and np.all(-np.diff(lams[peak:]) <= 0.2 + 1e-12)
    assert np.all(r[peak:-1] > 0), "no overshoot past zero load"


def test_curved_unloading_converges_by_secant_corrections():
    """r = (lam - 0.3)^2 + (lam - 0.3) on the way back from lam = 1: the secant overshoots
    or undershoots, the corrections land within the tolerance."""

    def load(lam, hist):
        if len(hist) <= 4:
            return np.array([0.0, -1.25 * lam])
        x = lam - 0.3
        return np.array([0.0, -(x * x + x) / 1.19 * 1.25])

    lams, R, peak = drive(load, [0.0, 0.25, 0.5, 0.75, 1.0], steps=4, tol=1e-4)
    r = projected_load(R, R[peak])
    assert abs(r[-1]) <= 1e-4 * np.linalg.norm(R[peak])
    assert abs(lams[-1] - 0.3) < 1e-3
    assert len(lams) - 1 - peak <= 4 + MAX_EXTRA


def test_negative_displacement_path_unloads_towards_zero():
    """The factor sign does not matter: a path to lam = -1 unloads upwards."""

    def load(lam, hist):
        return np.array([-3.0 * lam, 0.0]) if len(hist) <= 2 else np.array([-1.5 * (lam + 0.5), 0.0])

    lams, R, peak = drive(load, [0.0, -0.5, -1.0], steps=3)
    np.testing.assert_allclose(lams[-1], -0.5, atol=1e-12)
    assert np.all(np.diff(lams[peak:]) > 0)


def test_no_load_at_the_peak_or_a_load_that_never_falls_is_an_error():
    with pytest.raises(UnloadingError, match="no reaction at the start of the unloading"):
        next_factor([0.0, 1.0], [[0, 0], [0, 0]], 1, 4, 1e-3)

    def stuck(lam, hist):  # the reaction stays at its peak value
        return np.array([0.0, 1.0]) if hist else np.zeros(2)

    with pytest.raises(UnloadingError, match="still 1.00e\\+00 of its peak after 12 unloading"):
        drive(stuck, [0.0, 1.0], steps=4)
    with pytest.raises(ValueError, match="starts at step 3"):
        next_factor([0.0, 1.0], [[0, 0], [0, 1]], 3, 4, 1e-3)
