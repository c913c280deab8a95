"""Periodic disk packings: the CSV file of DESIGN.md section 6, and simple constructors.

File format::

    # cell L1 L2            rectangular periodic cell, lengths in mm
    # key value             optional metadata (pressure_MPa, kn_N_per_mm, seed, ...)
    x,y,r                   header
    0.512,1.203,0.25        one disk per row: centre (mm) and radius (mm)

Centres may lie outside [0, L) (they are taken modulo the cell). The file is UTF-8 text; a
leading byte-order mark (spreadsheets write one) is dropped. Bad files raise
:class:`PackingError` with a one-line message naming the file, line and value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class PackingError(ValueError):
    """A packing file or packing argument that cannot be used (one-line message)."""


@dataclass(frozen=True)
class Packing:
    """A periodic packing of disks in a rectangular cell.

    Attributes
    ----------
    x : (n, 2) float64 array
        Disk centres, mm.
    r : (n,) float64 array
        Radii, mm (> 0).
    cell : (2,) float64 array
        Cell lengths L1, L2, mm; the periodic cell matrix is H = diag(L1, L2).
    meta : dict[str, str]
        Free-form metadata from ``# key value`` comment lines.
    """

    x: np.ndarray
    r: np.ndarray
    cell: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        x = np.asarray(self.x, dtype=np.float64).reshape(-1, 2)
        r = np.asarray(self.r, dtype=np.float64).reshape(-1)
        cell = np.asarray(self.cell, dtype=np.float64).reshape(2)
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "cell", cell)
        if len(x) != len(r):
            raise PackingError(f"packing has {len(x)} centres but {len(r)} radii")
        if len(r) < 1:
            raise PackingError("packing has no disks")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r))):
            raise PackingError("packing has non-finite coordinates or radii")
        if np.any(r <= 0):
            raise PackingError(f"packing has a non-positive radius ({r.min():g} mm)")
        if not np.all(np.isfinite(cell)) or np.any(cell <= 0):
            raise PackingError(f"cell lengths must be positive, got {cell.tolist()} mm")

    @property
    def n(self) -> int:
        """Number of disks."""
        return len(self.r)

    @property
    def H(self) -> np.ndarray:
        """(2, 2) periodic cell matrix (columns are the cell vectors), mm."""
        return np.diag(self.cell)

    @property
    def area(self) -> float:
        """Cell area, mm^2."""
        return float(self.cell[0] * self.cell[1])

    def void_ratio(self) -> float:
        """Void ratio e = (A - A_solid) / A_solid (overlaps not subtracted)."""
        solid = float(np.pi * np.sum(self.r**2))
        return (self.area - solid) / solid

    def wrapped(self) -> "Packing":
        """The same packing with centres wrapped into [0, L1) x [0, L2)."""
        return Packing(np.mod(self.x, self.cell), self.r, self.cell, dict(self.meta))


def _decoded(raw: bytes, path, lineno: int) -> str:
    """Line ``lineno`` of a packing file as text: UTF-8, a leading byte-order mark (which
    spreadsheets write) dropped; other bytes are a :class:`PackingError` naming the line."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PackingError(f"{path}:{lineno}: byte {exc.start + 1} of the line is not UTF-8 "
                           f"text ({raw[exc.start:exc.start + 1]!r}); save the file as UTF-8") from None
    return text.removeprefix("\ufeff") if lineno == 1 else text


def read_packing(path, cell=None) -> Packing:
    """Read a packing CSV (UTF-8; a byte-order mark is allowed).

    Parameters
    ----------
    path : str or Path
        The CSV file.
    cell : (L1, L2) or None
        Cell lengths (mm) given on the command line; required if the file has no
        ``# cell`` line, and overrides it otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise PackingError(f"{path}: no such packing file")
    file_cell = None
    meta: dict[str, str] = {}
    rows = []
    header = None
    for lineno, raw in enumerate(path.read_bytes().splitlines(), start=1):
        line = _decoded(raw, path, lineno).strip()
        if not line:
            continue
        if line.startswith("#"):
            words = line[1:].split()
            if not words:
                continue
            if words[0] == "cell":
                if len(words) != 3:
                    raise PackingError(f"{path}:{lineno}: '# cell' needs two lengths L1 L2 (mm)")
                try:
                    file_cell = (float(words[1]), float(words[2]))
                except ValueError:
                    raise PackingError(f"{path}:{lineno}: cell lengths {words[1:]} are not numbers") from None
            elif len(words) >= 2:
                meta[words[0]] = " ".join(words[1:])
            continue
        if header is None:
            header = [h.strip().lower() for h in line.split(",")]
            for need in ("x", "y", "r"):
                if need not in header:
                    raise PackingError(f"{path}:{lineno}: header must name columns x,y,r, got {line!r}")
            ix, iy, ir = (header.index(k) for k in ("x", "y", "r"))
            continue
        parts = line.split(",")
        if len(parts) != len(header):
            raise PackingError(f"{path}:{lineno}: expected {len(header)} values, got {len(parts)}")
        try:
            rows.append((float(parts[ix]), float(parts[iy]), float(parts[ir])))
        except ValueError:
            raise PackingError(f"{path}:{lineno}: non-numeric value in {line!r}") from None
    if header is None:
        raise PackingError(f"{path}: no header line x,y,r")
    if not rows:
        raise PackingError(f"{path}: no disks")
    if cell is None:
        cell = file_cell
    if cell is None:
        raise PackingError(f"{path}: no '# cell L1 L2' line; give --cell L1 L2 (mm)")
    data = np.array(rows, dtype=np.float64)
    if np.any(data[:, 2] <= 0):
        bad = int(np.argmax(data[:, 2] <= 0))
        raise PackingError(f"{path}: disk {bad} has non-positive radius {data[bad, 2]:g} mm")
    try:
        return Packing(data[:, :2], data[:, 2], np.asarray(cell, dtype=np.float64), meta)
    except PackingError as exc:
        raise PackingError(f"{path}: {exc}") from None


def write_packing(path, packing: Packing, **meta) -> Path:
    """Write ``packing`` as CSV (full float64 precision); extra ``meta`` become comments."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    allmeta = dict(packing.meta)
    allmeta.update({k: str(v) for k, v in meta.items()})
    with path.open("w") as fh:
        fh.write(f"# cell {float(packing.cell[0])!r} {float(packing.cell[1])!r}\n")
        for k, v in allmeta.items():
            fh.write(f"# {k} {v}\n")
        fh.write("x,y,r\n")
        for (x, y), r in zip(packing.x.tolist(), packing.r.tolist()):
            fh.write(f"{x!r},{y!r},{r!r}\n")
    return path


def hexagonal_packing(nx: int, ny: int, radius: float = 0.5) -> Packing:
    """Regular hexagonal (triangular-lattice) packing of equal touching disks.

    Rows of ``nx`` disks spaced 2r, every other row shifted by r, rows sqrt(3) r apart.
    The periodic cell is ``2 r nx`` by ``sqrt(3) r ny``; ``ny`` must be even so the
    lattice is periodic. Every disk touches six neighbours at zero overlap.

    >>> p = hexagonal_packing(4, 2)
    >>> p.n, [round(v, 6) for v in p.cell]
    (8, [4.0, 1.732051])
    """
    if nx < 1 or ny < 2 or ny % 2:
        raise PackingError(f"hexagonal packing needs nx >= 1 and an even ny >= 2, got {nx}, {ny}")
    if radius <= 0:
        raise PackingError(f"radius must be positive, got {radius}")
    d = 2.0 * radius
    h = math.sqrt(3.0) * radius
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    x = (i + 0.5 * (j % 2) + 0.25) * d
    y = (j + 0.5) * h
    pts = np.column_stack([x.ravel(), y.ravel()])
    return Packing(pts, np.full(len(pts), radius), np.array([nx * d, ny * h]))
