"""Packing generation: polydisperse disks in periodic rectangular cells at a target pressure.

From a random loose state (random sequential placement at a low solid fraction) every cell
of a batch is relaxed by FIRE energy minimisation with a barostat on the two cell lengths
(kernels in :mod:`taichi_gem.packing.generate_kernels`) until it is a force-balanced packing of
frictionless disks with linear normal springs N = kn * delta (delta = r_i + r_j - |l|) whose
homogenised stress (tension-positive, paper (34) in branch-vector form)

    Sigma = -(1/A) sum_c f_c (x) l_c,     A = L1 L2 t,  t = 1 mm,

equals -p I: the barostat makes Sigma11 = Sigma22 = -p; Sigma12, which a rectangular cell
cannot relax, is brought within tolerance by re-jamming from perturbed starts and keeping
the first packing that meets every criterion. The equilibrium overlaps are kept: they are
what carries p (a solver recomputes N = kn * (r_i + r_j - |l|) from the file).

Units: mm, N, MPa. Public API: :func:`generate`, :func:`generate_batch`, :func:`subcell`,
:func:`subcell_batch`, :func:`cut_window`, :func:`window_lengths`, :func:`measure`,
:func:`find_contacts`, :func:`default_packing_path`, :func:`reference_packing_path`,
:func:`mean_overlap`, :func:`jammed_lengths`, :func:`check_reachable`;
:class:`PackingSpec`, :class:`SubcellSpec`, :class:`PackingReport`, :class:`FireSettings`,
:class:`ConvergenceError`. See docs/packing.md for the algorithm and the definitions of the
reported quantities.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from taichi_gem.packing import generate_kernels as gk
from taichi_gem.runtime import errors
from taichi_gem.packing import grading as sizes_mod
from taichi_gem.packing.disks import Packing, PackingError

#: disks with fewer contacts than this are rattlers (2D, frictionless: a stable disk needs 3)
RATTLER_CONTACTS = 3

#: the estimate of :func:`mean_overlap`: coordination number z of the contacts over all
#: disks (the isostatic 2 d = 4 of frictionless disks, which jammed packings reach from
#: above: the shipped ones have 4.3, rattlers included fewer) and solid fraction phi (random
#: close packing of polydisperse disks; the shipped packings have 0.85)
OVERLAP_COORDINATION = 4.0
OVERLAP_SOLID_FRACTION = 0.85

#: a pressure whose mean overlap (:func:`mean_overlap`) exceeds this fraction of the
#: smallest radius is refused: the largest contact forces of a jammed packing are 3-5 times
#: the mean, so their overlaps would reach the smallest disks' radii, and disks that deep in
#: each other no longer touch at points (the contact law and the branch-vector stress (34)
#: are small-overlap models); no FIRE search can end in such a packing
MAX_OVERLAP_FRACTION = 0.25

#: the largest number of disks of one packing: the kernels index disks and neighbour-table
#: entries (96 per disk, twice that after an overflow) with 32-bit integers, which
#: 2^31 / 96 = 2.2e7 disks exhaust
MAX_DISKS = 10_000_000

#: the largest FIRE iteration budget (the kernels count iterations in 32-bit integers)
MAX_ITERATIONS = 2**31 - 1


class ConvergenceError(PackingError):
    """A cell that did not reach the stopping criteria (one-line message naming it)."""


def default_packing_path() -> Path:
    """Path of the shipped ~200-disk packing ``taichi_gem/data/rve200.csv``.

    200 disks of the default grading, isotropic pressure 0.2 MPa, kn = 50 N/mm, seed 1,
    made by ``taichi-gem pack --n 200 --seed 1``.
    """
    return Path(__file__).resolve().parents[1] / "data" / "rve200.csv"


def reference_packing_path() -> Path:
    """Path of the shipped 1600-disk reference cell ``taichi_gem/data/a100.csv`` (Model A100)."""
    return Path(__file__).resolve().parents[1] / "data" / "a100.csv"


# ------------------------------------------------------------------ settings and specs


@dataclass(frozen=True)
class FireSettings:
    """FIRE and neighbour-list parameters (defaults: FIRE 2.0 of Guenole et al. 2020).

    Times are in units of t0 = sqrt(m / kn) with unit disk mass, lengths in units of the
    cell's mean diameter d_mean.

    Attributes
    ----------
    dt0, dt_max, dt_min : float
        Initial, largest and smallest FIRE time step, units of t0.
    f_inc, f_dec : float
        Time-step growth after ``n_delay`` downhill steps, and cut on an uphill step.
    alpha0, f_alpha : float
        Initial velocity-mixing parameter and its decay per downhill step.
    n_delay : int
        Downhill steps before dt may grow (and steps at the start during which dt is not cut).
    max_strain : float
        Largest change of a cell length per step, relative.
    max_step : float
        Largest disk displacement per step, units of d_mean.
    skin : float
        Verlet skin, units of d_mean.
    phi0 : float
        Solid fraction of the random loose start.
    switch : float
        The barostat is isotropic (L2/L1 fixed) until the pressure error and the
        unbalanced force ratio are both below ``switch``, then acts on each axis.
    expand, jiggle : float
        Re-jamming start of a packing whose shear stress or aspect is out of tolerance:
        cell lengths grow by ``expand`` (relative), disks move by a normal random
        displacement of ``jiggle`` * d_mean, around the first relaxed state (i.i.d. starts).
    anneal_jiggle : float
        The same for sub-cells, which restart from their last state (annealing).
    screen : float
        Each attempt is first relaxed to this pressure / force tolerance; only attempts
        whose shear stress, aspect and void ratio are then within 1.5 x the tolerances are
        converged fully, the others are re-jammed at once.
    """

    dt0: float = 0.1
    dt_max: float = 0.5
    dt_min: float = 0.002
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha0: float = 0.25
    f_alpha: float = 0.99
    n_delay: int = 20
    max_strain: float = 1.0e-3
    max_step: float = 0.02
    skin: float = 0.3
    phi0: float = 0.4
    switch: float = 1e-2
    expand: float = 0.05
    jiggle: float = 0.3
    anneal_jiggle: float = 0.2
    screen: float = 1e-2

    def __post_init__(self):
        for name in ("dt0", "dt_max", "dt_min", "f_inc", "f_dec", "alpha0", "f_alpha",
                     "max_strain", "max_step", "skin", "phi0", "switch", "expand",
                     "jiggle", "anneal_jiggle", "screen"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FireSettings.{name} must be positive, got {v}")
        if not self.dt_min <= self.dt0 <= self.dt_max:
            raise ValueError("FireSettings needs dt_min <= dt0 <= dt_max")
        if self.phi0 >= 0.75:
            raise ValueError(f"FireSettings.phi0 = {self.phi0} is not a loose start (< 0.75)")


def _check_positive(name, value, unit=""):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive{unit}, got {value!r}")
    return v


@dataclass(frozen=True)
class PackingSpec:
    """One packing to generate.

    Attributes
    ----------
    n : int
        Number of disks (>= 2).
    pressure : float
        Target isotropic pressure p > 0, MPa (Sigma = -p I).
    kn : float
        Normal contact stiffness, N/mm (per 1 mm of thickness).
    seed : int
        Seed of the numpy Generator drawing sizes and the loose start.
    sizes : None, Grading, path or sequence of n diameters
        Size distribution, see :func:`taichi_gem.packing.grading.diameters`.
    aspect : float
        Cell aspect ratio L2 / L1 (> 0).
    """

    n: int
    pressure: float = 0.2
    kn: float = 50.0
    seed: int = 1
    sizes: object = None
    aspect: float = 1.0

    def __post_init__(self):
        if isinstance(self.n, bool) or int(self.n) != self.n or self.n < 2:
            raise ValueError(f"n must be an integer >= 2, got {self.n!r}")
        if self.n > MAX_DISKS:
            raise ValueError(f"n must be <= {MAX_DISKS} disks (32-bit indices of the kernels' "
                             f"neighbour table), got {self.n}")
        object.__setattr__(self, "n", int(self.n))
        object.__setattr__(self, "pressure", _check_positive("pressure", self.pressure, " (MPa)"))
        object.__setattr__(self, "kn", _check_positive("kn", self.kn, " (N/mm)"))
        object.__setattr__(self, "aspect", _check_positive("aspect", self.aspect))
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))


@dataclass(frozen=True)
class SubcellSpec:
    """A window to cut from a reference cell (paper 4.1).

    Attributes
    ----------
    lam : float
        Characteristic length lambda = (L1 + L2) / (L1_0 + L2_0), paper (41); in (0, 1].
    aspect : float
        L2 / L1 of the window (1: Series A; 2: Series B, taller than wide).
    origin : (float, float)
        Lower-left corner of the window in the reference cell, mm.
    """

    lam: float
    aspect: float = 1.0
    origin: tuple = (0.0, 0.0)

    def __post_init__(self):
        try:
            lam = float(self.lam)
        except (TypeError, ValueError):
            raise ValueError(f"lambda must be a number, got {self.lam!r}") from None
        if not (math.isfinite(lam) and 0.0 < lam <= 1.0):
            raise ValueError(f"lambda must lie in (0, 1], got {self.lam!r}")
        object.__setattr__(self, "lam", lam)
        object.__setattr__(self, "aspect", _check_positive("aspect", self.aspect))
        o = tuple(float(v) for v in self.origin)
        if len(o) != 2 or not all(math.isfinite(v) for v in o):
            raise ValueError(f"origin must be two finite numbers (mm), got {self.origin!r}")
        object.__setattr__(self, "origin", o)


# ------------------------------------------------------------------ the report


@dataclass(frozen=True)
class PackingReport:
    """What a generated packing is, measured in numpy from its final positions.

    Attributes
    ----------
    n : int
        Number of disks.
    cell : (float, float)
        Cell lengths L1, L2, mm.
    pressure_target : float
        p, MPa.
    kn : float
        Normal stiffness, N/mm.
    sigma : (float, float, float)
        Homogenised stress (Sigma11, Sigma22, Sigma12), MPa, tension-positive.
    pressure : float
        Measured pressure -(Sigma11 + Sigma22) / 2, MPa.
    pressure_error : float
        |pressure - p| / p.
    stress_error : float
        max_a |Sigma_aa + p| / p, the stopping quantity (bounds pressure_error and the
        anisotropy |Sigma11 - Sigma22| / (2 p)).
    shear_ratio : float
        |Sigma12| / p (not controlled: a rectangular cell cannot shear).
    unbalanced_force_ratio : float
        mean |net force| over non-rattler disks / mean normal force over all contacts.
    mean_contact_force : float
        N.
    n_contacts : int
        Contacts (overlap > 0), each pair-image counted once.
    void_ratio : float
        e = (A - A_s) / A_s, A_s the disks' area (overlaps not subtracted).
    coordination : float
        2 M' / n', contacts M' between the n' non-rattler disks.
    rattler_fraction : float
        Rattlers / n; a rattler has fewer than 3 contacts with non-rattlers (removed
        recursively).
    fabric_anisotropy : float
        Pi1 / Pi2 - 1 of the fabric tensor P = (1/M) sum_c n (x) n, paper (42).
    iterations : int
        FIRE iterations, all attempts (0 for :func:`measure`).
    seed : int or None
        Seed of the generation.
    attempts : int
        Relaxations needed to meet the shear and aspect tolerances (1: the first).
    """

    n: int
    cell: tuple
    pressure_target: float
    kn: float
    sigma: tuple
    pressure: float
    pressure_error: float
    stress_error: float
    shear_ratio: float
    unbalanced_force_ratio: float
    mean_contact_force: float
    n_contacts: int
    void_ratio: float
    coordination: float
    rattler_fraction: float
    fabric_anisotropy: float
    iterations: int = 0
    seed: int | None = None
    attempts: int = 1

    def accepts(self, tol_pressure: float, tol_force: float) -> bool:
        """Whether the packing meets the stopping criteria."""
        return self.stress_error <= tol_pressure and self.unbalanced_force_ratio <= tol_force

    def as_meta(self) -> dict:
        """Metadata for :func:`taichi_gem.packing.disks.write_packing` (``# key value`` lines)."""
        meta = {
            "n": self.n,
            "pressure_MPa": repr(self.pressure_target),
            "kn_N_per_mm": repr(self.kn),
            "seed": "none" if self.seed is None else self.seed,
            "void_ratio": f"{self.void_ratio:.6f}",
            "coordination": f"{self.coordination:.4f}",
            "rattler_fraction": f"{self.rattler_fraction:.4f}",
            "pressure_measured_MPa": f"{self.pressure:.8g}",
            "pressure_error": f"{self.pressure_error:.3e}",
            "sigma11_MPa": f"{self.sigma[0]:.8g}",
            "sigma22_MPa": f"{self.sigma[1]:.8g}",
            "sigma12_MPa": f"{self.sigma[2]:.8g}",
            "unbalanced_force_ratio": f"{self.unbalanced_force_ratio:.3e}",
            "fabric_anisotropy": f"{self.fabric_anisotropy:.4e}",
            "n_contacts": self.n_contacts,
            "fire_iterations": self.iterations,
            "attempts": self.attempts,
        }
        return {k: str(v) for k, v in meta.items()}

    def summary(self) -> str:
        """A few human-readable lines."""
        s11, s22, s12 = self.sigma
        return "\n".join([
            f"disks                  {self.n}   cell {self.cell[0]:.4f} x {self.cell[1]:.4f} mm",
            f"pressure               {self.pressure:.6f} MPa (target {self.pressure_target:g}, "
            f"error {self.pressure_error:.1e})",
            f"Sigma11, Sigma22, S12  {s11:.6f}, {s22:.6f}, {s12:.6f} MPa",
            f"unbalanced force ratio {self.unbalanced_force_ratio:.2e}",
            f"void ratio             {self.void_ratio:.5f}",
            f"coordination           {self.coordination:.4f} (rattlers {100 * self.rattler_fraction:.1f} %)",
            f"contacts               {self.n_contacts}, mean force {self.mean_contact_force:.4f} N",
            f"fabric anisotropy      {self.fabric_anisotropy:.4f}",
            f"FIRE iterations        {self.iterations} ({self.attempts} attempt(s))",
        ])


# ------------------------------------------------------------------ numpy analysis


def find_contacts(packing: Packing, gap: float = 0.0):
    """All pair-images (i, j, k) of a periodic packing closer than r_i + r_j + gap.

    Each contact is listed once: k = 0 with i < j, or k > 0 lexicographically. Works for
    cells of any size (image shifts up to the cutoff).

    Parameters
    ----------
    packing : Packing
    gap : float
        Extra distance, mm (0: touching or overlapping pairs).

    Returns
    -------
    i, j : (M,) int arrays
    l : (M, 2) float64 array
        Branch vectors from disk i to the image of disk j, mm.
    """
    from scipy.spatial import cKDTree

    x = np.mod(packing.x, packing.cell)
    r = packing.r
    L = packing.cell
    cut = 2.0 * r.max() + gap
    K = np.ceil(cut / L).astype(int)
    tree = cKDTree(x)
    out_i, out_j, out_l = [], [], []
    for k1 in range(-K[0], K[0] + 1):
        for k2 in range(-K[1], K[1] + 1):
            if (k1, k2) < (0, 0):
                continue
            shifted = x + np.array([k1 * L[0], k2 * L[1]])
            pairs = tree.sparse_distance_matrix(cKDTree(shifted), cut, output_type="ndarray")
            i = pairs["i"].astype(np.int64)
            j = pairs["j"].astype(np.int64)
            keep = i < j if (k1, k2) == (0, 0) else np.ones(len(i), bool)
            i, j = i[keep], j[keep]
            l = shifted[j] - x[i]
            close = np.linalg.norm(l, axis=1) < r[i] + r[j] + gap
            out_i.append(i[close])
            out_j.append(j[close])
            out_l.append(l[close])
    i = np.concatenate(out_i)
    j = np.concatenate(out_j)
    l = np.concatenate(out_l).reshape(-1, 2)
    order = np.lexsort((j, i))
    return i[order], j[order], l[order]


def _rattlers(n, i, j):
    """Boolean mask of rattlers: fewer than 3 contacts with non-rattlers, recursively."""
    rattler = np.zeros(n, bool)
    while True:
        live = ~rattler[i] & ~rattler[j]
        z = np.bincount(i[live], minlength=n) + np.bincount(j[live], minlength=n)
        new = ~rattler & (z < RATTLER_CONTACTS)
        if not new.any():
            return rattler
        rattler |= new


def measure(packing: Packing, kn: float, pressure: float | None = None, *,
            iterations: int = 0, seed=None) -> PackingReport:
    """Stress, balance and structure of a packing, in numpy (independent of the kernels).

    Parameters
    ----------
    packing : Packing
    kn : float
        Normal stiffness, N/mm; N = kn * (r_i + r_j - |l|) at every overlap.
    pressure : float, optional
        Target p (MPa) for the error fields; default: the measured pressure.

    Returns
    -------
    PackingReport
    """
    kn = _check_positive("kn", kn, " (N/mm)")
    i, j, l = find_contacts(packing)
    d = np.linalg.norm(l, axis=1)
    delta = packing.r[i] + packing.r[j] - d
    on = delta > 0
    i, j, l, d, delta = i[on], j[on], l[on], d[on], delta[on]
    N = kn * delta
    nrm = l / d[:, None]
    fc = N[:, None] * nrm  # force of i on j
    W = np.einsum("c,ca,cb->ab", N * d, nrm, nrm)
    area = packing.area  # t = 1 mm
    sigma = -W / area
    n = packing.n
    net = np.zeros((n, 2))
    for a in range(2):
        net[:, a] = np.bincount(j, fc[:, a], minlength=n) - np.bincount(i, fc[:, a], minlength=n)
    rattler = _rattlers(n, i, j)
    live = ~rattler[i] & ~rattler[j]
    n_live = int(np.count_nonzero(~rattler))
    mean_n = float(N.mean()) if len(N) else 0.0
    if n_live and mean_n > 0:
        unbalanced = float(np.linalg.norm(net[~rattler], axis=1).mean() / mean_n)
    else:
        unbalanced = math.inf
    p_meas = float(-0.5 * (sigma[0, 0] + sigma[1, 1]))
    p = p_meas if pressure is None else float(pressure)
    if len(N):
        fabric = np.einsum("ca,cb->ab", nrm, nrm) / len(N)
        ev = np.linalg.eigvalsh(fabric)
        anis = float(ev[1] / ev[0] - 1.0) if ev[0] > 0 else math.inf
    else:
        anis = math.nan
    return PackingReport(
        n=n,
        cell=(float(packing.cell[0]), float(packing.cell[1])),
        pressure_target=p,
        kn=kn,
        sigma=(float(sigma[0, 0]), float(sigma[1, 1]), float(sigma[0, 1])),
        pressure=p_meas,
        pressure_error=abs(p_meas - p) / p if p > 0 else math.inf,
        stress_error=max(abs(sigma[0, 0] + p), abs(sigma[1, 1] + p)) / p if p > 0 else math.inf,
        shear_ratio=abs(float(sigma[0, 1])) / p if p > 0 else math.inf,
        unbalanced_force_ratio=unbalanced,
        mean_contact_force=mean_n,
        n_contacts=int(len(N)),
        void_ratio=packing.void_ratio(),
        coordination=2.0 * np.count_nonzero(live) / n_live if n_live else 0.0,
        rattler_fraction=float(np.count_nonzero(rattler)) / n,
        fabric_anisotropy=anis,
        iterations=int(iterations),
        seed=seed,
    )


# ------------------------------------------------------------------ initial states


@dataclass
class _CellInit:
    """A cell to relax: centres x (n, 2) mm, radii r (n,) mm, lengths L (2,) mm."""

    x: np.ndarray
    r: np.ndarray
    L: np.ndarray
    pressure: float
    kn: float
    seed: int | None = None
    meta: dict = field(default_factory=dict)
    aspect: float = 1.0
    void_target: float | None = None
    anneal: bool = False


def mean_overlap(r, pressure: float, kn: float) -> float:
    """Mean contact overlap (mm) that disks of radii ``r`` need to carry ``pressure``.

    From the homogenised stress (34), p = -(Sigma11 + Sigma22)/2 = (1/2A) sum_c N_c |l_c|
    over the M = z n / 2 contacts of n disks at coordination z, with |l_c| ~ 2 <r> and
    A = pi n <r^2> t / phi at solid fraction phi: p = z phi <r> N / (2 pi <r^2> t), so

        delta = N / kn = 2 pi <r^2> t p / (z phi <r> kn)

    with z = :data:`OVERLAP_COORDINATION`, phi = :data:`OVERLAP_SOLID_FRACTION`, t = 1 mm.
    Measured on packings of this generator the mean force is within 20 % of it (0.81 N
    against 0.78 N at p = 1 MPa, z = 4.8; 0.194 N against 0.19-0.23 N for rve200).

    Parameters
    ----------
    r : (n,) array
        Radii, mm.
    pressure : float
        p, MPa.
    kn : float
        Normal stiffness per 1 mm of thickness, N/mm.

    >>> round(mean_overlap([0.5, 0.5], 0.2, 50.0), 6)  # equal disks: 2 pi r p / (z phi kn)
    0.003696
    """
    r = np.asarray(r, dtype=np.float64)
    z, phi = OVERLAP_COORDINATION, OVERLAP_SOLID_FRACTION
    return float(2.0 * math.pi * np.mean(r**2) * pressure / (z * phi * np.mean(r) * kn))


def jammed_lengths(r, aspect: float) -> np.ndarray:
    """(L1, L2), mm: the cell of disks ``r`` at solid fraction :data:`OVERLAP_SOLID_FRACTION`
    with L2 = aspect L1 (what :func:`generate` ends near)."""
    area = math.pi * float(np.sum(np.asarray(r, dtype=np.float64) ** 2)) / OVERLAP_SOLID_FRACTION
    L1 = math.sqrt(area / aspect)
    return np.array([L1, aspect * L1])


def check_reachable(r, L, pressure: float, kn: float, eps: float, tol: float) -> None:
    """Refuse, before any iteration, a packing that no relaxation can end in.

    Parameters
    ----------
    r : (n,) array
        Radii, mm.
    L : (2,) array
        The cell lengths it will have near the end, mm (:func:`jammed_lengths`, or a
        sub-cell's window).
    pressure, kn : float
        p (MPa) and the normal stiffness (N/mm).
    eps : float
        Unit roundoff of the kernels' precision (positions are fractions of L).
    tol : float
        The tighter of the stress and force-balance tolerances.

    Raises
    ------
    ValueError
        (1) A cell side shorter than the largest diameter (a disk would overlap its own
        periodic image). (2) The mean overlap for p (:func:`mean_overlap`) above
        :data:`MAX_OVERLAP_FRACTION` of the smallest radius. (3) A mean overlap below what
        the precision resolves: a disk's position is a fraction of the cell in steps of
        eps L, so overlaps, forces and the stress cannot be balanced finer than
        eps L / delta, and a stopping tolerance below that is never met.
    """
    r = np.asarray(r, dtype=np.float64)
    _check_width(r, L)
    delta = mean_overlap(r, pressure, kn)
    _check_overlap(r, delta, pressure, kn)
    _check_resolution(L, delta, pressure, kn, eps, tol)


def _check_width(r, L) -> None:
    dmax = 2.0 * float(r.max())
    if float(np.min(L)) < dmax:
        raise ValueError(
            f"the cell would be {float(L[0]):.3g} x {float(L[1]):.3g} mm, narrower than its "
            f"largest disk ({dmax:.3g} mm): a disk would overlap its own periodic image "
            "(more disks, or an aspect nearer 1)")


def _check_overlap(r, delta, pressure, kn) -> None:
    limit = MAX_OVERLAP_FRACTION * float(r.min())
    if delta > limit:
        raise ValueError(
            f"pressure {pressure:g} MPa needs a mean contact overlap of {delta:.3g} mm at kn = "
            f"{kn:g} N/mm, above the limit {MAX_OVERLAP_FRACTION:g} x the smallest radius = "
            f"{limit:.3g} mm: no packing of these disks carries it (largest p: "
            f"{pressure * limit / delta:.3g} MPa)")


def _check_resolution(L, delta, pressure, kn, eps, tol) -> None:
    step = eps * float(np.max(L))
    if step > tol * delta:
        raise ValueError(
            f"pressure {pressure:g} MPa needs a mean contact overlap of {delta:.3g} mm at kn = "
            f"{kn:g} N/mm, which positions in a {float(np.max(L)):.3g} mm cell resolve only to "
            f"{step:.3g} mm in this precision: a relative {step / delta:.2g}, above the stopping "
            f"tolerance {tol:g} (smallest p: {pressure * step / (tol * delta):.3g} MPa; or "
            f"tolerances >= {step / delta:.2g})")


def _random_placement(r, aspect, phi0, rng, attempts=50):
    """Random sequential placement of disks (largest first) at solid fraction ``phi0``.

    Each disk takes the first of up to ``attempts`` uniform random positions that overlaps no
    disk placed before (minimum image); if none does, the last one ("non-overlapping-ish").

    Returns
    -------
    x : (n, 2) float64, mm
    L : (2,) float64, mm
    """
    n = len(r)
    area = math.pi * float(np.sum(r**2)) / phi0
    L1 = math.sqrt(area / aspect)
    L = np.array([L1, aspect * L1])
    h = 2.0 * r.max()
    nb = np.maximum((L // h).astype(int), 1)
    grid = [[[] for _ in range(nb[1])] for _ in range(nb[0])]
    x = np.zeros((n, 2))
    for i in np.argsort(-r, kind="stable"):
        for _ in range(attempts):
            cand = rng.random(2) * L
            b = (cand / L * nb).astype(int) % nb
            near = {q for o1 in (-1, 0, 1) for o2 in (-1, 0, 1)
                    for q in grid[(b[0] + o1) % nb[0]][(b[1] + o2) % nb[1]]}
            if not near:
                break
            idx = np.fromiter(near, dtype=np.int64)
            dl = x[idx] - cand
            dl -= L * np.round(dl / L)
            if np.all(np.einsum("ka,ka->k", dl, dl) >= (r[idx] + r[i]) ** 2):
                break
        x[i] = cand
        grid[b[0]][b[1]].append(int(i))
    return x, L


def _loose_state(spec: PackingSpec, settings: FireSettings) -> _CellInit:
    rng = np.random.default_rng(spec.seed)
    d, label = sizes_mod.diameters(spec.n, spec.sizes, rng)
    r = 0.5 * d
    x, L = _random_placement(r, spec.aspect, settings.phi0, rng)
    return _CellInit(x, r, L, spec.pressure, spec.kn, spec.seed, {"sizes": label}, spec.aspect)


# ------------------------------------------------------------------ the batch


# neighbour-list slots per disk and disk slots per bin of a batch's first try; a kernel that
# overflows one sets ERR_OVERFLOW or ERR_BIN_OVERFLOW (taichi_gem.runtime.errors) and the
# batch starts again with it doubled: the result does not depend on them
FIRST_NEIGHBOUR_SLOTS = 32
FIRST_BIN_SLOTS = 32


class _Overflow(Exception):
    def __init__(self, bits):
        super().__init__(bits)
        self.bits = bits


class _Batch:
    """Flat Taichi arrays of a batch of cells being relaxed (layout: generate_kernels)."""

    def __init__(self, cells: Sequence[_CellInit], settings: FireSettings, tol_pressure,
                 tol_force, max_iter, nbr_cap, bin_cap, mode):
        import taichi as ti

        from taichi_gem.runtime.backend import runtime_info

        rt = runtime_info()
        fp = ti.f64 if rt.precision == "float64" else ti.f32
        npf = rt.np_float
        self.mode = mode
        self.cells = list(cells)
        counts = np.array([len(c.r) for c in cells])
        lo = np.concatenate([[0], np.cumsum(counts)])
        n = int(lo[-1])
        nc = len(cells)
        self.lo = lo

        chunk_rows, ch_lo = [], []
        for c in range(nc):
            ch_lo.append(len(chunk_rows))
            for a in range(lo[c], lo[c + 1], gk.CHUNK):
                chunk_rows.append((a, min(a + gk.CHUNK, lo[c + 1]), c))
        ch_lo.append(len(chunk_rows))

        cf = np.zeros((nc, gk.NCF))
        ci = np.zeros((nc, gk.NCI), dtype=np.int32)
        s = np.zeros((n, 2))
        r = np.zeros(n)
        cell_of = np.zeros(n, dtype=np.int32)
        bin_lo = 0
        for c, cell in enumerate(cells):
            d_mean = 2.0 * float(cell.r.mean())
            rmax = float(cell.r.max())
            skin = settings.skin * d_mean
            cut = 2.0 * rmax + skin
            nba = np.maximum((1.25 * cell.L // cut).astype(int), 1)
            t0 = 1.0 / math.sqrt(cell.kn)
            cf[c, [gk.CF_L1, gk.CF_L2]] = cell.L
            cf[c, [gk.CF_L01, gk.CF_L02]] = cell.L
            cf[c, gk.CF_DT] = settings.dt0 * t0
            cf[c, gk.CF_DTMAX] = settings.dt_max * t0
            cf[c, gk.CF_DTMIN] = settings.dt_min * t0
            cf[c, gk.CF_ALPHA] = settings.alpha0
            cf[c, gk.CF_P] = cell.pressure
            cf[c, gk.CF_KN] = cell.kn
            cf[c, gk.CF_SKIN] = skin
            cf[c, gk.CF_RMAX] = rmax
            cf[c, gk.CF_STEP] = settings.max_step * d_mean
            cf[c, gk.CF_TOLP] = tol_pressure
            cf[c, gk.CF_TOLF] = tol_force
            cf[c, gk.CF_SWITCH] = settings.switch
            ci[c, gk.CI_LO], ci[c, gk.CI_HI] = lo[c], lo[c + 1]
            ci[c, gk.CI_CH_LO], ci[c, gk.CI_CH_HI] = ch_lo[c], ch_lo[c + 1]
            ci[c, gk.CI_BIN_LO] = bin_lo
            ci[c, gk.CI_NBA1], ci[c, gk.CI_NBA2] = nba
            ci[c, gk.CI_MAXITER] = max_iter
            ci[c, gk.CI_BARO] = gk.BARO_ISO
            ci[c, gk.CI_PRIME] = 1  # prime() builds its neighbour list and forces
            bin_lo += int(nba[0] * nba[1])
            s[lo[c]:lo[c + 1]] = cell.x / cell.L
            r[lo[c]:lo[c + 1]] = cell.r
            cell_of[lo[c]:lo[c + 1]] = c
        prm = np.zeros(gk.NPRM)
        prm[gk.P_FINC] = settings.f_inc
        prm[gk.P_FDEC] = settings.f_dec
        prm[gk.P_ALPHA0] = settings.alpha0
        prm[gk.P_FALPHA] = settings.f_alpha
        prm[gk.P_NDELAY] = settings.n_delay
        prm[gk.P_MAXSTRAIN] = settings.max_strain

        def vec(m, data=None):
            a = ti.Vector.ndarray(m, fp, shape=n)
            if data is not None:
                a.from_numpy(data.astype(npf))
            return a

        def arr(dtype, shape, data=None):
            a = ti.ndarray(dtype, shape=shape)
            if data is not None:
                a.from_numpy(data)
            return a

        self.s = vec(2, s)
        self.v = vec(2, np.zeros((n, 2)))
        self.f = vec(2, np.zeros((n, 2)))
        self.s0 = vec(2, s)
        self.r = arr(fp, n, r.astype(npf))
        self.w = vec(3, np.zeros((n, 3)))
        self.fsum = arr(fp, n, np.zeros(n, npf))
        self.z = arr(ti.i32, n, np.zeros(n, np.int32))
        self.nnb = arr(ti.i32, n, np.zeros(n, np.int32))
        self.cell_of = arr(ti.i32, n, cell_of)
        self.nbr = arr(ti.i32, (n, nbr_cap, 3), np.zeros((n, nbr_cap, 3), np.int32))
        self.bins = arr(ti.i32, (bin_lo, bin_cap), np.zeros((bin_lo, bin_cap), np.int32))
        self.bin_n = arr(ti.i32, bin_lo, np.zeros(bin_lo, np.int32))
        self.chunks = arr(ti.i32, (len(chunk_rows), 3), np.array(chunk_rows, np.int32).reshape(-1, 3))
        self.csum = arr(fp, (len(chunk_rows), gk.NS), np.zeros((len(chunk_rows), gk.NS), npf))
        self.cf = arr(fp, (nc, gk.NCF), cf.astype(npf))
        self.ci = arr(ti.i32, (nc, gk.NCI), ci)
        self.prm = arr(fp, gk.NPRM, prm.astype(npf))
        self.next_cell = arr(ti.i32, 1, np.zeros(1, np.int32))
        self.n_workers = min(nc, os.cpu_count() or 1)

    def _args(self):
        return (self.s, self.v, self.f, self.s0, self.r, self.w, self.fsum, self.z, self.nnb,
                self.cell_of, self.nbr, self.bins, self.bin_n, self.chunks, self.csum, self.cf,
                self.ci)

    def prime(self):
        gk.prime(*self._args())
        self._check_errors(self.ci.to_numpy())

    def _check_errors(self, ci):
        bits = int(np.bitwise_or.reduce(ci[:, gk.CI_ERR]))
        if bits:
            raise _Overflow(bits)

    def run(self, bar=None, steps_per_launch=None) -> bool:
        """Iterate until some active cell stops (or none is active), so that the host can
        restart it while the others go on; raise _Overflow if a capacity was exceeded.

        Returns whether any cell is still active.
        """
        ci = self.ci.to_numpy()
        active0 = ci[:, gk.CI_STATE] == gk.ACTIVE
        while np.all(ci[active0, gk.CI_STATE] == gk.ACTIVE) and active0.any():
            if self.mode == "cells":
                gk.fire_steps_cells(steps_per_launch or 100, self.n_workers, self.next_cell,
                                    *self._args(), self.prm)
            else:
                for _ in range(steps_per_launch or 20):
                    gk.fire_step_flat(*self._args(), self.prm)
            ci = self.ci.to_numpy()
            self._check_errors(ci)
            cf = self.cf.to_numpy()
            bad = ~np.isfinite(cf[:, gk.CF_ERRP]) & (ci[:, gk.CI_STATE] == gk.ACTIVE)
            if bad.any():
                c = int(np.argmax(bad))
                raise ConvergenceError(
                    f"cell {c} ({len(self.cells[c].r)} disks) became non-finite after "
                    f"{ci[c, gk.CI_ITER]} FIRE iterations"
                )
            if bar is not None:
                it = int(ci[:, gk.CI_ITER].max())
                bar.update(max(0, it - bar.n))
                active = ci[:, gk.CI_STATE] == gk.ACTIVE
                ndone = int(np.count_nonzero(ci[:, gk.CI_STATE] == gk.CONVERGED))
                if active.any():
                    bar.set_postfix_str(
                        f"cells {ndone}/{len(ci)}  stress err {cf[active, gk.CF_ERRP].max():.1e}  "
                        f"unbalanced {cf[active, gk.CF_RATIO].max():.1e}", refresh=False)
        return bool(np.any(ci[:, gk.CI_STATE] == gk.ACTIVE))

    def restart(self, starts: dict, settings: FireSettings):
        """Restart cells from new states {cell: (x (n, 2) mm, L (2,) mm)}: FIRE from rest,
        isotropic barostat; iteration counts go on. Call :meth:`prime` next."""
        if not starts:
            return
        s = self.s.to_numpy()
        v = self.v.to_numpy()
        cf = self.cf.to_numpy()
        ci = self.ci.to_numpy()
        for c, (x, L) in starts.items():
            lo, hi = self.lo[c], self.lo[c + 1]
            s[lo:hi] = x / L
            v[lo:hi] = 0.0
            t0 = 1.0 / math.sqrt(cf[c, gk.CF_KN])
            cf[c, [gk.CF_L1, gk.CF_L2]] = L
            cf[c, [gk.CF_L01, gk.CF_L02]] = L
            cf[c, [gk.CF_VL1, gk.CF_VL2]] = 0.0
            cf[c, gk.CF_DT] = settings.dt0 * t0
            cf[c, gk.CF_ALPHA] = settings.alpha0
            ci[c, gk.CI_NPOS] = 0
            ci[c, gk.CI_RESET] = 0
            ci[c, gk.CI_BARO] = gk.BARO_ISO
            ci[c, gk.CI_PRIME] = 1  # prime() builds its neighbour list and forces
            ci[c, gk.CI_STATE] = gk.ACTIVE
        self.s.from_numpy(s)
        self.v.from_numpy(v)
        self.cf.from_numpy(cf)
        self.ci.from_numpy(ci)

    def set_tolerances(self, tols: dict, activate: bool = False):
        """Kernel stopping tolerances {cell: (tol_pressure, tol_force)}; optionally re-activate."""
        if not tols:
            return
        cf = self.cf.to_numpy()
        ci = self.ci.to_numpy()
        for c, (tp, tf) in tols.items():
            cf[c, gk.CF_TOLP] = tp
            cf[c, gk.CF_TOLF] = tf
            if activate:
                ci[c, gk.CI_STATE] = gk.ACTIVE
        self.cf.from_numpy(cf)
        self.ci.from_numpy(ci)

    def cell_floats(self) -> np.ndarray:
        """(ncell, NCF) float64 copy of the per-cell floats (sums, lengths, errors)."""
        return self.cf.to_numpy().astype(np.float64)

    def states(self) -> np.ndarray:
        """(ncell, 2) int array: state (gk.ACTIVE, ...) and FIRE iterations of every cell."""
        return self.ci.to_numpy()[:, [gk.CI_STATE, gk.CI_ITER]]

    def results(self, cells=None):
        """{cell: (wrapped centres (n, 2) mm, lengths (2,) mm)} for ``cells`` (default all)."""
        s = self.s.to_numpy().astype(np.float64)
        cf = self.cf.to_numpy().astype(np.float64)
        out = {}
        for c in range(len(self.cells)) if cells is None else cells:
            L = cf[c, [gk.CF_L1, gk.CF_L2]]
            sc = s[self.lo[c]:self.lo[c + 1]]
            out[c] = (np.mod(sc - np.floor(sc), 1.0) * L, L)
        return out


def _precision_eps() -> float:
    """Unit roundoff of the kernels' float type (the runtime's precision)."""
    from taichi_gem.runtime.backend import runtime_info

    return float(np.finfo(runtime_info().np_float).eps)


def _default_mode():
    from taichi_gem.runtime.backend import runtime_info

    return "cells" if runtime_info().on_cpu else "flat"


@dataclass(frozen=True)
class _Criteria:
    """When a packing is done (see PackingReport.accepts) and how hard to try."""

    tol_pressure: float
    tol_force: float
    tol_shear: float
    tol_aspect: float
    max_iter: int
    max_attempts: int
    tol_void: float = 0.02

    def __post_init__(self):
        for name in ("tol_pressure", "tol_force"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v < 1):
                raise ValueError(f"{name} must lie in (0, 1), got {v}")
        for name in ("tol_shear", "tol_aspect", "tol_void"):
            v = getattr(self, name)
            if not (v > 0):
                raise ValueError(f"{name} must be positive (math.inf: no limit), got {v}")
        if int(self.max_iter) < 1 or int(self.max_attempts) < 1:
            raise ValueError("max_iter and max_attempts must be >= 1")
        if int(self.max_iter) > MAX_ITERATIONS:
            raise ValueError(f"max_iter must be <= {MAX_ITERATIONS} (the kernels count FIRE "
                             f"iterations in 32-bit integers), got {self.max_iter}")

    def balanced(self, rep) -> bool:
        return rep is not None and rep.accepts(self.tol_pressure, self.tol_force)

    def selected(self, rep, cell) -> bool:
        """Shear stress, aspect and (sub-cells) void ratio within tolerance."""
        got = rep.cell[1] / rep.cell[0]
        ok = rep.shear_ratio <= self.tol_shear and abs(got / cell.aspect - 1.0) <= self.tol_aspect
        if cell.void_target is not None:
            ok = ok and abs(rep.void_ratio / cell.void_target - 1.0) <= self.tol_void
        return ok


def _perturbed(x, L, aspect, d_mean, rng, expand, jiggle):
    """A re-jamming start: the cell reset to ``aspect`` and expanded, disks jiggled.

    Area grows by (1 + expand)^2, centres move affinely with the cell and then by a normal
    random displacement of standard deviation jiggle * d_mean (mm).
    """
    area = float(L[0] * L[1]) * (1.0 + expand) ** 2
    L1 = math.sqrt(area / aspect)
    Lnew = np.array([L1, aspect * L1])
    xnew = x / L * Lnew + rng.normal(0.0, jiggle * d_mean, size=x.shape)
    return xnew, Lnew


def _relax(cells: Sequence[_CellInit], crit: _Criteria, settings: FireSettings, progress, mode):
    """Relax every cell at its pressure; return [(Packing, PackingReport)] in order.

    Raises ConvergenceError naming the first cell that did not meet every criterion. A
    neighbour-list or bin overflow restarts the whole batch with doubled capacity (the
    results do not depend on capacities).
    """
    mode = mode or _default_mode()
    if mode not in ("cells", "flat"):
        raise ValueError(f"mode must be 'cells' or 'flat', got {mode!r}")
    eps = _precision_eps()
    for cell in cells:
        # a sub-cell keeps about its window; a new packing ends near the jammed lengths
        L = cell.L if cell.anneal else jammed_lengths(cell.r, cell.aspect)
        check_reachable(cell.r, L, cell.pressure, cell.kn, eps,
                        min(crit.tol_pressure, crit.tol_force))
    nbr_cap, bin_cap = FIRST_NEIGHBOUR_SLOTS, FIRST_BIN_SLOTS
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(crit.max_iter), desc="pack", unit="it", leave=False,
                   dynamic_ncols=True)
    try:
        while True:
            batch = _Batch(cells, settings, crit.tol_pressure, crit.tol_force, int(crit.max_iter),
                           nbr_cap, bin_cap, mode)
            try:
                return _drive(batch, cells, crit, settings, bar)
            except _Overflow as exc:
                if exc.bits & errors.ERR_OVERFLOW:
                    nbr_cap *= 2
                if exc.bits & errors.ERR_BIN_OVERFLOW:
                    bin_cap *= 2
                if bar is not None:
                    bar.reset()
    finally:
        if bar is not None:
            bar.close()


def _drive(batch: "_Batch", cells, crit: _Criteria, settings: FireSettings, bar):
    """The per-cell protocol, every decision taken from the cell's own state.

    Each attempt is first relaxed to the screening tolerance ``settings.screen``; its shear
    stress, aspect and (sub-cells) void ratio, read from the kernel's sums, decide whether it
    is worth converging (within 1.5 x the tolerances) or is re-jammed at once from a
    perturbed start (:func:`_perturbed`, seeded by the cell's seed and attempt). A converged
    attempt is measured in numpy (:func:`measure`); if the report does not accept it, the
    kernel tolerances are cut tenfold (up to 4 times); if it is not selected, it is re-jammed.
    """
    n = len(cells)
    phase = ["screen"] * n
    attempts = [1] * n
    cuts = [0] * n
    base = {}
    done = [None] * n
    why = [""] * n
    screen_p = max(crit.tol_pressure, settings.screen)
    screen_f = max(crit.tol_force, settings.screen)
    batch.set_tolerances({c: (screen_p, screen_f) for c in range(n)})
    batch.prime()
    running = batch.run(bar)
    while True:
        restart, tols = {}, {}
        states = batch.states()
        stopped = [c for c in range(n)
                   if phase[c] not in ("done", "failed") and states[c, 0] != gk.ACTIVE]
        results = batch.results(stopped) if stopped else {}
        sums = batch.cell_floats() if stopped else None
        for c in stopped:
            cell = cells[c]
            x, L = results[c]
            state, it = int(states[c, 0]), int(states[c, 1])
            if state != gk.CONVERGED:
                phase[c] = "failed"
                why[c] = f"FIRE did not reach the stopping test within {it} iterations"
                continue
            pk = Packing(x, cell.r, L, dict(cell.meta))
            if c not in base:
                base[c] = (pk.x, pk.cell)
            if phase[c] == "screen":
                if _screen_passes(sums[c], pk, cell, crit):
                    phase[c] = "final"
                    tols[c] = (crit.tol_pressure, crit.tol_force)
                    continue
            else:
                rep = measure(pk, cell.kn, cell.pressure, iterations=it, seed=cell.seed)
                if rep.n_contacts and not crit.balanced(rep) and cuts[c] < 4:
                    cuts[c] += 1
                    tols[c] = (crit.tol_pressure * 0.1 ** cuts[c], crit.tol_force * 0.1 ** cuts[c])
                    continue
                if not crit.balanced(rep):
                    phase[c] = "failed"
                    why[c] = ("no contacts" if not rep.n_contacts else
                              f"|Sigma_aa + p|/p = {rep.stress_error:.2e} (tol {crit.tol_pressure:g}), "
                              f"unbalanced force ratio {rep.unbalanced_force_ratio:.2e} "
                              f"(tol {crit.tol_force:g}) in numpy")
                    continue
                if crit.selected(rep, cell):
                    phase[c] = "done"
                    done[c] = (pk, replace(rep, attempts=attempts[c]))
                    continue
            if attempts[c] >= crit.max_attempts:
                phase[c] = "failed"
                q = _quick(sums[c], pk, cell)
                why[c] = (f"after {attempts[c]} attempts |Sigma12|/p = {q[0]:.3f} "
                          f"(tol {crit.tol_shear:g}), aspect {pk.cell[1] / pk.cell[0]:.4f} "
                          f"(asked {cell.aspect:g}, tol {crit.tol_aspect:g})")
                if cell.void_target is not None:
                    why[c] += (f", void ratio {pk.void_ratio():.4f} (reference "
                               f"{cell.void_target:.4f}, tol {crit.tol_void:g})")
                continue
            # new packings: i.i.d. re-jamming starts around the first relaxed state;
            # sub-cells: from the last one, gently (annealing compacts) while looser than
            # the reference, strongly (a fresh re-jam is looser) while denser
            src, jiggle = base[c], settings.jiggle
            if cell.anneal:
                src = (pk.x, pk.cell)
                if pk.void_ratio() > cell.void_target:
                    jiggle = settings.anneal_jiggle
            rng = np.random.default_rng([cell.seed or 0, attempts[c], len(cell.r)])
            restart[c] = _perturbed(*src, cell.aspect, 2.0 * float(cell.r.mean()), rng,
                                    settings.expand, jiggle)
            attempts[c] += 1
            phase[c] = "screen"
            tols[c] = (screen_p, screen_f)
        if not restart and not tols and not running:
            break
        batch.restart(restart, settings)
        batch.set_tolerances(tols, activate=True)
        if restart:
            batch.prime()
        running = batch.run(bar)
    failed = [c for c in range(n) if phase[c] != "done"]
    if failed:
        c = failed[0]
        raise ConvergenceError(
            f"{len(failed)} of {n} packing(s) not done: cell {c} ({len(cells[c].r)} disks, "
            f"seed {cells[c].seed}) after {batch.states()[c, 1]} FIRE iterations: {why[c]}; "
            "raise max_iter / max_attempts or loosen the tolerances"
        )
    return done


def _quick(cf_row, pk: Packing, cell) -> tuple:
    """|Sigma12|/p from the kernel's virial sum, aspect ratio error, void ratio error."""
    shear = abs(cf_row[gk.CF_SUMS + gk.S_W12]) / (pk.area * cell.pressure)
    aspect = abs(pk.cell[1] / pk.cell[0] / cell.aspect - 1.0)
    void = 0.0 if cell.void_target is None else abs(pk.void_ratio() / cell.void_target - 1.0)
    return shear, aspect, void


def _screen_passes(cf_row, pk, cell, crit, margin=1.5) -> bool:
    shear, aspect, void = _quick(cf_row, pk, cell)
    return (shear <= margin * crit.tol_shear and aspect <= margin * crit.tol_aspect
            and void <= margin * crit.tol_void)


# ------------------------------------------------------------------ public API

_OPTIONS_DOC = """
    tol_pressure : float
        Done when max_a |Sigma_aa + p| / p <= tol_pressure (bounds the pressure error
        and the anisotropy |Sigma11 - Sigma22| / 2p) ...
    tol_force : float
        ... and the unbalanced force ratio <= tol_force ...
    tol_shear : float
        ... and |Sigma12| / p <= tol_shear (a rectangular cell cannot relax shear: a
        packing out of tolerance is re-jammed from a perturbed start, up to
        ``max_attempts`` times; ``math.inf`` accepts any) ...
    tol_aspect : float
        ... and |(L2/L1) / aspect - 1| <= tol_aspect (the per-axis barostat lets the
        shape drift; same re-jamming).
    max_iter : int
        FIRE iterations allowed per cell, all attempts together.
    max_attempts : int
        Relaxations allowed per cell.
    settings : FireSettings, optional
        Algorithm parameters.
    progress : bool
        Show a tqdm progress bar on stderr.
    mode : {"cells", "flat"}, optional
        Kernel layout (default "cells" on CPUs, "flat" on GPUs); results are identical.
"""


def _criteria(tol_pressure, tol_force, tol_shear, tol_aspect, max_iter, max_attempts,
              tol_void=0.02):
    return _Criteria(float(tol_pressure), float(tol_force), float(tol_shear), float(tol_aspect),
                     int(max_iter), int(max_attempts), float(tol_void))


def generate(n: int, pressure: float = 0.2, kn: float = 50.0, seed: int = 1, sizes=None,
             aspect: float = 1.0, *, tol_pressure: float = 1e-4, tol_force: float = 1e-4,
             tol_shear: float = 1e-2, tol_aspect: float = 2e-2, max_iter: int = 300_000,
             max_attempts: int = 200, settings: FireSettings | None = None,
             progress: bool = False, mode: str | None = None):
    """Generate one packing of ``n`` disks at isotropic pressure ``pressure``.

    Parameters
    ----------
    n : int
        Number of disks, >= 2.
    pressure : float
        Target pressure p > 0, MPa: the packing's stress is Sigma = -p I.
    kn : float
        Normal stiffness, N/mm (contact force N = kn * overlap).
    seed : int
        Seed of the numpy Generator (sizes and loose start); same seed, same packing.
    sizes : None, Grading, path, or sequence of n diameters (mm)
        Size distribution (default :data:`taichi_gem.packing.grading.DEFAULT_GRADING`).
    aspect : float
        L2 / L1 of the cell.
    {options}
    Returns
    -------
    packing : Packing
        Centres wrapped into the cell, radii, cell lengths (mm); meta holds ``sizes``.
    report : PackingReport

    Raises
    ------
    ValueError
        Bad arguments (n < 2, pressure <= 0, kn <= 0, aspect <= 0, bad sizes).
    ConvergenceError
        The criteria were not met within ``max_iter`` iterations / ``max_attempts``.
    """
    spec = PackingSpec(n, pressure, kn, seed, sizes, aspect)
    return generate_batch([spec], tol_pressure=tol_pressure, tol_force=tol_force,
                          tol_shear=tol_shear, tol_aspect=tol_aspect, max_iter=max_iter,
                          max_attempts=max_attempts, settings=settings, progress=progress,
                          mode=mode)[0]


def generate_batch(specs: Sequence[PackingSpec], *, tol_pressure: float = 1e-4,
                   tol_force: float = 1e-4, tol_shear: float = 1e-2, tol_aspect: float = 2e-2,
                   max_iter: int = 300_000, max_attempts: int = 200,
                   settings: FireSettings | None = None, progress: bool = False,
                   mode: str | None = None):
    """Generate several independent packings, solved together in one batch.

    Each result is identical to what :func:`generate` gives for the same spec alone.

    Parameters
    ----------
    specs : sequence of PackingSpec
    {options}
    Returns
    -------
    list of (Packing, PackingReport), in the order of ``specs``.
    """
    crit = _criteria(tol_pressure, tol_force, tol_shear, tol_aspect, max_iter, max_attempts)
    specs = list(specs)
    if not specs:
        raise ValueError("generate_batch needs at least one PackingSpec")
    for sp in specs:
        if not isinstance(sp, PackingSpec):
            raise TypeError(f"expected PackingSpec, got {type(sp).__name__}")
    settings = settings or FireSettings()
    cells = [_loose_state(sp, settings) for sp in specs]
    return _relax(cells, crit, settings, progress, mode)


def window_lengths(reference: Packing, lam: float, aspect: float) -> np.ndarray:
    """Window lengths (L1, L2), mm, of characteristic length ``lam`` (paper (41)) and aspect.

    L1 + L2 = lam (L1_0 + L2_0), L2 = aspect L1.
    """
    spec = SubcellSpec(lam, aspect)
    total = spec.lam * float(reference.cell.sum())
    L1 = total / (1.0 + spec.aspect)
    return np.array([L1, spec.aspect * L1])


def cut_window(reference: Packing, lam: float, aspect: float = 1.0,
               origin=(0.0, 0.0)) -> Packing:
    """The disks of ``reference`` whose centres lie in a window, as a periodic packing.

    The window [o1, o1 + L1) x [o2, o2 + L2) (taken periodically in the reference) has
    L1 + L2 = lam (L1_0 + L2_0) and L2 = aspect L1. The result is not in equilibrium:
    disks facing each other across the new periodic boundary may overlap or leave gaps.

    Raises
    ------
    ValueError
        lam outside (0, 1], aspect <= 0, a window larger than the reference cell, or
        fewer than 2 disks in it.
    """
    spec = SubcellSpec(lam, aspect, origin)
    L = window_lengths(reference, spec.lam, spec.aspect)
    L0 = reference.cell
    if np.any(L > L0 * (1.0 + 1e-12)):
        raise ValueError(
            f"window {L[0]:.4g} x {L[1]:.4g} mm (lambda {spec.lam:g}, aspect {spec.aspect:g}) "
            f"does not fit in the reference cell {L0[0]:.4g} x {L0[1]:.4g} mm"
        )
    L = np.minimum(L, L0)
    u = np.mod(reference.x - np.asarray(spec.origin), L0)
    keep = (u[:, 0] < L[0]) & (u[:, 1] < L[1])
    if np.count_nonzero(keep) < 2:
        raise ValueError(
            f"window {L[0]:.4g} x {L[1]:.4g} mm (lambda {spec.lam:g}) holds "
            f"{np.count_nonzero(keep)} disk(s); a sub-cell needs at least 2"
        )
    return Packing(u[keep], reference.r[keep], L, {})


def subcell_batch(reference: Packing, windows: Sequence[SubcellSpec], pressure: float = 0.2,
                  kn: float = 50.0, *, tol_pressure: float = 1e-4, tol_force: float = 1e-4,
                  tol_shear: float = 1e-2, tol_aspect: float = 2e-2, tol_void: float = 2e-2,
                  max_iter: int = 300_000, max_attempts: int = 200,
                  settings: FireSettings | None = None, progress: bool = False,
                  mode: str | None = None):
    """Cut several windows from ``reference`` and re-equilibrate them together at ``pressure``.

    Each window (see :func:`cut_window`) is made periodic as cut and relaxed by the same
    FIRE + barostat as :func:`generate`: seam overlaps push disks apart and the barostat
    first expands, then recompresses the cell until Sigma = -p I again.

    Parameters
    ----------
    reference : Packing
    windows : sequence of SubcellSpec
    pressure : float
        MPa.
    kn : float
        N/mm.
    tol_void : float
        Relative tolerance on the void ratio against the reference's.
    {options}
    Returns
    -------
    list of (Packing, PackingReport); meta of each packing holds lambda, aspect, origin.
    """
    crit = _criteria(tol_pressure, tol_force, tol_shear, tol_aspect, max_iter, max_attempts,
                     tol_void)
    pressure = _check_positive("pressure", pressure, " (MPa)")
    kn = _check_positive("kn", kn, " (N/mm)")
    settings = settings or FireSettings()
    cells = []
    seed = reference.meta.get("seed")
    try:
        seed = int(seed) if seed is not None else None
    except ValueError:
        seed = None
    for w in windows:
        if not isinstance(w, SubcellSpec):
            raise TypeError(f"expected SubcellSpec, got {type(w).__name__}")
        win = cut_window(reference, w.lam, w.aspect, w.origin)
        meta = {"lambda": repr(w.lam), "aspect": repr(w.aspect),
                "origin_mm": f"{w.origin[0]!r} {w.origin[1]!r}",
                "reference_n": str(reference.n),
                "reference_void_ratio": f"{reference.void_ratio():.6f}"}
        if "sizes" in reference.meta:
            meta["sizes"] = reference.meta["sizes"]
        cells.append(_CellInit(win.x, win.r, win.cell, pressure, kn, seed, meta, w.aspect,
                               void_target=reference.void_ratio(), anneal=True))
    if not cells:
        raise ValueError("subcell_batch needs at least one SubcellSpec")
    return _relax(cells, crit, settings, progress, mode)


def subcell(reference: Packing, lam: float, aspect: float = 1.0, pressure: float = 0.2,
            kn: float = 50.0, *, origin=(0.0, 0.0), tol_pressure: float = 1e-4,
            tol_force: float = 1e-4, tol_shear: float = 1e-2, tol_aspect: float = 2e-2,
            tol_void: float = 2e-2, max_iter: int = 300_000, max_attempts: int = 200,
            settings: FireSettings | None = None, progress: bool = False,
            mode: str | None = None):
    """A sub-cell of ``reference``: window of characteristic length ``lam``, re-equilibrated.

    Parameters
    ----------
    reference : Packing
        The reference cell (e.g. Model A100), L1_0 x L2_0.
    lam : float
        lambda = (L1 + L2) / (L1_0 + L2_0), paper (41), in (0, 1].
    aspect : float
        L2 / L1: 1 for Series A, 2 for Series B (taller than wide).
    pressure : float
        Pressure of the re-equilibration, MPa.
    kn : float
        Normal stiffness, N/mm.
    origin : (float, float)
        Lower-left corner of the window in the reference, mm.
    tol_void : float
        Relative tolerance on the void ratio against the reference's.
    {options}
    Returns
    -------
    (Packing, PackingReport)
    """
    return subcell_batch(reference, [SubcellSpec(lam, aspect, origin)], pressure, kn,
                         tol_pressure=tol_pressure, tol_force=tol_force, tol_shear=tol_shear,
                         tol_aspect=tol_aspect, tol_void=tol_void, max_iter=max_iter,
                         max_attempts=max_attempts, settings=settings, progress=progress,
                         mode=mode)[0]


for _f in (generate, generate_batch, subcell_batch, subcell):
    _f.__doc__ = _f.__doc__.replace("    {options}\n", _OPTIONS_DOC.lstrip("\n") + "\n")
del _f
