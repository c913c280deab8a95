"""The material-point protocol between the macro solver and whatever computes stress.

A material point object serves a whole batch of Gauss points at once (``n_gp`` rows,
element-major as in :mod:`taichi_gem.macro.elements`). It holds a committed (last converged) state and
at most one trial state:

- ``trial(E_step)`` evaluates the state reached from the committed one by the strain
  increment ``E_step`` and returns the total stress and the consistent tangent. Successive
  calls within one load step each start again from the committed state (they never
  accumulate); the last call is the one a later ``commit()`` keeps.
- ``commit()`` makes the last trial state the committed one.
- ``revert()`` discards the trial state (the committed state is untouched).
- ``trial`` raises :class:`MaterialFailure` when it cannot produce a state (e.g. a granular
  cell did not reach equilibrium); the solver treats that as a failed step and bisects.
- Optionally, ``trial_stress(E_step)`` does the work of ``trial`` but the tangent, and
  ``trial_tangent()`` then returns the tangent of that last trial (or raises
  :class:`MaterialFailure`). A material that has both gets its tangent computed only where
  the Newton iteration goes on from an iterate (:mod:`taichi_gem.macro.newton`, "Lazy
  tangents"); a later ``commit`` keeps the last trial either way.

Units and signs: strain Voigt ``[E11, E22, gamma12]`` (engineering shear), stress
``[S11, S22, S12]`` in MPa, tension-positive; tangent ``C = dSigma/dE`` (n_gp, 3, 3) MPa in
the same order, ``dSigma = C @ dE``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["MaterialPoint", "MaterialFailure", "LinearElastic", "lame_parameters"]


class MaterialFailure(RuntimeError):
    """A material point could not compute a trial state; the load step should be cut."""


@runtime_checkable
class MaterialPoint(Protocol):
    """A batch of ``n_gp`` material points with committed and trial states."""

    n_gp: int

    def trial(self, E_step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stress and tangent after the increment ``E_step`` from the committed state.

        Parameters
        ----------
        E_step : (n_gp, 3) array
            Strain increment from the committed state, Voigt, engineering shear.

        Returns
        -------
        stress : (n_gp, 3) array
            Total stress, MPa, tension-positive.
        tangent : (n_gp, 3, 3) array
            ``dSigma/dE`` at the trial state, MPa.

        Raises
        ------
        MaterialFailure
            If the trial state cannot be computed.
        """
        ...

    def commit(self) -> None:
        """Make the last trial state the committed state."""
        ...

    def revert(self) -> None:
        """Discard the trial state."""
        ...


def lame_parameters(young: float, poisson: float) -> tuple[float, float]:
    """Lamé constants ``(lambda, mu)`` in MPa from Young's modulus (MPa) and Poisson's ratio.

    Examples
    --------
    >>> lame_parameters(2.5, 0.25)
    (1.0, 1.0)
    """
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    return lam, young / (2 * (1 + poisson))


class LinearElastic:
    """Isotropic plane-strain linear elasticity, optionally pre-stressed.

    ``Sigma = Sigma0 + C E`` with ``C = [[l+2m, l, 0], [l, l+2m, 0], [0, 0, m]]`` (engineering
    shear), the same at every Gauss point.

    Parameters
    ----------
    n_gp : int
        Number of Gauss points.
    lam, mu : float
        Lamé constants, MPa.
    stress0 : None, (3,) or (n_gp, 3) array
        Initial (committed) stress, MPa, tension-positive; e.g. ``[-p, -p, 0]`` for a cell
        prepared at confining pressure p.
    """

    def __init__(self, n_gp: int, lam: float, mu: float, stress0: np.ndarray | None = None):
        self.n_gp = int(n_gp)
        self.lam, self.mu = float(lam), float(mu)
        a = self.lam + 2 * self.mu
        self.C = np.array([[a, self.lam, 0.0], [self.lam, a, 0.0], [0.0, 0.0, self.mu]])
        s0 = np.zeros(3) if stress0 is None else np.asarray(stress0, dtype=np.float64)
        self._stress = np.array(np.broadcast_to(s0, (self.n_gp, 3)))
        self._trial: np.ndarray | None = None

    @property
    def stress(self) -> np.ndarray:
        """Committed stress, (n_gp, 3) MPa (a copy)."""
        return self._stress.copy()

    def trial(self, E_step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stress ``Sigma_committed + C E_step`` and tangent C; see :class:`MaterialPoint`."""
        E_step = np.asarray(E_step, dtype=np.float64)
        if E_step.shape != (self.n_gp, 3):
            raise ValueError(f"E_step must have shape {(self.n_gp, 3)}, got {E_step.shape}")
        self._trial = self._stress + E_step @ self.C.T
        return self._trial.copy(), np.broadcast_to(self.C, (self.n_gp, 3, 3)).copy()

    def commit(self) -> None:
        """Keep the last trial stress."""
        if self._trial is not None:
            self._stress, self._trial = self._trial, None

    def revert(self) -> None:
        """Forget the trial stress."""
        self._trial = None
