"""Disk size distributions: a default sand-like grading and user-supplied curves.

A :class:`Grading` is a cumulative curve, percent passing (by number of disks) against
diameter (mm), given at knots and interpolated linearly in ``log(d)`` between them, as a
grading curve is drawn on the usual semi-logarithmic chart. Disks are drawn from it by
inverse-CDF sampling with a seeded :class:`numpy.random.Generator`.

The default, :data:`DEFAULT_GRADING`, is log-uniform in [0.7, 1.4] mm: a straight line on
the grading chart from 0 % at 0.7 mm to 100 % at 1.4 mm. Its median is 0.99 mm and its
coefficient of uniformity ``Cu = d60/d10 = 2**0.5 = 1.41``, the uniform grading of a
standard sand such as Toyoura sand (Cu about 1.3-1.5) scaled to d50 of about 1 mm. The
coefficient of variation of the diameter is 0.20, enough polydispersity that disk
packings do not crystallise.

A cumulative-curve CSV has a header naming the columns ``diameter_mm`` and
``percent_passing`` (other columns are ignored), ``#`` comment lines, and one knot per row,
e.g.::

    diameter_mm,percent_passing
    0.7,0
    0.9,30
    1.1,75
    1.4,100

Rows may come in either order of diameter (sieve tables often list the coarsest first); after
sorting by diameter, percent passing must not decrease and must run from 0 to 100.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class GradingError(ValueError):
    """A grading curve or list of diameters that cannot be used (one-line message)."""


@dataclass(frozen=True)
class Grading:
    """A cumulative size curve (percent passing by number against diameter).

    Attributes
    ----------
    diameter_mm : tuple of float, length m >= 2
        Knot diameters, mm, strictly increasing and positive.
    percent_passing : tuple of float, length m
        Percent of disks (by number) with a smaller diameter, non-decreasing from 0 to 100.
    name : str
        A label written into packing metadata.

    Examples
    --------
    >>> g = Grading((0.5, 2.0), (0.0, 100.0))
    >>> round(g.median(), 6)
    1.0
    >>> [round(v, 3) for v in g.quantile([0.0, 0.25, 1.0])]
    [0.5, 0.707, 2.0]
    """

    diameter_mm: tuple
    percent_passing: tuple
    name: str = "custom"

    def __post_init__(self):
        d = tuple(float(v) for v in self.diameter_mm)
        p = tuple(float(v) for v in self.percent_passing)
        object.__setattr__(self, "diameter_mm", d)
        object.__setattr__(self, "percent_passing", p)
        if len(d) != len(p):
            raise GradingError(f"grading has {len(d)} diameters but {len(p)} percentages")
        if len(d) < 2:
            raise GradingError("grading needs at least two points (diameter_mm, percent_passing)")
        if not all(math.isfinite(v) and v > 0 for v in d):
            raise GradingError(f"grading diameters must be positive and finite, got {list(d)}")
        if any(b <= a for a, b in zip(d, d[1:])):
            raise GradingError(f"grading diameters must be strictly increasing, got {list(d)}")
        if not all(math.isfinite(v) and 0.0 <= v <= 100.0 for v in p):
            raise GradingError(f"percent_passing must lie in [0, 100], got {list(p)}")
        for (da, pa), (db, pb) in zip(zip(d, p), zip(d[1:], p[1:])):
            if pb < pa:
                raise GradingError(
                    f"percent_passing is not monotone: {pa:g} % at {da:g} mm but {pb:g} % at {db:g} mm"
                )
        if p[0] != 0.0 or p[-1] != 100.0:
            raise GradingError(
                f"percent_passing must run from 0 to 100 (got {p[0]:g} ... {p[-1]:g}); "
                "add the finest and coarsest sizes"
            )

    @classmethod
    def from_csv(cls, path) -> "Grading":
        """Read a cumulative curve from a CSV with columns ``diameter_mm, percent_passing``.

        Parameters
        ----------
        path : str or Path
            The CSV file; ``#`` lines and blank lines are skipped.

        Raises
        ------
        GradingError
            Missing file or columns, non-numeric values, non-monotone curve (one line,
            naming the file and line).
        """
        path = Path(path)
        if not path.is_file():
            raise GradingError(f"{path}: no such grading file")
        header = None
        rows = []
        with path.open(newline="") as fh:
            for lineno, line in enumerate(fh, start=1):
                text = line.strip()
                if not text or text.startswith("#"):
                    continue
                cells = [c.strip() for c in next(csv.reader([text]))]
                if header is None:
                    header = [c.lower() for c in cells]
                    missing = [k for k in ("diameter_mm", "percent_passing") if k not in header]
                    if missing:
                        raise GradingError(
                            f"{path}:{lineno}: header must name columns diameter_mm,percent_passing; "
                            f"got {text!r}"
                        )
                    idx = header.index("diameter_mm"), header.index("percent_passing")
                    continue
                if len(cells) != len(header):
                    raise GradingError(f"{path}:{lineno}: expected {len(header)} values, got {len(cells)}")
                try:
                    rows.append((float(cells[idx[0]]), float(cells[idx[1]]), lineno))
                except ValueError:
                    raise GradingError(f"{path}:{lineno}: non-numeric value in {text!r}") from None
        if header is None:
            raise GradingError(f"{path}: empty grading file (need a header diameter_mm,percent_passing)")
        rows.sort(key=lambda t: t[0])
        for (da, _, la), (db, _, lb) in zip(rows, rows[1:]):
            if db == da:
                raise GradingError(f"{path}:{lb}: diameter {db:g} mm repeated (also on line {la})")
        try:
            return cls(tuple(t[0] for t in rows), tuple(t[1] for t in rows), name=path.name)
        except GradingError as exc:
            raise GradingError(f"{path}: {exc}") from None

    def quantile(self, q) -> np.ndarray:
        """Inverse CDF: the diameter (mm) below which a fraction ``q`` of the disks lies.

        Parameters
        ----------
        q : float or array, values in [0, 1]

        Returns
        -------
        ndarray of float64, shape of ``q``
            Diameters, mm; linear in ``log(d)`` between knots, so flat stretches of the
            curve (no disks in that range) are skipped.
        """
        q = np.asarray(q, dtype=np.float64)
        if np.any((q < 0) | (q > 1)):
            raise GradingError("quantile levels must lie in [0, 1]")
        pp = np.asarray(self.percent_passing)
        logd = np.log(np.asarray(self.diameter_mm))
        target = 100.0 * q
        hi = np.clip(np.searchsorted(pp, target, side="left"), 1, len(pp) - 1)
        lo = hi - 1
        span = pp[hi] - pp[lo]
        frac = np.where(span > 0, (target - pp[lo]) / np.where(span > 0, span, 1.0), 0.0)
        return np.exp(logd[lo] + np.clip(frac, 0.0, 1.0) * (logd[hi] - logd[lo]))

    def median(self) -> float:
        """d50, mm."""
        return float(self.quantile(0.5))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` diameters (mm) drawn by inverse-CDF sampling with ``rng``."""
        return self.quantile(rng.random(n))


#: Default grading: log-uniform in [0.7, 1.4] mm (d50 = 0.99 mm, Cu = 1.41, CV = 0.20).
DEFAULT_GRADING = Grading((0.7, 1.4), (0.0, 100.0), name="loguniform-0.7-1.4mm")


def diameters(n: int, sizes, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Disk diameters for a packing of ``n`` disks.

    Parameters
    ----------
    n : int
        Number of disks.
    sizes : None, Grading, str or Path, or sequence of float
        ``None``: :data:`DEFAULT_GRADING`; a :class:`Grading`; a path to a cumulative-curve
        CSV; or exactly ``n`` diameters (mm), used as given.
    rng : numpy.random.Generator
        Source of randomness for sampling a grading.

    Returns
    -------
    d : (n,) float64 array
        Diameters, mm.
    label : str
        What the sizes came from (for packing metadata).
    """
    if sizes is None:
        sizes = DEFAULT_GRADING
    if isinstance(sizes, (str, Path)):
        sizes = Grading.from_csv(sizes)
    if isinstance(sizes, Grading):
        return sizes.sample(n, rng), sizes.name
    d = np.asarray(sizes, dtype=np.float64).reshape(-1)
    if d.size != n:
        raise GradingError(f"sizes: got {d.size} diameters for n = {n} disks (give n diameters or a grading)")
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise GradingError("sizes: diameters must be positive and finite")
    return d.copy(), "list"
