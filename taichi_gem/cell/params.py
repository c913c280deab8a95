"""Frozen parameter sets, parsed and validated once (never string-keyed dicts in kernels).

Units: N, mm, MPa; out-of-plane thickness t = 1 mm (DESIGN.md section 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ContactParams:
    """Contact law of DESIGN.md section 3 (paper (A.2)-(A.6)).

    Attributes
    ----------
    kn, kt : float
        Normal and tangential spring stiffness per contact of a 1 mm slab, N/mm.
    phi_deg : float
        Interparticle friction angle, degrees, in [0, 90).
    cn, ct : float
        Bond strengths, MPa. A bond between disks i, j holds at most
        ``cn * 2 min(r_i, r_j) * t`` N in tension and ``ct * 2 min(r_i, r_j) * t`` N
        (plus friction) in shear. Zero means no cohesion.
    """

    kn: float = 50.0
    kt: float = 35.0
    phi_deg: float = 25.0
    cn: float = 0.0
    ct: float = 0.0

    def __post_init__(self):
        for name in ("kn", "kt", "phi_deg", "cn", "ct"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"contact parameter {name} must be a finite number, got {v!r}")
        if self.kn <= 0:
            raise ValueError(f"normal stiffness kn must be > 0 N/mm, got {self.kn}")
        if self.kt < 0:
            raise ValueError(f"tangential stiffness kt must be >= 0 N/mm, got {self.kt}")
        if not 0.0 <= self.phi_deg < 90.0:
            raise ValueError(f"friction angle phi must lie in [0, 90) degrees, got {self.phi_deg}")
        if self.cn < 0 or self.ct < 0:
            raise ValueError(f"bond strengths cn, ct must be >= 0 MPa, got {self.cn}, {self.ct}")

    @property
    def mu(self) -> float:
        """Friction coefficient tan(phi)."""
        return math.tan(math.radians(self.phi_deg))

    @property
    def cohesive(self) -> bool:
        """True when bonds are to be made (either strength above zero)."""
        return self.cn > 0 or self.ct > 0


@dataclass(frozen=True)
class SolverSettings:
    """Tolerances and limits of the cell equilibrium solve (docs/cell_solver.md).

    The defaults are the measured choices of ``docs/decisions/`` (the page named with each).

    Attributes
    ----------
    tol_eq : float
        Equilibrium (40) holds when every disk's out-of-balance generalized force
        |(F1, F2, M/r)| <= tol_eq * (mean |f| over active contacts of its cell)
        + the precision's rounding allowance (``cell.solver.rounding_allowance``:
        100 eps kn L, so that a stress-free cell converges too, or 10 eps kn 2 r_max for a
        loaded float32 cell). In float32 that allowance, not tol_eq, sets the bound below
        about 1e-4 (docs/cell_solver.md, "The float32 equilibrium floor").
    tol_stall : float
        A cell whose iteration stalls (even after the relaxation fallback) or runs out of
        iterations is still accepted when its largest disk residual is below tol_stall
        times its mean contact force, flagged ``ERR_LOOSE`` (counted by the FE2 driver);
        tol_eq turns the acceptance off (cell-loose-acceptance.md).
    pcg_rtol : float
        Relative residual reduction asked of each inner Krylov solve (inexact Newton;
        cell-pseudo-transient-newton.md).
    tangent_rtol : float
        Relative residual of the three condensation solves of the tangent C; the solves
        start from the last tangent's solution (``tangent.warm_start``), which is also the
        next solve's predictor (tangent-rtol.md, cell-newton-stragglers.md). Scene key
        ``[cells] tangent_rtol``.
    tangent_lu : bool
        A cell whose Krylov condensation solves miss ``tangent_rtol`` is solved again by a
        sparse LU of its assembled K_T (:func:`taichi_gem.cell.tangent.consistent_tangent`;
        tangent-lu.md). Scene key ``[cells] tangent_lu``.
    max_newton : int
        Outer (projection / residual) iterations per step before a cell is declared not
        converged.
    max_krylov : int
        Krylov iterations per Newton direction (a direction that needs more is abandoned and
        the cell's pseudo-time shift grows); the condensation solves get
        ``tangent.TANGENT_KRYLOV`` times as many.
    skin : float
        Neighbour-list skin as a fraction of the mean radius.
    max_step_fraction : float
        Largest displacement increment of one disk per outer iteration, as a fraction of
        its radius.
    reg : float
        Diagonal regularisation of the iteration matrix, relative to kn (rattlers, free
        rotations; the residual itself is exact).
    slip_factor : float
        Tangential stiffness of sliding contacts in the symmetric spring matrix K_S (the
        relaxation's mass, the PCG and direct-solver checks), fraction of kt (1: the
        elastic predictor of the paper's GEM).
    newton_slip_reg : float
        Tangential spring added to sliding contacts in the Newton matrix, fraction of kt
        (keeps disks whose contacts all slide from making K_T singular).
    tangent_slip_reg : float
        The same in the condensation solves (C stays the derivative of the step map to
        about this relative size on sliding contacts).
    line_search : int
        Halvings tried when a Newton step does not lower a cell's residual.
    ptc_min : float
        Smallest pseudo-time shift sigma of K_T + sigma kn I (fraction of kn).
    max_relax : int
        FIRE relaxations a stalled cell gets per solve (0: off). A cell is stalled after
        ``solver.STALL_WINDOW`` outer iterations without tenfold progress, or after
        ``solver.CYCLE_WINDOW`` once it has escaped ``solver.CYCLE_ESCAPES`` times.
    relax_steps : int
        Largest number of pseudo-time steps of one relaxation.
    floor_relax, floor_relax_steps : int
        Relaxations, and steps per relaxation, of a cell in a sub-step at the floor size
        (``1 / max_substeps`` of its step), never fewer than ``max_relax`` and
        ``relax_steps`` (cell-substeps.md).
    relax_mass_floor : float
        Added to every disk's diagonal block of the FIRE mass matrix, fraction of kn, so
        that a direction with no stiffness still has mass (fire-mass-floor.md; 0: none).
    max_restarts : int
        Equilibrium restarts of a cell that still stalls (``solver.solve_step``): its
        stalled trial becomes the reference of the rest of the step (0: off;
        equilibrium-restarts.md).
    max_substeps : int
        A cell that fails at its whole step strain is solved again from its committed
        state in sub-steps down to ``1 / max_substeps`` of the step (1: off); the
        breakpoints are kept for every re-solve until the next commit or revert, so the
        step map stays one function of dE (cell-substeps.md).
    compact_fraction : float
        Sub-step solves of cells holding at most this fraction of the batch's disks run in
        a batch of their own (:mod:`taichi_gem.cell.compact`; the same bits; 0: off;
        compact-substeps.md).
    """

    tol_eq: float = 1e-8
    tol_stall: float = 1e-3
    pcg_rtol: float = 0.3
    tangent_rtol: float = 1e-6
    tangent_lu: bool = True
    max_newton: int = 200
    max_krylov: int = 100
    skin: float = 0.2
    max_step_fraction: float = 0.05
    reg: float = 1e-9
    slip_factor: float = 1.0
    newton_slip_reg: float = 1e-4
    tangent_slip_reg: float = 1e-6
    line_search: int = 4
    ptc_min: float = 1e-6
    max_relax: int = 1
    relax_steps: int = 500
    floor_relax: int = 4
    floor_relax_steps: int = 2000
    relax_mass_floor: float = 1.0
    max_restarts: int = 0
    max_substeps: int = 1
    compact_fraction: float = 0.25

    def __post_init__(self):
        for name in ("tol_eq", "tol_stall", "pcg_rtol", "tangent_rtol", "skin", "max_step_fraction", "reg",
                     "slip_factor", "newton_slip_reg", "tangent_slip_reg", "ptc_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"solver setting {name} must be a positive number, got {v!r}")
        v = self.relax_mass_floor
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"solver setting relax_mass_floor must be a number >= 0, got {v!r}")
        for name in ("line_search", "max_relax", "floor_relax", "max_restarts"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ValueError(f"solver setting {name} must be an integer >= 0, got {v!r}")
        for name in ("max_newton", "max_krylov", "relax_steps", "floor_relax_steps", "max_substeps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"solver setting {name} must be a positive integer, got {v!r}")
        f = self.compact_fraction
        if not (isinstance(f, (int, float)) and 0 <= f <= 1):
            raise ValueError(f"solver setting compact_fraction must lie in [0, 1], got {f!r}")
