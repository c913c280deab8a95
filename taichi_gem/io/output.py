"""Results of a two-scale run: VTU + PVD time series for ParaView, and CSV histories.

No Taichi here: every writer takes plain arrays (meshio is imported inside the writers).

Time series (one ``.vtu`` per written load step, indexed by a ``.pvd`` collection whose
``timestep`` is the load-step number, so that loading and unloading keep their order):

- ``fields.pvd`` -> ``fields/step_NNNNN.vtu``: the mesh (quads). Point data
  ``displacement`` (mm, z = 0 so ParaView's *Warp By Vector* works) and every Gauss-point
  field projected to the nodes (``*_nodal``); cell data the element means.
- ``gauss.pvd`` -> ``gauss/step_NNNNN.vtu``: one vertex per Gauss point at its reference
  position, with the Gauss-point fields, the interpolated displacement and the contact
  counts of its cell.

Gauss-point fields (DESIGN.md section 2 signs, tension-positive):

============== ======= ====================================================
name            shape   meaning
============== ======= ====================================================
Sigma           3       stress [S11, S22, S12], MPa
E               3       strain [E11, E22, gamma12] (engineering shear)
eps_vol         1       E11 + E22 (plane strain), dilatancy > 0
dev_strain      1       norm of the in-plane deviatoric strain |e|, e = E - (tr E / 2) I
dev_stress      1       norm of the in-plane deviatoric stress |s|, MPa
mean_stress     1       (S11 + S22) / 2, MPa
============== ======= ====================================================

Projection to the nodes: the bilinear field through the four Gauss values of each element
is evaluated at its corners (exact for bilinear fields), then the corner values of the
elements that share a node are averaged.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = [
    "gauss_fields",
    "project_to_nodes",
    "SeriesWriter",
    "RowLog",
    "write_csv",
    "write_pvd",
]


def gauss_fields(strain: np.ndarray, stress: np.ndarray) -> dict:
    """The Gauss-point fields of the module table from (n_gp, 3) strain and stress.

    Examples
    --------
    >>> f = gauss_fields(np.array([[1e-3, -1e-3, 0.0]]), np.array([[-0.1, -0.3, 0.0]]))
    >>> float(f["eps_vol"][0]), round(float(f["dev_strain"][0]), 12), float(f["mean_stress"][0])
    (0.0, 0.001414213562, -0.2)
    """
    E = np.asarray(strain, dtype=np.float64)
    S = np.asarray(stress, dtype=np.float64)
    e12 = 0.5 * E[:, 2]
    dev_e = np.sqrt(0.5 * (E[:, 0] - E[:, 1]) ** 2 + 2.0 * e12**2)
    dev_s = np.sqrt(0.5 * (S[:, 0] - S[:, 1]) ** 2 + 2.0 * S[:, 2] ** 2)
    return {
        "Sigma": S.copy(),
        "E": E.copy(),
        "eps_vol": E[:, 0] + E[:, 1],
        "dev_strain": dev_e,
        "dev_stress": dev_s,
        "mean_stress": 0.5 * (S[:, 0] + S[:, 1]),
    }


def project_to_nodes(elements: np.ndarray, n_nodes: int, N_gp: np.ndarray,
                     values: np.ndarray) -> np.ndarray:
    """Gauss-point values to the nodes: bilinear extrapolation, then averaging.

    Parameters
    ----------
    elements : (m, 4) int array
    n_nodes : int
    N_gp : (4, 4) array
        Shape functions at the Gauss points (``Quadrature.N``): gp value = N_gp @ corner values.
    values : (4 m,) or (4 m, k) array
        Element-major Gauss-point values.

    Returns
    -------
    (n_nodes,) or (n_nodes, k) array

    Examples
    --------
    >>> from taichi_gem.macro import rectangle, quadrature
    >>> m = rectangle(2.0, 1.0, 2, 1); q = quadrature(m)
    >>> x = q.x.reshape(-1, 2)[:, 0]           # a linear field is reproduced exactly
    >>> np.allclose(project_to_nodes(m.elements, m.n_nodes, q.N, x), m.nodes[:, 0])
    True
    """
    v = np.asarray(values, dtype=np.float64)
    flat = v.ndim == 1
    v = v.reshape(len(elements), 4, -1)
    corner = np.einsum("ag,mgk->mak", np.linalg.inv(N_gp), v)
    out = np.zeros((n_nodes, v.shape[-1]))
    np.add.at(out, elements.ravel(), corner.reshape(-1, v.shape[-1]))
    count = np.bincount(elements.ravel(), minlength=n_nodes).astype(np.float64)
    out /= np.maximum(count, 1.0)[:, None]
    return out[:, 0] if flat else out


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_pvd(path, entries: Sequence[tuple]) -> None:
    """A ParaView collection: ``entries`` of (timestep, relative file name)."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    lines += [f'    <DataSet timestep="{t:g}" group="" part="0" file="{f}"/>' for t, f in entries]
    lines += ["  </Collection>", "</VTKFile>", ""]
    _atomic_write_text(Path(path), "\n".join(lines))


def write_csv(path, header: Sequence[str], rows) -> None:
    """A CSV with a header line; integers stay integers, floats are written with repr."""
    def fmt(v):
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        return repr(float(v))

    text = ",".join(header) + "\n" + "".join(",".join(fmt(v) for v in r) + "\n" for r in rows)
    _atomic_write_text(Path(path), text)


class RowLog:
    """A CSV log written a row at a time, each row on the disk when ``append`` returns (a
    killed run keeps the rows it wrote), e.g. ``trials.csv`` and ``substeps.csv``.

    ``rows`` (the number of data rows) goes into each checkpoint; a run resumed from it
    keeps that many rows and drops those written after it (the work it does again), so
    the log of a resumed run has the rows of the run that was not interrupted.

    Parameters
    ----------
    path : path
    header : str
        The column names, comma-separated (written to a new log).
    resume : bool
        Continue the file if it exists (else a new log, header only).
    keep : int, optional
        With ``resume``: keep this many data rows of the file (all if None, or if it has
        fewer).
    """

    def __init__(self, path, header: str, *, resume: bool, keep: int | None = None):
        self.path = Path(path)
        if not (resume and self.path.is_file()):
            self.path.write_text(header + "\n")
            self.rows = 0
            return
        lines = [ln for ln in self.path.read_text().splitlines() if ln]
        if keep is not None and keep < len(lines) - 1:
            lines = lines[:1 + max(int(keep), 0)]
            _atomic_write_text(self.path, "\n".join(lines) + "\n")
        self.rows = max(len(lines) - 1, 0)

    def append(self, values: Sequence[str]) -> None:
        """Write one row (strings, joined by commas)."""
        with open(self.path, "a") as fh:
            fh.write(",".join(values) + "\n")
        self.rows += 1


def _vec3(a: np.ndarray) -> np.ndarray:
    return np.column_stack([a, np.zeros(len(a))])


class SeriesWriter:
    """Writes ``fields.pvd`` (and ``gauss.pvd``) with one VTU per written step.

    Parameters
    ----------
    out_dir : path
    mesh : macro.Mesh
    quad : macro.Quadrature
    gauss : bool
        Also write the Gauss-point cloud series.
    """

    def __init__(self, out_dir, mesh, quad, gauss: bool = True):
        self.out = Path(out_dir)
        self.mesh, self.quad, self.gauss = mesh, quad, bool(gauss)
        self.steps: list[int] = []
        for sub in ("fields", "gauss") if gauss else ("fields",):
            (self.out / sub).mkdir(parents=True, exist_ok=True)

    def restore(self, steps: Sequence[int]) -> None:
        """Continue a series whose steps ``steps`` were written (on resume)."""
        self.steps = [int(s) for s in steps]
        self._write_collections()

    def write(self, step: int, u: np.ndarray, strain: np.ndarray, stress: np.ndarray,
              cell_data: dict | None = None) -> None:
        """Write load step ``step``.

        Parameters
        ----------
        u : (n_dofs,) array
            Nodal displacements, mm.
        strain, stress : (n_gp, 3) arrays
        cell_data : dict of (n_gp,) arrays, optional
            Extra Gauss-point values (e.g. contact counts of each cell).
        """
        import meshio

        mesh, quad = self.mesh, self.quad
        fields = gauss_fields(strain, stress)
        disp = np.asarray(u, dtype=np.float64).reshape(-1, 2)
        point_data = {"displacement": _vec3(disp)}
        cell_mean = {}
        for name, v in fields.items():
            point_data[f"{name}_nodal"] = project_to_nodes(mesh.elements, mesh.n_nodes,
                                                           quad.N, v)
            cell_mean[name] = [v.reshape(mesh.n_elements, 4, *v.shape[1:]).mean(axis=1)]
        name = f"step_{int(step):05d}.vtu"
        meshio.Mesh(_vec3(mesh.nodes), [("quad", np.asarray(mesh.elements))],
                    point_data=point_data, cell_data=cell_mean).write(
            self.out / "fields" / name, binary=True)
        if self.gauss:
            xg = quad.x.reshape(-1, 2)
            ug = np.einsum("ga,mai->mgi", quad.N, disp[mesh.elements]).reshape(-1, 2)
            data = dict(fields, displacement=_vec3(ug))
            for k, v in (cell_data or {}).items():
                data[k] = np.asarray(v, dtype=np.float64)
            n = len(xg)
            meshio.Mesh(_vec3(xg), [("vertex", np.arange(n)[:, None])],
                        point_data=data).write(self.out / "gauss" / name, binary=True)
        self.steps = [s for s in self.steps if s < int(step)] + [int(step)]
        self._write_collections()

    def _write_collections(self) -> None:
        for sub in ("fields", "gauss") if self.gauss else ("fields",):
            write_pvd(self.out / f"{sub}.pvd",
                      [(s, f"{sub}/step_{s:05d}.vtu") for s in self.steps])
