"""A scene made concrete: the mesh, the prepared cells and the loading function.

:func:`build_problem` turns a parsed :class:`~taichi_gem.io.scene.Scene` into the objects the
coupled path needs (:mod:`taichi_gem.coupling.fe2`); every set name, load and unloading
choice is checked against the mesh first, with one line naming the scene key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from taichi_gem.cell.params import ContactParams, SolverSettings
from taichi_gem.coupling.fe2 import StressTraction, make_cells
from taichi_gem.macro import (Dirichlet, Loads, Pressure, Traction, quadrature, read_mesh,
                              rectangle)
from taichi_gem.packing.disks import hexagonal_packing, read_packing
from taichi_gem.packing.generate import default_packing_path

__all__ = ["Problem", "build_problem", "scene_packing"]


@dataclass(frozen=True, eq=False)
class Problem:
    """A scene made concrete: mesh, quadrature, cells, and the loading function."""

    scene: object
    mesh: object
    quad: object
    material: object
    loading: Callable
    sets: tuple  # node-set names reported in load_displacement.csv
    factors: tuple


def scene_packing(spec):
    """The packing of a scene's ``[cells]`` (``default``, ``hexagonal`` or a CSV file)."""
    if spec.packing == "default":
        return read_packing(default_packing_path())
    if spec.packing == "hexagonal":
        return hexagonal_packing(spec.hex_nx, spec.hex_ny, spec.hex_radius_mm)
    return read_packing(spec.path, cell=spec.cell_mm)


def build_problem(scene, workers=None) -> Problem:
    """Mesh, cells (prepared: equilibrated, bonded) and loads of a scene; the cells in the
    Ray actors of ``workers`` (a :class:`taichi_gem.coupling.shards.Workers`) if given.

    Raises
    ------
    ValueError
        A set name the mesh lacks, a bad mesh or packing file (one line).
    """
    src, ms, cs = scene.source, scene.mesh, scene.cells
    if ms.kind == "rectangle":
        mesh = rectangle(ms.width_mm, ms.height_mm, ms.nx, ms.ny, origin=ms.origin_mm)
    else:
        mesh = read_mesh(ms.file)
    for i, bc in enumerate(scene.displacements):
        if bc.set not in mesh.node_sets:
            raise ValueError(f"{src}: [[displacement]] #{i + 1} set = {bc.set!r}: the mesh has "
                             f"no node set of that name (it has {sorted(mesh.node_sets)})")
    for ld in scene.loads:
        n = [x for x in scene.loads if x.kind == ld.kind].index(ld) + 1
        if ld.set not in mesh.edge_sets:
            raise ValueError(f"{src}: [[{ld.kind}]] #{n} set = {ld.set!r}: the mesh has no "
                             f"edge set of that name (it has {sorted(mesh.edge_sets)})")
        inner = mesh.interior_edges(ld.set)
        if inner.size:
            raise ValueError(f"{src}: [[{ld.kind}]] #{n} set = {ld.set!r}: {inner.size} of the "
                             f"{len(mesh.edge_sets[ld.set])} edges of physical group {ld.set!r} "
                             "lie inside the mesh (shared by two elements); loads act on the "
                             "boundary only")
    un = scene.path.unload
    if un is not None and not any(bc.set == un and bc.value_mm != 0 for bc in scene.displacements):
        raise ValueError(f"{src}: [path] unload = {un!r}: needs a [[displacement]] on that node "
                         "set with value_mm != 0 (its reaction is the load brought back to zero)")
    quad = quadrature(mesh)
    params = ContactParams(kn=cs.kn_N_per_mm, kt=cs.kt_N_per_mm, phi_deg=cs.phi_deg,
                           cn=cs.cn_MPa, ct=cs.ct_MPa)
    settings = SolverSettings(tol_eq=cs.tol_eq, tol_stall=cs.tol_stall,
                              max_newton=cs.max_newton, pcg_rtol=cs.pcg_rtol,
                              tangent_rtol=cs.tangent_rtol, tangent_lu=cs.tangent_lu,
                              max_substeps=scene.solver.cell_substeps,
                              max_restarts=scene.solver.cell_restarts)
    material = make_cells(scene_packing(cs), mesh.n_gp, params, settings, bonds=cs.bonds,
                          bond_spread=cs.bond_spread, seed=cs.seed,
                          rescue_restarts=scene.solver.rescue_restarts,
                          rescue_substeps=scene.solver.rescue_substeps,
                          rescue_tol_stall=scene.solver.rescue_tol_stall, workers=workers)
    sigma0 = material.stress0.mean(axis=0)

    def loading(lam: float):
        lam = float(lam)
        dirichlet = [Dirichlet(bc.set, bc.component, lam * bc.value_mm)
                     for bc in scene.displacements]
        forces = []
        for ld in scene.loads:
            f = 1.0 if ld.follow == "constant" else lam
            if ld.kind == "pressure":
                forces.append(Pressure(ld.set, f * ld.p_MPa))
            elif ld.kind == "traction":
                forces.append(Traction(ld.set, f * np.asarray(ld.t_MPa)))
            else:
                forces.append(StressTraction(ld.set, sigma0))
        return Loads(tuple(dirichlet), tuple(forces))

    names = []
    sides = [s for s in ("top", "bottom", "left", "right") if s in mesh.node_sets]
    for s in [bc.set for bc in scene.displacements] + [ld.set for ld in scene.loads] + sides:
        if s not in names and (s in mesh.node_sets or s in mesh.edge_sets):
            names.append(s)
    return Problem(scene, mesh, quad, material, loading, tuple(names), scene.path.factors)
