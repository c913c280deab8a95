"""Unloading to zero load under displacement control (the bending example, paper 4.3).

The macro path is driven by a load factor lambda that scales every prescribed
displacement. To unload "to zero load" (not to zero displacement, which would hide the
residual deformation) the factor is lowered after the last waypoint until the reaction on
a node set vanishes. The factor of each unloading step comes from the history alone, so a
resumed run picks the same factors:

* the load is the reaction vector R on the set (sum over its nodes, N per mm of thickness)
  projected on its direction at the peak, r = R . R_peak / |R_peak| (signed, so an
  overshoot past zero is seen);
* every step goes to the factor of zero load predicted by the secant through the last
  two points (the first step: by the initial secant stiffness of the loading,
  (r_1 - r_0)/(lambda_1 - lambda_0)), but never further than dl = |lambda_peak| / steps,
  so the unloading increments are no larger than the loading ones (the cells' response
  is path dependent: large steps change the answer); a prediction behind the current
  factor (the load went past zero) is a correction back, also capped at dl;
* the unloading ends when |r| <= tol |R_peak|, or fails (UnloadingError) when it has not
  after steps + MAX_EXTRA steps.
"""

from __future__ import annotations

import numpy as np

MAX_EXTRA = 8  # secant corrections allowed beyond the planned steps


class UnloadingError(RuntimeError):
    """The reaction did not come back to zero within the planned steps + MAX_EXTRA."""


def projected_load(R, R_peak) -> np.ndarray:
    """r = R . R_peak / |R_peak| for R (k, 2) or (2,); N."""
    R_peak = np.asarray(R_peak, dtype=np.float64)
    n = float(np.linalg.norm(R_peak))
    return np.asarray(R, dtype=np.float64) @ (R_peak / n) if n > 0 else np.zeros(len(R))


def next_factor(lams, R, peak: int, steps: int, tol: float) -> float | None:
    """The load factor of the next unloading step, or None when the load is zero.

    Parameters
    ----------
    lams : (k,) array
        Load factors of the steps done so far, the initial state (0) first.
    R : (k, 2) array
        Reaction on the unloading set at those steps, N.
    peak : int
        Index of the last waypoint (where the unloading starts), >= 1.
    steps : int
        The largest unloading step is |lambda_peak| / steps (the unloading to zero load
        of a structure with residual deformation takes fewer).
    tol : float
        Zero load means |r| <= tol |R_peak|.

    Raises
    ------
    UnloadingError
        No load at the peak, or the load not at zero after steps + MAX_EXTRA steps.
    """
    lams = np.asarray(lams, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64).reshape(-1, 2)
    k = len(lams) - 1  # index of the last step done
    if k < peak:
        raise ValueError(f"the unloading starts at step {peak}; only {k} steps done")
    R_peak = R[peak]
    n_peak = float(np.linalg.norm(R_peak))
    if not np.isfinite(n_peak) or n_peak == 0.0:
        raise UnloadingError("no reaction at the start of the unloading: nothing to unload")
    r = projected_load(R, R_peak)
    if k > peak and abs(r[k]) <= tol * n_peak:
        return None
    if k - peak >= steps + MAX_EXTRA:
        raise UnloadingError(f"the reaction is still {abs(r[k]) / n_peak:.2e} of its peak "
                             f"after {k - peak} unloading steps")
    lam_peak = lams[peak]
    direction = -np.sign(lam_peak)  # towards smaller |lambda|
    dl = abs(lam_peak) / steps  # the largest unloading step
    if k == peak:  # first step: the initial secant stiffness of the loading
        slope0 = (r[1] - r[0]) / (lams[1] - lams[0])
        if not np.isfinite(slope0) or slope0 * lam_peak <= 0:
            slope0 = r[peak] / lam_peak  # the secant of the whole loading
        pred = lam_peak - r[peak] / slope0
    else:
        d = r[k] - r[k - 1]
        pred = lams[k] - r[k] * (lams[k] - lams[k - 1]) / d if d != 0 else np.nan
        if not np.isfinite(pred):  # no secant: a whole step on
            pred = lams[k] + direction * dl
    delta = pred - lams[k]
    return float(lams[k] + np.sign(delta) * min(abs(delta), dl))
