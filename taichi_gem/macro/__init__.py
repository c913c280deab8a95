"""macro: the plane-strain finite-element host of the two-scale (FE2) analysis.

Q4 elements with 2x2 Gauss points on scipy.sparse; Dirichlet conditions by elimination,
tractions, pressures and body forces; a Newton solver with automatic step bisection. The
stress comes from a :class:`MaterialPoint` (a batch of Gauss points with trial/commit/revert),
so this package never imports Taichi; meshio is imported only inside :func:`read_mesh`.

Units N, mm, MPa; stress and strain tension-positive, Voigt ``[11, 22, 12]`` with engineering
shear; Gauss point ``4*e + g`` is point ``g`` of element ``e``. See ``docs/macro.md``.
"""

from taichi_gem.macro.assembly import assemble_body_force, assemble_internal_force, assemble_stiffness
from taichi_gem.macro.bc import (
    Dirichlet,
    Loads,
    NodalForce,
    Pressure,
    Traction,
    constrained_dofs,
    edge_forces,
    external_force,
)
from taichi_gem.macro.elements import (
    GAUSS_POINTS,
    GAUSS_WEIGHTS,
    Quadrature,
    b_matrices,
    element_dofs,
    gauss_strain,
    quadrature,
    shape_functions,
    shape_gradients,
)
from taichi_gem.macro.material import LinearElastic, MaterialFailure, MaterialPoint, lame_parameters
from taichi_gem.macro.mesh import Mesh, read_mesh, rectangle, signed_areas
from taichi_gem.macro.newton import NewtonSettings, State, StepResult, newton_step
from taichi_gem.macro.solver import LoadControl, PathResult, initial_state, solve_path, solve_step

__all__ = [
    "Mesh",
    "rectangle",
    "read_mesh",
    "signed_areas",
    "GAUSS_POINTS",
    "GAUSS_WEIGHTS",
    "Quadrature",
    "quadrature",
    "b_matrices",
    "element_dofs",
    "gauss_strain",
    "shape_functions",
    "shape_gradients",
    "assemble_stiffness",
    "assemble_internal_force",
    "assemble_body_force",
    "Dirichlet",
    "Traction",
    "Pressure",
    "NodalForce",
    "Loads",
    "constrained_dofs",
    "edge_forces",
    "external_force",
    "MaterialPoint",
    "MaterialFailure",
    "LinearElastic",
    "lame_parameters",
    "State",
    "NewtonSettings",
    "newton_step",
    "LoadControl",
    "StepResult",
    "PathResult",
    "initial_state",
    "solve_step",
    "solve_path",
]
