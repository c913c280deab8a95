"""Would a cell-wide coarse correction cut the Krylov iterations? Measured before building.

The cell solver preconditions BiCGSTAB with the per-disk 3x3 block Jacobi. A two-level
preconditioner adds a coarse space: here aggregation, the disks binned by their centres
on an m x m grid over the periodic cell, each aggregate's translations and rotations
piecewise constant (3 m^2 coarse unknowns, the coarse matrix P^T K P, its global
translation pinned). This script takes the exact Jacobians K_T and right-hand sides the
solver actually meets (the Newton directions of a 1e-4 compressive increment, at
``pcg_rtol`` 0.3, and the three tangent solves after it, at 1e-8), assembled with
:func:`taichi_gem.cell.assemble.cell_kt`, and counts right-preconditioned BiCGSTAB iterations
(the solver's own algorithm, in NumPy) for:

* ``jacobi``: block Jacobi alone (what the solver does);
* ``add m``: additive two-level, z = B r + P Ac^-1 P^T r (no extra matvec);
* ``mult m``: multiplicative, z = c + B (r - K c), c = P Ac^-1 P^T r (one extra matvec
  per application, i.e. 4 instead of 2 per iteration).

    python benchmarks/bench_coarse.py [--packing 200|1600]
"""

import argparse

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from taichi_gem.cell import solver as cell_solver
from taichi_gem.cell.tangent import consistent_tangent


def bicgstab_its(K, b, prec, rtol, maxit=2000):
    """Iterations of right-preconditioned BiCGSTAB (krylov.bicgstab's recurrence) until
    |r| <= rtol |b| at a half or a full step."""
    x = np.zeros_like(b)
    r = b.copy()
    rhat = r.copy()
    p = np.zeros_like(b)
    v = np.zeros_like(b)
    rho = alpha = omega = 1.0
    bn = np.linalg.norm(b)
    for it in range(1, maxit + 1):
        rho_new = rhat @ r
        p = r + (rho_new / rho) * (alpha / omega) * (p - omega * v)
        rho = rho_new
        ph = prec(p)
        v = K @ ph
        alpha = rho / (rhat @ v)
        s = r - alpha * v
        x += alpha * ph
        if np.linalg.norm(s) <= rtol * bn:
            return it
        z = prec(s)
        t = K @ z
        omega = (t @ s) / (t @ t)
        x += omega * z
        r = s - omega * t
        if np.linalg.norm(r) <= rtol * bn:
            return it
    return maxit


def block_jacobi(K):
    n = K.shape[0] // 3
    return sp.block_diag([np.linalg.inv(K[3 * i:3 * i + 3, 3 * i:3 * i + 3].toarray())
                          for i in range(n)]).tocsr()


def coarse(K, x, L, m):
    """(P, LU of the pinned coarse matrix) for m x m aggregates of the disk centres x."""
    n = len(x)
    ij = np.floor(((x / L) % 1.0) * m).astype(int) % m
    agg = ij[:, 0] * m + ij[:, 1]
    rows = np.arange(3 * n)
    cols = 3 * np.repeat(agg, 3) + np.tile(np.arange(3), n)
    P = sp.csr_matrix((np.ones(3 * n), (rows, cols)), shape=(3 * n, 3 * m * m))
    Ac = (P.T @ K @ P).toarray()
    cnt = np.bincount(agg, minlength=m * m).astype(float)
    ex = np.zeros(len(Ac))
    ey = np.zeros(len(Ac))
    ex[0::3] = cnt
    ey[1::3] = cnt
    Ac += np.abs(np.diag(Ac)).mean() * (np.outer(ex, ex) + np.outer(ey, ey)) / (cnt @ cnt)
    return P, sla.lu_factor(Ac)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--packing", choices=("200", "1600"), default="200")
    args = ap.parse_args()

    import taichi_gem

    taichi_gem.init(arch="cpu", precision="float64")
    from taichi_gem.packing import generate
    from taichi_gem.cell import solver as so
    from taichi_gem.cell.assemble import cell_kt
    from taichi_gem.cell.batch import CellBatch
    from taichi_gem.packing.disks import read_packing
    from taichi_gem.cell.params import ContactParams, SolverSettings

    path = generate.default_packing_path() if args.packing == "200" else generate.reference_packing_path()
    pk = read_packing(path)
    b = CellBatch([pk], ContactParams(kn=50.0, kt=35.0, phi_deg=25.0), SolverSettings(tol_eq=1e-8))
    assert cell_solver.solve_step(b, np.zeros((2, 2))).all_converged
    b.commit()
    systems = []
    real_bicg, real_pcg = so.bicgstab, so.pcg

    def capture(real, kind):
        def solve(bb, op, rhs, x, mask, rtol, maxit):
            systems.append((kind, cell_kt(bb, 0), bb.host(rhs).astype(np.float64).ravel(), rtol))
            return real(bb, op, rhs, x, mask, rtol, maxit)
        return solve

    so.bicgstab, so.pcg = capture(real_bicg, "bicgstab"), capture(real_pcg, "pcg")
    try:
        assert cell_solver.solve_step(b, np.array([[0.0, 0.0], [0.0, -1e-4]])).all_converged
        consistent_tangent(b)
    finally:
        so.bicgstab, so.pcg = real_bicg, real_pcg
    ms = (2, 3, 4, 6, 8) if args.packing == "200" else (4, 8, 12, 16)
    print(f"# bench_coarse: {pk.n} disks, BiCGSTAB iterations (matvecs: 2 per iteration; "
          "4 for mult)")
    head = ["system", "rtol", "jacobi"] + [f"add {m}" for m in ms] + [f"mult {m}" for m in ms]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * 2 + "---:|" * (len(head) - 2))
    picked = systems[:3] + systems[-3:]  # three Newton directions, the three tangent solves
    for k, (kind, K, f, rtol) in enumerate(picked):
        K = K.tocsr()
        B = block_jacobi(K)
        row = [f"{'Newton' if rtol > 1e-4 else 'tangent'} {k % 3 + 1}", f"{rtol:g}",
               str(bicgstab_its(K, f, lambda r: B @ r, rtol))]
        adds, mults = [], []
        for m in ms:
            P, lu = coarse(K, pk.x, pk.cell, m)

            def cs(r):
                return P @ sla.lu_solve(lu, P.T @ r)

            adds.append(str(bicgstab_its(K, f, lambda r: B @ r + cs(r), rtol)))

            def mult(r):
                c = cs(r)
                return c + B @ (r - K @ c)

            mults.append(str(bicgstab_its(K, f, mult, rtol)))
        print("| " + " | ".join(row + adds + mults) + " |", flush=True)


if __name__ == "__main__":
    main()
