"""Linear-operator kernels of the incremental stiffness equation (A.23).

Two operators act on a generalized displacement field v (n, 3) (mm: u1, u2, r*omega):

* the *iteration matrix* K_S (symmetric, positive semi-definite): the paper's spring
  stiffness (A.15), normal springs kn on every closed contact and tangential springs kt
  on sticking and bonded ones; sliding contacts keep slip_factor * kt (the elastic
  predictor when slip_factor = 1: dropping it leaves disks whose contacts all slide
  without rotational stiffness, and the Newton step then flies off along those modes). The geometric term of a compressed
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

from taichi_gem.runtime.backend import cell_spread
from taichi_gem.cell.contact_law import BONDED, OPEN, SLIP, STICK
from taichi_gem.cell.kernels.contact import contact_force
from taichi_gem.runtime.launch import kernel


@ti.func
def ks_tangential(st, kt, slip_factor):
    """Tangential spring of the iteration matrix: kt, or slip_factor * kt when sliding."""
    return kt if (st == STICK or st == BONDED) else slip_factor * kt


@kernel
def gather_apply(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), reg: float,
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), e_mate: ti.types.ndarray(),
    qc: ti.types.ndarray(), v: ti.types.ndarray(), y: ti.types.ndarray(), serial: ti.template(),
):
    """Stage 2: y_i = sum of (+-dF_j, dT) over i's entries + reg*kn*v_i."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            acc = reg * kn[c] * v[i]
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                if e_own[e] != 0:
                    acc += qc[e]
                else:
                    g = qc[e_mate[e]]
                    acc += ti.Vector([-g[0], -g[1], g[2]])
            y[i] = acc


@kernel
def jacobian_response(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    dEdir: ti.types.ndarray(), use_dE: ti.i32,
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    l0vec: ti.types.ndarray(), kt_J: ti.types.ndarray(), v: ti.types.ndarray(),
    qc: ti.types.ndarray(), serial: ti.template(),
):
    """Per owner entry the exact response q = (df_j, dT) = J (dl, dW) to
    (dE = dEdir[c] if use_dE, du = v): dl = dE l0 + v_j - v_i, dW = v_i[2] + v_j[2].
    J is the owner-frame block of :func:`operator_coefficients` (call it first)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                if e_own[e] != 0:
                    j = e_j[e]
                    dl = ti.Vector([v[j][0] - v[i][0], v[j][1] - v[i][1]])
                    if use_dE != 0:
                        dl += dEdir[c] @ l0vec[e]
                    qc[e] = kt_J[e] @ ti.Vector([dl[0], dl[1], v[i][2] + v[j][2]])


@kernel
def cell_stress_linear(
    M: ti.i32, d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), dEdir: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), T: ti.types.ndarray(),
    nvec: ti.types.ndarray(), lvec: ti.types.ndarray(), l0vec: ti.types.ndarray(),
    sigma: ti.types.ndarray(), v: ti.types.ndarray(), qc: ti.types.ndarray(),
    dsigma: ti.types.ndarray(), serial: ti.template(),
):
    """Directional derivative of (34) for (dEdir[c], v), given qc = exact response.

    dSigma = -(1/|Y|) sum (df (x) l + f (x) dl) - Sigma tr((I + dE)^-1 dEdir).
    """
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            F = ti.Matrix.identity(float, 2) + dE[c]
            area = (F @ H0[c]).determinant()
            G = dEdir[c]
            S = ti.Matrix.zero(float, 2, 2)
            for i in range(d0[c], d0[c] + nd[c]):
                for q in range(e_cnt[i]):
                    e = q * e_cnt.shape[0] + i
                    if e_own[e] != 0 and status[e] != OPEN:
                        j = e_j[e]
                        n = nvec[e]
                        f = contact_force(N[e], T[e], n)
                        dl = G @ l0vec[e] + ti.Vector([v[j][0] - v[i][0], v[j][1] - v[i][1]])
                        df = ti.Vector([qc[e][0], qc[e][1]])
                        S -= df.outer_product(lvec[e]) + f.outer_product(dl)
            dsigma[c] = S / area - sigma[c] * (F.inverse() @ G).trace()


# ----------------------------------------------------------------------------------
# Per-entry operator coefficients and the fused per-disk matvecs.
#
# Every entry e = q*n + i of disk i (partner j) stores its contact's linear response in i's own
# frame, so that (K v)_i = reg kn v_i + sum_e J_e (v_j[:2] - v_i[:2], v_i[2] + v_j[2]).
# For the owner J_e is the owner-frame block J; for the other disk it is S J S with
# S = diag(-1, -1, 1) (the branch vector reversed). K_S needs only (n_i, kn_e, kt_e):
# J = [[-kn n n^T - kt t t^T, kt t], [-kt t^T, kt]] with n_i pointing from i to j.


@ti.func
def exact_block(st, Nc, Tc, d, n, l, l0, kn, kt, mu, slip_reg):
    """3x3 owner-frame block J with (df_j, dT) = J (dl, dW): the exact linearization
    of the trial step map of one contact,

    dn = t (t.dl)/|l|, dt = -n (t.dl)/|l|, dN = -kn n.dl;
    stick/bonded: dT = -kt (dt.(l - l0) + t.dl - dW); slip: dT = sign(T) mu dN;
    df = dN n + N dn + dT t + T dt.

    A sliding contact gets an extra tangential spring slip_reg * kt: a disk whose
    contacts all slide has no rotational stiffness in the exact Jacobian (its rate
    problem is indeterminate), which makes the Newton matrix singular.
    """
    t = ti.Vector([-n[1], n[0]])
    # built by one constructor (no component stores inside branches: Taichi 1.7.4)
    ddl = ti.Vector([0.0, 0.0])  # d(dT)/d(dl)
    ddw = 0.0  # d(dT)/d(dW)
    live = 1.0 if st != OPEN else 0.0
    if st == SLIP:
        ddl = -(mu if Tc > 0.0 else -mu) * kn * n - slip_reg * kt * t
        ddw = slip_reg * kt
    else:
        ddl = -kt * (1.0 - n.dot(l - l0) / d) * t
        ddw = kt
    Juu = (-kn * n.outer_product(n) + (Nc / d) * t.outer_product(t)
           - (Tc / d) * n.outer_product(t) + t.outer_product(ddl))
    return live * ti.Matrix([[Juu[0, 0], Juu[0, 1], t[0] * ddw],
                             [Juu[1, 0], Juu[1, 1], t[1] * ddw],
                             [ddl[0], ddl[1], ddw]])


@kernel
def operator_coefficients(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), kt: ti.types.ndarray(), mu: ti.types.ndarray(),
    reg: float, shift: ti.types.ndarray(), slip_factor: float, slip_reg: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), e_mate: ti.types.ndarray(),
    status: ti.types.ndarray(), N: ti.types.ndarray(), T: ti.types.ndarray(),
    nvec: ti.types.ndarray(), dist: ti.types.ndarray(), lvec: ti.types.ndarray(),
    l0vec: ti.types.ndarray(),
    ks_n: ti.types.ndarray(), ks_k: ti.types.ndarray(), kt_J: ti.types.ndarray(),
    Minv: ti.types.ndarray(), serial: ti.template(),
):
    """Per entry, in its disk's frame: K_S coefficients, exact block J_e (with the cell's
    slip spring slip_reg[c] * kt on sliding contacts); and the inverse of each disk's 3x3
    diagonal block of K_S + (reg + shift[c]) kn I (block Jacobi)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            B = (reg + shift[c]) * kn[c] * ti.Matrix.identity(float, 3)
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                o = e
                sg = 1.0
                if e_own[e] == 0:
                    o = e_mate[e]
                    sg = -1.0
                st = status[o]
                n = sg * nvec[o]
                t = ti.Vector([-n[1], n[0]])
                kne = kn[c] if st != OPEN else 0.0
                kte = ks_tangential(st, kt[c], slip_factor) if st != OPEN else 0.0
                ks_n[e] = n
                ks_k[e] = ti.Vector([kne, kte])
                J = exact_block(st, N[o], T[o], dist[o], nvec[o], lvec[o], l0vec[o],
                                kn[c], kt[c], mu[c], slip_reg[c])
                if sg < 0.0:
                    S = ti.Matrix([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
                    J = S @ J @ S
                kt_J[e] = J
                Kuu = kne * n.outer_product(n) + kte * t.outer_product(t)
                for a, b in ti.static(ti.ndrange(2, 2)):
                    B[a, b] += Kuu[a, b]
                B[0, 2] += kte * t[0]
                B[1, 2] += kte * t[1]
                B[2, 0] += kte * t[0]
                B[2, 1] += kte * t[1]
                B[2, 2] += kte
            Minv[i] = B.inverse()


@kernel
def apply_ks(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), reg: float, shift: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(),
    ks_n: ti.types.ndarray(), ks_k: ti.types.ndarray(),
    v: ti.types.ndarray(), y: ti.types.ndarray(), serial: ti.template(),
):
    """y = (K_S + (reg + shift[c]) kn I) v, one pass per disk (gather)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            vi = v[i]
            acc = (reg + shift[c]) * kn[c] * vi
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                vj = v[e_j[e]]
                n = ks_n[e]
                k = ks_k[e]
                t = ti.Vector([-n[1], n[0]])
                dl = ti.Vector([vj[0] - vi[0], vj[1] - vi[1]])
                g = t.dot(dl) - (vi[2] + vj[2])
                fn = k[0] * n.dot(dl)
                ft = k[1] * g
                acc += ti.Vector([-fn * n[0] - ft * t[0], -fn * n[1] - ft * t[1], -ft])
            y[i] = acc


@kernel
def apply_kt(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    kn: ti.types.ndarray(), reg: float, shift: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(),
    kt_J: ti.types.ndarray(), v: ti.types.ndarray(), y: ti.types.ndarray(), serial: ti.template(),
):
    """y = (K_T + (reg + shift[c]) kn I) v (exact Jacobian, shifted), one pass per disk."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            vi = v[i]
            acc = (reg + shift[c]) * kn[c] * vi
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                vj = v[e_j[e]]
                acc += kt_J[e] @ ti.Vector([vj[0] - vi[0], vj[1] - vi[1], vi[2] + vj[2]])
            y[i] = acc
