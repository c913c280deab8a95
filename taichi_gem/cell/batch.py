"""The batch: every disk and contact of every cell in one set of flat Taichi ndarrays.

Layout (n = disks of all cells, C = cells, M = neighbour slots per disk, E = n M):

=================  ==========  =====================================================
array              shape       meaning (units)
=================  ==========  =====================================================
d_cell             (n,) i32    cell of each disk
r                  (n,) f      radius, mm
s                  (n,) vec2   committed fractional centre, x = H0 s (mm)
theta              (n,) f      committed rotation, rad (counter-clockwise)
du                 (n,) vec3   trial fluctuation increment (u1, u2, r*dtheta), mm
d0, nd             (C,) i32    first disk and disk count of each cell
H0                 (C,) mat2   committed cell matrix, columns = cell vectors, mm
dE                 (C,) mat2   trial step strain (symmetric), from the committed state
kn, kt, mu         (C,) f      contact stiffness N/mm, friction coefficient tan(phi)
e_cnt              (n,) i32    neighbour entries of each disk
e_j, e_k           (E,)        partner disk, integer image shift (vec2 i32)
e_own, e_mate      (E,) i32    1 if the entry's disk owns the contact; mate entry
T0, bond0          (E,)        committed tangential force (N) and bond state
cnf, ctf, dref     (E,) f      bond strengths (N) and the bond's zero overlap (mm)
N, T, status,bond  (E,)        trial normal/tangential force (N), status, bond state
=================  ==========  =====================================================

Bond state: 0 none, 1 holds, 2 broken in tension, 3 broken in shear (permanent).
The committed state is (H0, s, theta, T0, bond0); the trial state is (dE, du) and the
contact forces derived from it. ``commit`` folds the trial into the committed arrays;
``revert`` zeroes the trial. Neighbour lists are an index shared by both states.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import taichi as ti
from taichi.lang._ndarray import ScalarNdarray
from taichi.lang.matrix import MatrixNdarray, VectorNdarray
from taichi.lang.util import to_numpy_type

from taichi_gem.cell import contacts
from taichi_gem.cell.kernels import state as kst
from taichi_gem.runtime.backend import runtime_info, serial_launches
from taichi_gem.packing.disks import Packing
from taichi_gem.cell.params import ContactParams, SolverSettings


@dataclass(frozen=True)
class Features:
    """Compile-time feature set of a batch (STYLE rule 3): bond logic only when needed."""

    bonds: bool = False


def _vec(n, dim, dtype):
    return ti.Vector.ndarray(dim, dtype, shape=max(n, 1))


def _mat(n, a, b, dtype):
    return ti.Matrix.ndarray(a, b, dtype, shape=max(n, 1))


def _sca(n, dtype):
    return ti.ndarray(dtype, shape=max(n, 1))


class CellBatch:
    """All cells of a batch (see the module docstring for the layout).

    Parameters
    ----------
    packings : sequence of Packing
        One packing per cell (ragged sizes allowed).
    params : ContactParams or sequence of ContactParams
        Contact law per cell (or one for all).
    settings : SolverSettings
        Tolerances of the equilibrium solve.
    max_neighbours : int
        Initial neighbour slots per disk M; grown automatically on overflow.
    bonds : bool or None
        Compile the bond logic in; default: when any cell's params are cohesive.

    Attributes
    ----------
    serial : bool
        Every kernel of this batch runs its loops serialized (compile-time flag): on the
        CPU backend below ``backend.SERIAL_BELOW_DISKS`` disks, where waking the thread
        pool costs more than the second core gives. The same bits either way.
    """

    def __init__(
        self,
        packings: Sequence[Packing],
        params: ContactParams | Sequence[ContactParams] = ContactParams(),
        settings: SolverSettings = SolverSettings(),
        max_neighbours: int = 12,
        bonds: bool | None = None,
    ):
        rt = runtime_info()
        self.runtime = rt
        self.f = ti.f64 if rt.precision == "float64" else ti.f32
        self.npf = rt.np_float
        packings = list(packings)
        if not packings:
            raise ValueError("a batch needs at least one cell")
        if isinstance(params, ContactParams):
            params = [params] * len(packings)
        params = list(params)
        if len(params) != len(packings):
            raise ValueError(f"{len(packings)} packings but {len(params)} parameter sets")
        self.packings = packings
        self.params = params
        self.settings = settings
        if bonds is None:
            bonds = any(p.cohesive for p in params)
        self.features = Features(bonds=bool(bonds))

        self.C = len(packings)
        sizes = np.array([p.n for p in packings], dtype=np.int32)
        self.nd_np = sizes
        self.d0_np = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
        self.n = int(sizes.sum())
        self.serial = serial_launches(self.n)  # compile-time: loops serialized (small batch)
        self.M = int(max_neighbours)
        self.r_np = np.concatenate([p.r for p in packings]).astype(np.float64)
        self.rmax_np = np.array([p.r.max() for p in packings])
        self.rmean_np = np.array([p.r.mean() for p in packings])
        self.kn_np = np.array([p.kn for p in params], dtype=np.float64)
        # rounding noise of a disk's force: positions carry ~eps * L of error (N)
        eps = float(np.finfo(self.npf).eps)
        self.force_noise = 100.0 * eps * self.kn_np * np.array([p.cell.max() for p in packings])
        self.bin_capacity = 0
        self._alloc_disks_cells()
        self._alloc_entries(self.M)
        self._load(packings, params)
        self.H0_np = np.stack([p.H for p in packings]).astype(np.float64)
        self.dE_np = np.zeros((self.C, 2, 2))
        self.H_build_np = self.H0_np.copy()
        self.err_np = np.zeros(self.C, dtype=np.int64)
        self.rebuilds = 0
        self.resmax_np = np.zeros(self.C)  # last largest disk residual per cell (N)
        self.fscale_np = np.zeros(self.C)  # last mean contact force per cell (N)
        self.rnorm_np = np.zeros(self.C)  # last 2-norm of the disk residuals (N)
        self.merit_np = np.zeros(self.C)  # rnorm / mean contact force (line search)
        self.last_history = []
        self.step_index = 0
        self.cracks: list[np.ndarray] = []
        self._old = None
        self._pre_restart: dict[int, dict] = {}  # cell -> its committed state before restarts
        self._pending_cracks: dict[int, list] = {}  # cell -> cracks of its restarts
        # cell -> the breakpoints (fractions of the step) of the sub-steps it took in this
        # step (solver.solve_step), until commit / revert
        self.cell_path: dict[int, list[float]] = {}
        # du/dE per disk from the last tangent's condensation solves ((n, 3, 3): disk,
        # fluctuation component, Voigt strain component), valid for the cells in sens_ok:
        # the predictor of the next solve (solver.predictor_of)
        self.sens_np: np.ndarray | None = None
        self.sens_ok = np.zeros(self.C, dtype=bool)
        all_cells = np.ones(self.C, dtype=bool)
        contacts.rebuild_neighbours(self, all_cells)
        contacts.update_contacts(self, all_cells)
        contacts.compute_stress(self, all_cells)
        self._check_overlaps()

    # ------------------------------------------------------------------ allocation
    def _alloc_disks_cells(self):
        n, C, f = self.n, self.C, self.f
        self.d_cell = _sca(n, ti.i32)
        self.r = _sca(n, f)
        self.s = _vec(n, 2, f)
        self.theta = _sca(n, f)
        self.du = _vec(n, 3, f)
        self.du_prev = _vec(n, 3, f)
        self.fire_v = _vec(n, 3, f)  # pseudo-velocity of the relaxation fallback
        self.res = _vec(n, 3, f)
        self.Minv = _mat(n, 3, 3, f)
        self.s_eff = _vec(n, 2, f)
        self.s_build = _vec(n, 2, f)
        self.bin_of = _sca(n, ti.i32)
        self.items = _sca(n, ti.i32)
        # Krylov work vectors
        self.work = {k: _vec(n, 3, f) for k in ("x", "r", "z", "p", "q", "rhat", "v", "s", "t")}
        self.d0 = _sca(C, ti.i32)
        self.nd = _sca(C, ti.i32)
        self.H0 = _mat(C, 2, 2, f)
        self.dE = _mat(C, 2, 2, f)
        self.dEdir = _mat(C, 2, 2, f)
        self.kn = _sca(C, f)
        self.kt = _sca(C, f)
        self.mu = _sca(C, f)
        self.skin = _sca(C, f)
        self.nbx = _sca(C, ti.i32)
        self.nby = _sca(C, ti.i32)
        self.b0 = _sca(C, ti.i32)
        self.err = _sca(C, ti.i32)
        self.active = _sca(C, ti.i32)
        self._active_np = None  # the mask last uploaded to self.active (set_active)
        self.rmax = _sca(C, f)
        self.fscale = _sca(C, f)
        self.nonfinite = _sca(C, ti.i32)
        self.rnorm = _sca(C, f)
        self.slip_reg = _sca(C, f)
        self.shift = _sca(C, f)  # pseudo-time diagonal shift of the Newton matrix (x kn)
        self.fire_sums = _vec(C, 3, f)  # FIRE per-cell (v.r, v.v, z.z)
        self.bicg_state = _vec(C, 6, f)  # BiCGSTAB (rho, rho_prev, alpha, omega, |b|, relres)
        self.bicg_conv = _sca(C, ti.i32)
        self.bicg_rtol = _sca(C, f)  # BiCGSTAB relative tolerance per cell (forcing term)
        self.bicg_iters = _sca(C, ti.i32)
        self.fire_coef = _vec(C, 3, f)  # FIRE per-cell (a, b, dt); fire_steps: (dt, alpha, -)
        self._fire_count = None  # fire_steps: (n_pos, steps, cap), see fire_counters
        self.shift.fill(0)
        self.drift = _sca(C, f)
        self.sigma = _mat(C, 2, 2, f)
        self.dsigma = _mat(C, 2, 2, f)
        self.fabric = _mat(C, 2, 2, f)
        self.counts = ti.Vector.ndarray(3, ti.i32, shape=C)
        self.cell_scal = {k: _sca(C, f) for k in ("a", "b", "c", "d")}

    def _alloc_entries(self, M):
        n, f = self.n, self.f
        E = n * M
        self.M = M
        self.e_cnt = _sca(n, ti.i32)
        self.e_j = _sca(E, ti.i32)
        self.e_k = ti.Vector.ndarray(2, ti.i32, shape=E)
        self.e_own = _sca(E, ti.i32)
        self.e_mate = _sca(E, ti.i32)
        self.T0 = _sca(E, f)
        self.bond0 = _sca(E, ti.i32)
        self.cnf = _sca(E, f)
        self.ctf = _sca(E, f)
        self.dref = _sca(E, f)
        self.N = _sca(E, f)
        self.T = _sca(E, f)
        self.status = _sca(E, ti.i32)
        self.bond = _sca(E, ti.i32)
        self.nvec = _vec(E, 2, f)
        self.dist = _sca(E, f)
        self.lvec = _vec(E, 2, f)
        self.l0vec = _vec(E, 2, f)
        self.qc = _vec(E, 3, f)
        self.ks_n = _vec(E, 2, f)
        self.ks_k = _vec(E, 2, f)
        self.kt_J = _mat(E, 3, 3, f)

    def _load(self, packings, params):
        npf = self.npf
        self.d_cell.from_numpy(np.repeat(np.arange(self.C, dtype=np.int32), self.nd_np))
        self.r.from_numpy(self.r_np.astype(npf))
        s = np.concatenate([p.x / p.cell for p in packings]).astype(npf)
        self.s.from_numpy(s)
        self.theta.fill(0)
        self.du.fill(0)
        self.d0.from_numpy(self.d0_np)
        self.nd.from_numpy(self.nd_np)
        self.H0.from_numpy(np.stack([p.H for p in packings]).astype(npf))
        self.dE.fill(0)
        self.kn.from_numpy(np.array([p.kn for p in params], dtype=npf))
        self.kt.from_numpy(np.array([p.kt for p in params], dtype=npf))
        self.mu.from_numpy(np.array([p.mu for p in params], dtype=npf))
        self.skin.from_numpy((self.settings.skin * self.rmean_np).astype(npf))
        self.err.fill(0)
        self.e_cnt.fill(0)
        self.T0.fill(0)
        self.bond0.fill(0)
        self.cnf.fill(0)
        self.ctf.fill(0)
        self.dref.fill(0)

    def _check_overlaps(self, limit: float = 0.1):
        """Refuse packings whose overlaps exceed ``limit`` times the smaller radius."""
        M = self.M
        dist = self.entries(self.dist)
        cnt = self.host(self.e_cnt)
        own = self.entries(self.e_own)
        j = self.entries(self.e_j)
        valid = (np.arange(M)[None, :] < cnt[:, None]) & (own != 0)
        ri = np.broadcast_to(self.r_np[:, None], (self.n, M))
        rj = self.r_np[np.where(valid, j, 0)]
        rel = np.where(valid, (ri + rj - dist) / np.minimum(ri, rj), -np.inf)
        if rel.size and rel.max() > limit:
            i, q = np.unravel_index(np.argmax(rel), rel.shape)
            c = int(np.searchsorted(self.d0_np, i, side="right") - 1)
            raise ValueError(
                f"cell {c}: disks {i - self.d0_np[c]} and {j[i, q] - self.d0_np[c]} overlap by "
                f"{rel[i, q]:.3g} of the smaller radius (more than {limit:g}): not a packing"
            )

    # ------------------------------------------------------------------ state
    def bond_initial_contacts(self, cn=None, ct=None, factors=None, gap_tol=1e-6,
                              zero_at_bonding=False, cells=None):
        """Bond every touching pair of the (masked) cells with strengths cn, ct (MPa).

        ``cn``, ``ct`` default to each cell's ContactParams; ``factors`` is an optional
        (n*M,) multiplier per entry (random strengths). Requires ``features.bonds``.
        """
        if not self.features.bonds:
            raise ValueError("this batch was built without bonds (features.bonds is False)")
        mask = self.mask(cells)
        cn = np.array([p.cn for p in self.params]) if cn is None else np.broadcast_to(cn, self.C)
        ct = np.array([p.ct for p in self.params]) if ct is None else np.broadcast_to(ct, self.C)
        cn_a = ti.ndarray(self.f, shape=self.C)
        ct_a = ti.ndarray(self.f, shape=self.C)
        cn_a.from_numpy(np.asarray(cn, dtype=self.npf))
        ct_a.from_numpy(np.asarray(ct, dtype=self.npf))
        fac = ti.ndarray(self.f, shape=self.n * self.M)
        if factors is None:
            fac.fill(1.0)
        else:
            fac.from_numpy(np.asarray(factors, dtype=self.npf))
        self.set_active(mask)
        kst.bond_contacts(self.M, self.d_cell, self.active, self.r, self.e_cnt, self.e_j,
                          self.e_own, self.dist, cn_a, ct_a, fac, float(gap_tol),
                          int(bool(zero_at_bonding)), self.bond0, self.cnf, self.ctf, self.dref,
                          self.serial)
        contacts.update_contacts(self, mask.astype(bool))
        contacts.compute_stress(self, mask.astype(bool))

    def commit(self, cells=None) -> None:
        """Accept the trial state of the (masked) cells; record broken bonds."""
        mask = self.mask(cells).astype(bool)
        for c in [c for c in self._pre_restart if mask[c]]:
            del self._pre_restart[c]
            self.cracks.extend(self._pending_cracks.pop(c, []))
        self._fold_trial(mask, record=True)
        self._forget_paths(mask)
        self.step_index += 1

    def _forget_paths(self, mask) -> None:
        for c in [c for c in self.cell_path if mask[c]]:
            del self.cell_path[c]

    def _fold_trial(self, mask, record: bool) -> list:
        """Fold the trial of the masked cells into their committed state (the kernel part of
        :meth:`commit`); broken bonds go to the crack log (``record``) or are returned."""

        n_before = len(self.cracks)
        if self.features.bonds:
            self._record_cracks(mask)
        new = self.cracks[n_before:]
        if not record:
            del self.cracks[n_before:]
        self.set_active(mask)
        kst.commit_disks(self.M, self.d_cell, self.active, self.r, self.H0, self.dE, self.s,
                         self.theta, self.du, self.e_cnt, self.e_own, self.T, self.bond,
                         self.T0, self.bond0, self.features.bonds, self.serial)
        Hp = np.einsum("cab,cbd->cad", np.eye(2) + self.dE_np, self.H0_np)
        self.H0_np[mask] = Hp[mask]
        self.dE_np[mask] = 0.0
        self.H0.from_numpy(self.H0_np.astype(self.npf))
        self.dE.from_numpy(self.dE_np.astype(self.npf))
        # the trial arrays now describe the committed state as a zero step (l0 = l)
        contacts.update_contacts(self, mask)
        contacts.compute_stress(self, mask)
        return new

    # ------------------------------------------------------------------ restarts
    _RESTART_DISK = ("s", "theta", "s_build", "e_cnt")
    _RESTART_ENTRY = ("T0", "bond0", "cnf", "ctf", "dref", "e_j", "e_k", "e_own", "e_mate")

    def restart_from_trial(self, mask) -> None:
        """Make the current trial of the masked cells their committed state *for the rest of
        this step* (the equilibrium restart of a stalled cell, ``solver.solve_step``): the
        tangential springs and bond states are then measured from the current arrangement.
        The state committed before is kept per cell, so :meth:`revert` still goes back to it
        and :meth:`commit` records the cracks of the whole step."""
        mask = np.asarray(mask, dtype=bool)
        self.sens_ok &= ~mask  # a new reference: the sensitivity is not its own
        for c in np.flatnonzero(mask):
            c = int(c)
            if c not in self._pre_restart:
                self._pre_restart[c] = self._cell_state(c)
        new = self._fold_trial(mask, record=False)
        for rows in new:
            for c in np.unique(rows[:, 1]).astype(int):
                self._pending_cracks.setdefault(int(c), []).append(rows[rows[:, 1] == c])

    def _cell_state(self, c) -> dict:
        sl = self.cell_slice(c)
        n, M = self.n, self.M
        out = {"M": M, "H0": self.H0_np[c].copy(), "H_build": self.H_build_np[c].copy()}
        for k in self._RESTART_DISK:
            out[k] = self.host(getattr(self, k))[sl].copy()
        for k in self._RESTART_ENTRY:
            a = self.host(getattr(self, k))
            out[k] = a.reshape((M, n) + a.shape[1:])[:, sl].copy()
        return out

    def _restore_cells(self, mask) -> None:
        """Put back the state committed before the restarts of the masked cells."""
        n, M = self.n, self.M
        cells = [c for c in list(self._pre_restart) if mask[c]]
        if not cells:
            return
        arrays = {k: self.host(getattr(self, k)) for k in self._RESTART_DISK + self._RESTART_ENTRY}
        for c in cells:
            old = self._pre_restart.pop(c)
            self._pending_cracks.pop(c, None)
            sl = self.cell_slice(c)
            for k in self._RESTART_DISK:
                arrays[k][sl] = old[k]
            for k in self._RESTART_ENTRY:  # slot-major e = q n + i: slots q < M keep places
                a = arrays[k].reshape((M, n) + arrays[k].shape[1:])
                a[:, sl] = 0
                a[: old["M"], sl] = old[k]
            self.H0_np[c] = old["H0"]
            self.H_build_np[c] = old["H_build"]
        for k, a in arrays.items():
            getattr(self, k).from_numpy(a)
        self.H0.from_numpy(self.H0_np.astype(self.npf))

    def revert(self, cells=None) -> None:
        """Discard the trial state of the (masked) cells (back to the last commit)."""
        mask = self.mask(cells).astype(bool)
        self._restore_cells(mask)
        self._forget_paths(mask)
        self.set_active(mask)
        kst.zero_trial(self.d_cell, self.active, self.du, self.serial)
        self.dE_np[mask] = 0.0
        self.dE.from_numpy(self.dE_np.astype(self.npf))
        self.err_np[mask] = 0
        contacts.update_contacts(self, mask)
        contacts.compute_stress(self, mask)

    def _record_cracks(self, mask):
        """Append (step, cell, i, j, mode, x, y) rows for bonds broken in this trial."""
        M = self.M
        b0 = self.entries(self.bond0)
        b1 = self.entries(self.bond)
        cnt = self.host(self.e_cnt)
        own = self.entries(self.e_own)
        valid = (np.arange(M)[None, :] < cnt[:, None]) & (own != 0)
        valid &= np.repeat(mask, self.nd_np)[:, None]
        new = valid & (b0 == 1) & (b1 >= 2)
        if not new.any():
            return
        i, q = np.nonzero(new)
        j = self.entries(self.e_j)[i, q]
        cell = np.searchsorted(self.d0_np, i, side="right") - 1
        x = self.positions()
        l = self.entries(self.lvec)[i, q]
        r = self.r_np
        pt = x[i] + l * (r[i] / (r[i] + r[j]))[:, None]
        rows = np.column_stack([np.full(len(i), self.step_index + 1), cell, i - self.d0_np[cell],
                                j - self.d0_np[cell], b1[i, q] - 1, pt])
        self.cracks.append(rows)

    # ------------------------------------------------------------------ checkpoints
    _STATE_ARRAYS = ("s", "theta", "du", "T0", "bond0", "cnf", "ctf", "dref", "e_cnt", "e_j",
                     "e_k", "e_own", "e_mate", "s_build")

    def state_dict(self) -> dict:
        """The full committed state (and the trial warm start) as numpy arrays.

        Contains every disk's position and rotation, every contact's history (tangential
        force, bond state and strengths), the neighbour lists, the cell matrices and the
        crack log; ``load_state`` restores it bitwise, so a resumed run continues exactly.
        Take it after ``commit`` (the trial step strain is not saved).
        """
        out = {k: self.host(getattr(self, k)) for k in self._STATE_ARRAYS}
        out.update(M=np.array(self.M), H0=self.H0_np.copy(), H_build=self.H_build_np.copy(),
                   step_index=np.array(self.step_index), rebuilds=np.array(self.rebuilds),
                   n=np.array(self.n), C=np.array(self.C),
                   cracks=(np.concatenate(self.cracks) if self.cracks else np.zeros((0, 7))))
        if self.sens_np is not None and self.sens_ok.any():  # the next solve's predictor
            out.update(sens=self.sens_np.copy(), sens_ok=self.sens_ok.copy())
        return out

    def load_state(self, state: dict) -> None:
        """Restore a :meth:`state_dict` taken from a batch built from the same packings."""
        if int(state["n"]) != self.n or int(state["C"]) != self.C:
            raise ValueError(f"checkpoint holds {int(state['C'])} cells / {int(state['n'])} disks, "
                             f"this batch {self.C} / {self.n}")
        if int(state["M"]) != self.M:
            self._alloc_entries(int(state["M"]))
            self._old = None
        for k in self._STATE_ARRAYS:
            getattr(self, k).from_numpy(np.asarray(state[k]))
        self.H0_np = np.asarray(state["H0"], dtype=np.float64).copy()
        self.H_build_np = np.asarray(state["H_build"], dtype=np.float64).copy()
        self.dE_np[:] = 0.0
        self.H0.from_numpy(self.H0_np.astype(self.npf))
        self.dE.from_numpy(self.dE_np.astype(self.npf))
        self.step_index = int(state["step_index"])
        self._pre_restart.clear()
        self._pending_cracks.clear()
        self.cell_path.clear()
        self.rebuilds = int(state["rebuilds"])
        cr = np.asarray(state["cracks"])
        self.cracks = [cr] if len(cr) else []
        self.err_np[:] = 0
        if "sens" in state:
            self.sens_np = np.asarray(state["sens"], dtype=np.float64).copy()
            self.sens_ok = np.asarray(state["sens_ok"], dtype=bool).copy()
        else:
            self.sens_np, self.sens_ok = None, np.zeros(self.C, dtype=bool)
        all_cells = np.ones(self.C, dtype=bool)
        contacts.update_contacts(self, all_cells)
        contacts.compute_stress(self, all_cells)

    # ------------------------------------------------------------------ results
    def stress(self) -> np.ndarray:
        """(C, 2, 2) homogenized stress (34) of the trial state, MPa, tension-positive."""
        return self.host(self.sigma).astype(np.float64)

    def stress_voigt(self) -> np.ndarray:
        """(C, 3) Voigt stress [S11, S22, S12] (symmetric part), MPa."""

        return contacts.tensor_to_voigt_stress(self.stress())

    def fabric_tensor(self) -> np.ndarray:
        """(C, 2, 2) fabric tensor P (42) of the trial contacts."""
        return self.host(self.fabric).astype(np.float64)

    def _serial_for(self, arr) -> bool:
        """Whether a transfer kernel on ``arr`` runs serialized: in a serial batch, and for
        the per-cell arrays (at most C rows) of any batch, where waking the thread pool
        costs more than the copy."""
        return self.serial or arr.shape[0] <= self.C

    def host(self, arr) -> np.ndarray:
        """A copy of the Taichi array ``arr`` as a NumPy array (``arr.to_numpy()``).

        On the CPU backend a scalar array of 1 or 2 dimensions and a vector or matrix
        array of one index are copied by a kernel that writes straight into a new NumPy
        array (serialized for the per-cell arrays, :meth:`_serial_for`): ``to_numpy``
        allocates through Taichi and launches a parallel copy, ~160 us for a small array
        against ~35 us (docs/cell_solver.md, "Serial launches of small batches"), and
        milliseconds when the cores are busy. Same values.
        """
        if self.runtime.on_cpu:
            dt = to_numpy_type(arr.dtype)
            ser = self._serial_for(arr)
            if isinstance(arr, ScalarNdarray) and len(arr.shape) in (1, 2):
                out = np.empty(arr.shape, dtype=dt)
                (kst.copy_1d if len(arr.shape) == 1 else kst.copy_2d)(arr, out, ser)
                return out
            if isinstance(arr, VectorNdarray) and len(arr.shape) == 1:
                out = np.empty(arr.shape + (arr.n,), dtype=dt)
                kst.store_vec(arr, out, arr.n, ser)
                return out
            if isinstance(arr, MatrixNdarray) and len(arr.shape) == 1:
                out = np.empty(arr.shape + (arr.n, arr.m), dtype=dt)
                kst.store_mat(arr, out, arr.n, arr.m, ser)
                return out
        return arr.to_numpy()

    def fire_counters(self):
        """The (C,) int vector array (n_pos, steps, cap) of ``kernels_relax.fire_steps``,
        allocated on first use: only relaxing batches need it, and allocated with the
        others it measured 5-20 % slower 512-cell solves in four alternating pairs, equal
        when allocated late (2026-12-18; a memory-layout effect on kernels that do not
        touch it, not understood)."""
        if self._fire_count is None:
            self._fire_count = ti.Vector.ndarray(3, ti.i32, shape=self.C)
        return self._fire_count

    def upload(self, arr, values) -> None:
        """``arr.from_numpy(values)``, on the CPU backend by a copy kernel (serialized for
        the per-cell arrays) for 1-D and 2-D scalar arrays and for vector and matrix arrays
        of one index: ``from_numpy`` launches a parallel copy through Taichi's Python
        path, which waits for the thread pool (up to milliseconds for a few bytes when the
        cores are busy). Same values."""
        v = np.ascontiguousarray(values, dtype=to_numpy_type(arr.dtype))
        if self.runtime.on_cpu:
            ser = self._serial_for(arr)
            if isinstance(arr, ScalarNdarray) and v.ndim in (1, 2) and v.shape == arr.shape:
                (kst.copy_1d if v.ndim == 1 else kst.copy_2d)(v, arr, ser)
                return
            if isinstance(arr, VectorNdarray) and v.shape == arr.shape + (arr.n,):
                kst.load_vec(v, arr, arr.n, ser)
                return
            if isinstance(arr, MatrixNdarray) and v.shape == arr.shape + (arr.n, arr.m):
                kst.load_mat(v, arr, arr.n, arr.m, ser)
                return
        arr.from_numpy(v)

    def fill(self, arr, value) -> None:
        """``arr.fill(value)``, by a copy kernel on the CPU backend for a 1-D float array
        (as :meth:`upload`)."""
        if (self.runtime.on_cpu and isinstance(arr, ScalarNdarray) and len(arr.shape) == 1
                and arr.dtype in (ti.f32, ti.f64)):
            kst.fill_1d(arr, float(value), self._serial_for(arr))
        else:
            arr.fill(value)

    def copy(self, src, dst) -> None:
        """``dst.copy_from(src)`` (same shape and type), by a copy kernel on the CPU
        backend for 1-D arrays."""
        if self.runtime.on_cpu and len(src.shape) == 1:
            kst.copy_1d(src, dst, self._serial_for(src))
        else:
            dst.copy_from(src)

    def contact_counts(self) -> np.ndarray:
        """(C, 3) int: active contacts, sliding contacts, broken bonds."""
        return self.host(self.counts)

    def positions(self) -> np.ndarray:
        """(n, 2) trial disk centres x = H' s + du (mm), all cells."""
        Hp = np.einsum("cab,cbd->cad", np.eye(2) + self.dE_np, self.H0_np)
        cell = np.repeat(np.arange(self.C), self.nd_np)
        s = self.host(self.s).astype(np.float64)
        du = self.host(self.du).astype(np.float64)
        return np.einsum("nab,nb->na", Hp[cell], s) + du[:, :2]

    def contacts(self, c: int) -> dict:
        """Active contacts of cell c as numpy arrays (local disk indices i, j, N, T, n, l,
        status, bond state); for tests, plots and output."""
        M = self.M
        sl = self.cell_slice(c)
        cnt = self.host(self.e_cnt)[sl]
        own = self.entries(self.e_own)[sl]
        status = self.entries(self.status)[sl]
        valid = (np.arange(M)[None, :] < cnt[:, None]) & (own != 0)
        act = valid & (status != 0)
        ii, qq = np.nonzero(act)

        def get(a):
            return self.entries(a)[sl][ii, qq]

        return {
            "i": ii, "j": get(self.e_j) - sl.start, "k": get(self.e_k),
            "N": get(self.N).astype(np.float64), "T": get(self.T).astype(np.float64),
            "n": get(self.nvec).astype(np.float64), "l": get(self.lvec).astype(np.float64),
            "status": get(self.status), "bond": get(self.bond),
        }

    # ------------------------------------------------------------------ helpers
    def entries(self, arr) -> np.ndarray:
        """An entry array as numpy (n, M, ...): row i holds disk i's slots (slot-major
        storage e = q*n + i underneath)."""
        a = self.host(arr)
        return a.reshape((self.M, self.n) + a.shape[1:]).swapaxes(0, 1)

    def mask(self, cells=None) -> np.ndarray:
        """(C,) int32 mask from None (all), a boolean array or a list of cell indices."""
        if cells is None:
            return np.ones(self.C, dtype=np.int32)
        cells = np.asarray(cells)
        if cells.dtype == bool:
            if cells.shape != (self.C,):
                raise ValueError(f"cell mask must have shape ({self.C},), got {cells.shape}")
            return cells.astype(np.int32)
        m = np.zeros(self.C, dtype=np.int32)
        m[cells] = 1
        return m

    def set_active(self, mask):
        """Upload the (C,) cell mask that the kernels act on; skipped when it equals the
        mask uploaded last (an upload costs about a kernel launch, and the solver sets
        the mask several times per iteration). A kernel that writes ``active`` itself
        (BiCGSTAB clears the flags of converged cells) must be followed by
        :meth:`forget_active`."""
        m = np.asarray(mask, dtype=np.int32)
        if self._active_np is not None and np.array_equal(m, self._active_np):
            return
        self.upload(self.active, m)
        self._active_np = m.copy()

    def forget_active(self) -> None:
        """The device mask may no longer be the last upload (a kernel wrote it)."""
        self._active_np = None

    def cell_slice(self, c) -> slice:
        """Disk index range of cell c."""
        return slice(int(self.d0_np[c]), int(self.d0_np[c] + self.nd_np[c]))
