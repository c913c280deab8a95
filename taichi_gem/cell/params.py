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
    """Tolerances and limits of the cell equilibrium solve.

    Attributes
    ----------
    tol_eq : float
        Equilibrium (40) holds when every disk's out-of-balance generalized force
        |(F1, F2, M/r)| <= tol_eq * (mean |f| over active contacts of its cell)
        + 100 eps kn L (the rounding noise of forces in a cell of size L, so that a
        stress-free cell converges too).
    tol_stall : float
        A cell whose iteration stalls (even after the relaxation fallback) or runs out of
        iterations is still accepted when its largest disk residual is below tol_stall
        times its mean contact force; it is flagged (error bit ``ERR_LOOSE``, counted by
        the FE2 driver) instead of failing. Near an instability (a disk squeezed out of
        its cage) the last disk can need a large rearrangement to balance exactly, while
        the cell's stress is already that of equilibrium to this relative size. Set it to
        tol_eq to turn the acceptance off.
    pcg_rtol : float
        Relative residual reduction asked of each inner Krylov solve (inexact Newton).
        A loose 0.3 is both faster and more robust than 1e-3 on frictional cells
        (measured: five 5e-4 compression steps on 64 cells, 3.3 s vs 21.8 s, and 1e-3
        failed one step); the outer tolerance tol_eq alone sets the accuracy.
    tangent_rtol : float
        Relative residual of the three condensation solves for the tangent C (default
        1e-6: C to about 2e-7 of its size, measured against a 1e-12 solve on 200-disk
        cells after mixed steps; 1e-8 gives 2e-9 at 1.2x the tangent's time). The solves
        start from the last tangent's solution (``tangent.warm_start``), whose result is
        also the next solve's predictor (docs/decisions/cell-newton-stragglers.md).
        Scene key ``[cells] tangent_rtol``.
    tangent_lu : bool
        A cell whose Krylov condensation solves miss ``tangent_rtol`` (a collapsing cell:
        K_T near-singular or indefinite) is solved again by a sparse LU of its assembled
        K_T (:func:`taichi_gem.cell.tangent.consistent_tangent`), so its tangent stays the consistent one.
        On by default; scene key ``[cells] tangent_lu``.
    max_newton : int
        Outer (projection / residual) iterations per step before a cell is declared
        not converged.
    max_krylov : int
        Krylov iterations per Newton direction (a direction that needs more is abandoned
        and the cell's pseudo-time shift grows); the tangent's condensation solves get 20
        times as many.
    skin : float
        Neighbour-list skin as a fraction of the mean radius.
    max_step_fraction : float
        Largest displacement increment of one disk per outer iteration, as a fraction
        of its radius (a safeguard for disks far from equilibrium).
    reg : float
        Diagonal regularisation of the iteration matrix, relative to kn (handles
        rattlers and free rotations; the residual itself is exact).
    slip_factor : float
        Tangential stiffness of sliding contacts in the paper's symmetric spring matrix
        K_S (the mass of the relaxation fallback, and the PCG/direct-solver checks), as a
        fraction of kt (1 = the elastic predictor of the paper's GEM).
    newton_slip_reg : float
        Tangential spring added to sliding contacts in the Newton matrix, fraction of kt
        (keeps disks whose contacts all slide from making K_T singular).
    tangent_slip_reg : float
        The same, in the three condensation solves of the tangent (small: C stays the
        derivative of the step map to about this relative size on sliding contacts).
    line_search : int
        Halvings tried when a Newton step does not lower a cell's residual.
    ptc_min : float
        Smallest pseudo-time shift sigma of the Newton matrix K_T + sigma kn I (fraction
        of kn): the value a cell starts a solve with and returns to near equilibrium.
    max_relax : int
        Pseudo-dynamic (FIRE) relaxations a stalled cell gets per solve before it is
        reported stalled (0 switches the fallback off). A cell is stalled after 25 outer
        iterations without tenfold progress, or after 6 once it has escaped twice
        (``solver.CYCLE_WINDOW``): it cycles between contact states.
    relax_steps : int
        Largest number of pseudo-time steps of one relaxation.
    floor_relax, floor_relax_steps : int
        Relaxations, and pseudo-time steps per relaxation, a cell gets per solve in a
        sub-step at the floor size (``1 / max_substeps`` of its step: its last chance
        before the step fails), instead of ``max_relax`` and ``relax_steps`` (never fewer
        than those). The solve of a collapsing cell (a buckling chain) is a coin flip
        between converging and stalling, decided by rounding; a few more relaxations turn
        most flips into convergence, and a failed cell costs the whole mesh a bisection
        (docs/cell_solver.md, "Persistence at the sub-step floor").
    relax_mass_floor : float
        Added to every disk's diagonal block of the FIRE mass matrix, as a fraction of kn
        (``cell/relax.py``; the mass is otherwise the block-Jacobi diagonal of K_S). A disk held
        by one contact, or whose contacts all open, has a direction with no stiffness, hence
        no mass, and any out-of-balance force along it sends it off at the step cap each
        pseudo-time step: FIRE's power turned negative every few steps, its time step fell
        to 1e-4, and it settled 2 of 8 200-disk cells shaken by 0.5 % of the radius (0 of
        8 at 2 %). With one contact's worth of mass per disk (1.0) it settles all 16 in
        140-230 steps, and a new contact (stiffness kn) keeps the pseudo-time step 1
        stable (docs/cell_solver.md). 0 gives the old mass.
    max_restarts : int
        Equilibrium restarts of a cell that still stalls (``solver.solve_step``): its
        stalled trial becomes the reference of the rest of the step and it is solved
        again. Off (0) by default: they let a collapsing cell (a near-jammed one) reach
        equilibrium, but in the FE2 examples, where bisection of the macro step handles
        the same stalls, they doubled the run time (biaxial test 116 -> 276 s, bending
        66 -> 171 s). Turn on (e.g. 10) for single-cell paths through a collapse.
    max_substeps : int
        A cell that fails at its whole step strain is solved again from its committed
        state in sub-steps of its own (``solver.solve_step``): half the step first, a
        failed sub-step cut in half down to ``1 / max_substeps`` of the step, with an
        equilibrium (and, for the contact history, a commit) after each sub-step. 1
        switches it off. The breakpoints a cell went through are kept for every re-solve
        until the next commit or revert (the step map stays one function of dE through
        the macro Newton iteration).
    compact_fraction : float
        Sub-step solves of cells that hold at most this fraction of the batch's disks run
        in a compact batch of only those cells (``taichi_gem.cell.compact``; the same bits, as a
        cell's arithmetic does not depend on its batch), so that 3 cells out of 512 do not
        pay 512 cells' kernel loops per Krylov iteration. 0 switches it off.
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
