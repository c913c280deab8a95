"""Linear-operator kernels of the incremental stiffness equation (A.23).

Two operators act on a generalized displacement field v (n, 3) (mm: u1, u2, r*omega):

* the *iteration matrix* K_S (symmetric, positive semi-definite): the paper's spring
  stiffness (A.15), normal springs kn on every closed contact and tangential springs kt
  on sticking and bonded ones (none on sliding ones). The geometric term of a compressed
  contact, -(N/|l|) t t^T, softens and would make K_S indefinite near instability, so it
  is left to the exact Jacobian; the residual is exact, so the converged state is not
  affected (the Newton iteration only converges linearly, at a rate of about
  N/(kn |l|), a few per mille at 0.2 MPa). PCG solves with K_S.
* the *exact Jacobian* K_T = -d(residual)/d(du) of the trial step map, including the
  rotation of n and t, the T0 terms and dT = sign(T) mu dN on sliding contacts; it is not
  symmetric in general. It gives the consistent tangent C.

Both are applied in two stages: per owner entry a linearized contact response
q = (dF_j, dT) (dF_j the change of the force of i on j), then a per-disk gather
(K v)_i = sum over i's entries of (+dF_j, dT) when i owns the contact and (-dF_j, dT)
when it is the other disk.
"""


import taichi as ti

from taichi_gem.contact_law import BONDED, OPEN, SLIP, STICK
from taichi_gem.kernels_contact import contact_force


@ti.func
def ks_response(st, Nc, d, n, kn, kt, dl, dW):
    """Linearized response (dF_j, dT) of one contact under K_S for relative motion dl, dW."""
    t = ti.Vector([-n[1], n[0]])
    dN = -kn * n.dot(dl)
    dT = 0.0 * dN
    if st == STICK or st == BONDED:
        dT = -kt * (t.dot(dl) - dW)
    dF = dN * n + dT * t
    return ti.Vector([dF[0], dF[1], dT])


@ti.kernel
def ks_contact_stage(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), kt: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), nvec: ti.types.ndarray(),
    dist: ti.types.ndarray(), v: ti.types.ndarray(), qc: ti.types.ndarray(),
):
    """Stage 1 of K_S v: per owner entry the response q = (dF_j, dT) (N)."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = i * M + q
                if e_own[e] != 0:
                    out = ti.Vector([0.0, 0.0, 0.0])
                    st = status[e]
                    if st != OPEN:
                        j = e_j[e]
                        dl = ti.Vector([v[j][0] - v[i][0], v[j][1] - v[i][1]])
                        dW = v[i][2] + v[j][2]
                        out = ks_response(st, N[e], dist[e], nvec[e], kn[c], kt[c], dl, dW)
                    qc[e] = out


@ti.kernel
def gather_apply(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), reg: float,
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), e_mate: ti.types.ndarray(),
    qc: ti.types.ndarray(), v: ti.types.ndarray(), y: ti.types.ndarray(),
):
    """Stage 2: y_i = sum of (+-dF_j, dT) over i's entries + reg*kn*v_i."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            acc = reg * kn[c] * v[i]
            for q in range(e_cnt[i]):
                e = i * M + q
                if e_own[e] != 0:
                    acc += qc[e]
                else:
                    g = qc[e_mate[e]]
                    acc += ti.Vector([-g[0], -g[1], g[2]])
            y[i] = acc


@ti.kernel
def block_jacobi(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), kt: ti.types.ndarray(), reg: float,
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), e_mate: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), nvec: ti.types.ndarray(),
    dist: ti.types.ndarray(), Minv: ti.types.ndarray(),
):
    """Inverse of each disk's 3x3 diagonal block of K_S (+ reg*kn*I): the preconditioner."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            B = reg * kn[c] * ti.Matrix.identity(float, 3)
            for q in range(e_cnt[i]):
                e = i * M + q
                side = 1.0  # +1: i owns the contact (is disk a), -1: i is disk b
                if e_own[e] == 0:
                    e = e_mate[e]
                    side = -1.0
                st = status[e]
                if st != OPEN:
                    n = nvec[e]
                    t = ti.Vector([-n[1], n[0]])
                    kte = kt[c] if (st == STICK or st == BONDED) else 0.0
                    Kuu = kn[c] * n.outer_product(n) + kte * t.outer_product(t)
                    for a, b in ti.static(ti.ndrange(2, 2)):
                        B[a, b] += Kuu[a, b]
                    B[0, 2] += side * kte * t[0]
                    B[1, 2] += side * kte * t[1]
                    B[2, 0] += side * kte * t[0]
                    B[2, 1] += side * kte * t[1]
                    B[2, 2] += kte
            Minv[i] = B.inverse()


@ti.func
def exact_response(st, Nc, Tc, d, n, l, l0, kn, kt, mu, dl, dW):
    """Exact linearization (df_j, dT) of the trial step map of one contact.

    dn = t (t.dl)/|l|, dt = -n (t.dl)/|l|, dN = -kn n.dl;
    stick/bonded: dT = -kt (dt.(l - l0) + t.dl - dW); slip: dT = sign(T) mu dN;
    df = dN n + N dn + dT t + T dt.
    """
    t = ti.Vector([-n[1], n[0]])
    tdl = t.dot(dl)
    dn = t * (tdl / d)
    dt = -n * (tdl / d)
    dN = -kn * n.dot(dl)
    dT = 0.0 * dN
    if st == SLIP:
        dT = (mu if Tc > 0.0 else -mu) * dN
    else:
        dT = -kt * (dt.dot(l - l0) + tdl - dW)
    df = dN * n + Nc * dn + dT * t + Tc * dt
    return ti.Vector([df[0], df[1], dT])


@ti.kernel
def exact_contact_stage(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), kt: ti.types.ndarray(), mu: ti.types.ndarray(),
    dEdir: ti.types.ndarray(), use_dE: ti.i32,
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), T: ti.types.ndarray(),
    nvec: ti.types.ndarray(), dist: ti.types.ndarray(), lvec: ti.types.ndarray(),
    l0vec: ti.types.ndarray(), v: ti.types.ndarray(), qc: ti.types.ndarray(),
):
    """Per owner entry the exact response to (dE = dEdir[c] if use_dE, du = v)."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = i * M + q
                if e_own[e] != 0:
                    out = ti.Vector([0.0, 0.0, 0.0])
                    st = status[e]
                    if st != OPEN:
                        j = e_j[e]
                        dl = ti.Vector([v[j][0] - v[i][0], v[j][1] - v[i][1]])
                        if use_dE != 0:
                            dl += dEdir[c] @ l0vec[e]
                        dW = v[i][2] + v[j][2]
                        out = exact_response(st, N[e], T[e], dist[e], nvec[e], lvec[e],
                                             l0vec[e], kn[c], kt[c], mu[c], dl, dW)
                    qc[e] = out


@ti.kernel
def cell_stress_linear(
    M: ti.i32, d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), dEdir: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), T: ti.types.ndarray(),
    nvec: ti.types.ndarray(), lvec: ti.types.ndarray(), l0vec: ti.types.ndarray(),
    sigma: ti.types.ndarray(), v: ti.types.ndarray(), qc: ti.types.ndarray(),
    dsigma: ti.types.ndarray(),
):
    """Directional derivative of (34) for (dEdir[c], v), given qc = exact response.

    dSigma = -(1/|Y|) sum (df (x) l + f (x) dl) - Sigma tr((I + dE)^-1 dEdir).
    """
    for c in range(d0.shape[0]):
        if active[c] != 0:
            F = ti.Matrix.identity(float, 2) + dE[c]
            area = (F @ H0[c]).determinant()
            G = dEdir[c]
            S = ti.Matrix.zero(float, 2, 2)
            for i in range(d0[c], d0[c] + nd[c]):
                for q in range(e_cnt[i]):
                    e = i * M + q
                    if e_own[e] != 0 and status[e] != OPEN:
                        j = e_j[e]
                        n = nvec[e]
                        f = contact_force(N[e], T[e], n)
                        dl = G @ l0vec[e] + ti.Vector([v[j][0] - v[i][0], v[j][1] - v[i][1]])
                        df = ti.Vector([qc[e][0], qc[e][1]])
                        S -= df.outer_product(lvec[e]) + f.outer_product(dl)
            dsigma[c] = S / area - sigma[c] * (F.inverse() @ G).trace()
