"""Contact-stage kernels: trial contact forces, residual (40), stress (34), fabric (42).

All kernels take the batch's flat ndarrays (see :class:`taichi_gem.cell.batch.CellBatch` for
shapes and units) and loop over disks; a disk visits its neighbour entries
``e = q*n + i`` (q < e_cnt[i], n disks: slot-major, so a pass over the disks streams only
the slots in use and neighbouring GPU threads read neighbouring addresses) in order. Contact data live at the *owner* entry
(e_own[e] == 1, the disk i of the contact i -> j); the other disk reads it through
``e_mate``. Every sum is a gather in a fixed order, so a cell's result does not depend
on the other cells of its batch.

Generalized displacement per disk: (u1, u2, r*omega) (mm); generalized force per disk:
(F1, F2, M/r) (N).
"""


import taichi as ti

from taichi_gem.runtime.backend import cell_spread
from taichi_gem.cell.contact_law import OPEN, SLIP, contact_law
from taichi_gem.runtime.launch import kernel

BOND_NONE, BOND_HOLDS, BOND_BROKEN_TENSION, BOND_BROKEN_SHEAR = 0, 1, 2, 3


@ti.func
def trial_branch(e, i, c, s: ti.template(), du: ti.template(), H0: ti.template(),
                 dE: ti.template(), e_j: ti.template(), e_k: ti.template()):
    """Committed and trial branch vectors (l0, l) of entry e of disk i, mm.

    l0 = H0 (s_j - s_i + k) (the periodic cell as one affine map, fractional form);
    l = (I + dE) l0 + du_j - du_i (DESIGN.md section 3).
    """
    j = e_j[e]
    ds = s[j] - s[i] + e_k[e] * 1.0
    l0 = H0[c] @ ds
    l = l0 + dE[c] @ l0 + ti.Vector([du[j][0] - du[i][0], du[j][1] - du[i][1]])
    return l0, l


@ti.func
def contact_entry(e, i, c, r: ti.template(), s: ti.template(), du: ti.template(),
                  H0: ti.template(), dE: ti.template(), kn: ti.template(), kt: ti.template(),
                  mu: ti.template(), e_j: ti.template(), e_k: ti.template(),
                  T0: ti.template(), bond0: ti.template(), cnf: ti.template(),
                  ctf: ti.template(), dref: ti.template(), N: ti.template(), T: ti.template(),
                  status: ti.template(), bond: ti.template(), nvec: ti.template(),
                  dist: ti.template(), lvec: ti.template(), l0vec: ti.template(),
                  bonds: ti.template()):
    """The trial contact of owner entry e of disk i in cell c (body of update_contacts)."""
    j = e_j[e]
    l0, l = trial_branch(e, i, c, s, du, H0, dE, e_j, e_k)
    d = l.norm()
    n = l / d
    t = ti.Vector([-n[1], n[0]])
    delta = r[i] + r[j] - d
    dut = t.dot(l - l0) - (du[i][2] + du[j][2])
    b = 0
    if ti.static(bonds):
        b = 1 if bond0[e] == BOND_HOLDS else 0
    Nc, Tc, st, brk = contact_law(
        delta, dref[e], dut, T0[e], b, cnf[e], ctf[e], kn[c], kt[c], mu[c]
    )
    N[e] = Nc
    T[e] = Tc
    status[e] = st
    if ti.static(bonds):
        bond[e] = bond0[e] if brk == 0 else BOND_HOLDS + brk
    nvec[e] = n
    dist[e] = d
    lvec[e] = l
    l0vec[e] = l0


@kernel
def update_contacts(
    M: ti.i32, d_cell: ti.types.ndarray(), r: ti.types.ndarray(), s: ti.types.ndarray(),
    du: ti.types.ndarray(), H0: ti.types.ndarray(), dE: ti.types.ndarray(),
    kn: ti.types.ndarray(), kt: ti.types.ndarray(), mu: ti.types.ndarray(),
    active: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_k: ti.types.ndarray(),
    e_own: ti.types.ndarray(),
    T0: ti.types.ndarray(), bond0: ti.types.ndarray(),
    cnf: ti.types.ndarray(), ctf: ti.types.ndarray(), dref: ti.types.ndarray(),
    N: ti.types.ndarray(), T: ti.types.ndarray(), status: ti.types.ndarray(),
    bond: ti.types.ndarray(), nvec: ti.types.ndarray(), dist: ti.types.ndarray(),
    lvec: ti.types.ndarray(), l0vec: ti.types.ndarray(), bonds: ti.template(),
    serial: ti.template(),
):
    """Trial contact forces for step strain dE and fluctuations du (return mapping).

    For each owner entry: n = l/|l|, t = (-n2, n1), delta = r_i + r_j - |l|,
    dut = t.(l - l0) - (du_i[2] + du_j[2]), then the contact law of
    :mod:`taichi_gem.cell.contact_law` with the committed T0 and bond state (paper (A.2)-(A.6)).
    Writes N, T, status, trial bond state, n, |l|, l and l0 at the entry. With
    ``bonds`` False the bond logic is compiled out.
    """
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                if e_own[e] != 0:
                    contact_entry(e, i, c, r, s, du, H0, dE, kn, kt, mu, e_j, e_k, T0, bond0,
                                  cnf, ctf, dref, N, T, status, bond, nvec, dist, lvec, l0vec,
                                  bonds)


@ti.func
def contact_force(N, T, n):
    """Force of i on j, f = N n + T t (N), with t = (-n2, n1)."""
    return N * n + T * ti.Vector([-n[1], n[0]])


@ti.func
def disk_out_of_balance(i, e_cnt: ti.template(), e_own: ti.template(), e_mate: ti.template(),
                        N: ti.template(), T: ti.template(), nvec: ti.template()):
    """The out-of-balance generalized force of disk i (body of disk_residual), N."""
    acc = ti.Vector([0.0, 0.0, 0.0])
    for q in range(e_cnt[i]):
        e = q * e_cnt.shape[0] + i
        sgn = -1.0
        if e_own[e] == 0:
            e = e_mate[q * e_cnt.shape[0] + i]
            sgn = 1.0
        f = contact_force(N[e], T[e], nvec[e])
        acc += ti.Vector([sgn * f[0], sgn * f[1], -T[e]])
    return acc


@kernel
def disk_residual(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), e_mate: ti.types.ndarray(),
    N: ti.types.ndarray(), T: ti.types.ndarray(), nvec: ti.types.ndarray(),
    res: ti.types.ndarray(), serial: ti.template(),
):
    """Out-of-balance generalized force of every disk, (40) / (A.12), N.

    The owner i of a contact receives (-f, -T) and the other disk j receives (+f, -T):
    the moment of T t about either centre is -r T, divided by r in the generalized form.
    """
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            res[i] = disk_out_of_balance(i, e_cnt, e_own, e_mate, N, T, nvec)


@kernel
def cell_residual_stats(
    M: ti.i32, d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), status: ti.types.ndarray(),
    N: ti.types.ndarray(), T: ti.types.ndarray(), res: ti.types.ndarray(),
    rmax: ti.types.ndarray(), fscale: ti.types.ndarray(), nonfinite: ti.types.ndarray(),
    rnorm: ti.types.ndarray(), serial: ti.template(),
):
    """Per cell: largest disk residual |(F1, F2, M/r)| (N), its 2-norm over the disks (N)
    and mean |f| over active contacts (N)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            big = 0.0
            sq = 0.0
            fsum = 0.0
            m = 0
            bad = 0
            for i in range(d0[c], d0[c] + nd[c]):
                rn = res[i].norm()
                if ti.math.isnan(rn) or ti.math.isinf(rn):
                    bad = 1
                big = ti.max(big, rn)
                sq += rn * rn
                for q in range(e_cnt[i]):
                    e = q * e_cnt.shape[0] + i
                    if e_own[e] != 0 and status[e] != OPEN:
                        fsum += ti.sqrt(N[e] * N[e] + T[e] * T[e])
                        m += 1
            rmax[c] = big
            rnorm[c] = ti.sqrt(sq)
            fscale[c] = fsum / m if m > 0 else 0.0
            nonfinite[c] = bad


@kernel
def cell_stress_fabric(
    M: ti.i32, d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), status: ti.types.ndarray(),
    N: ti.types.ndarray(), T: ti.types.ndarray(), nvec: ti.types.ndarray(),
    lvec: ti.types.ndarray(), bond: ti.types.ndarray(),
    sigma: ti.types.ndarray(), fabric: ti.types.ndarray(), counts: ti.types.ndarray(),
    serial: ti.template(),
):
    """Homogenized stress (34), fabric (42) and contact counts of each cell.

    sigma[c] = -(1/|Y|) sum_c f (x) l (MPa, tension-positive, not symmetrized), with
    |Y| = det((I + dE) H0) * 1 mm; fabric[c] = (1/M) sum n (x) n over active contacts;
    counts[c] = (active contacts, sliding contacts, broken bonds).
    """
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            F = ti.Matrix.identity(float, 2) + dE[c]
            area = (F @ H0[c]).determinant()
            S = ti.Matrix.zero(float, 2, 2)
            P = ti.Matrix.zero(float, 2, 2)
            m = 0
            nslip = 0
            nbroken = 0
            for i in range(d0[c], d0[c] + nd[c]):
                for q in range(e_cnt[i]):
                    e = q * e_cnt.shape[0] + i
                    if e_own[e] != 0:
                        if bond[e] >= BOND_BROKEN_TENSION:
                            nbroken += 1
                        if status[e] != OPEN:
                            n = nvec[e]
                            f = contact_force(N[e], T[e], n)
                            S -= f.outer_product(lvec[e])
                            P += n.outer_product(n)
                            m += 1
                            if status[e] == SLIP:
                                nslip += 1
            sigma[c] = S / area
            fabric[c] = P / m if m > 0 else ti.Matrix.zero(float, 2, 2)
            counts[c] = ti.Vector([m, nslip, nbroken])
