"""Kernels that move state: commit a trial, make bonds (per-cell masked)."""


import taichi as ti

from taichi_gem.runtime.launch import kernel


@kernel
def commit_disks(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(), r: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), s: ti.types.ndarray(),
    theta: ti.types.ndarray(), du: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_own: ti.types.ndarray(), T: ti.types.ndarray(),
    bond: ti.types.ndarray(), T0: ti.types.ndarray(), bond0: ti.types.ndarray(),
    bonds: ti.template(), serial: ti.template(),
):
    """Fold the trial into the committed state: s += H'^-1 du, theta += du[2]/r,
    T0 = T, bond0 = bond; du = 0. (H0 and dE are per-cell and updated on the host.)"""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            Hp = (ti.Matrix.identity(float, 2) + dE[c]) @ H0[c]
            s[i] += Hp.inverse() @ ti.Vector([du[i][0], du[i][1]])
            theta[i] += du[i][2] / r[i]
            du[i] = ti.Vector([0.0, 0.0, 0.0])
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                if e_own[e] != 0:
                    T0[e] = T[e]
                    if ti.static(bonds):
                        bond0[e] = bond[e]


@kernel
def zero_trial(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), du: ti.types.ndarray(),
    serial: ti.template(),
):
    """Discard the trial fluctuations of the masked cells."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            du[i] = ti.Vector([0.0, 0.0, 0.0])


@kernel
def bond_contacts(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(), r: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_own: ti.types.ndarray(),
    dist: ti.types.ndarray(), cn: ti.types.ndarray(), ct: ti.types.ndarray(),
    factor: ti.types.ndarray(), gap_tol: float, zero_at_bonding: ti.i32,
    bond0: ti.types.ndarray(), cnf: ti.types.ndarray(), ctf: ti.types.ndarray(),
    dref: ti.types.ndarray(), serial: ti.template(),
):
    """Bond every touching pair (overlap >= -gap_tol (r_i + r_j)) of the masked cells.

    Strength in force: cn[c] * factor[e] * 2 min(r_i, r_j) * 1 mm (N), likewise ct.
    With zero_at_bonding the bond's zero overlap is the current overlap (stress-free).
    """
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                if e_own[e] != 0:
                    j = e_j[e]
                    delta = r[i] + r[j] - dist[e]
                    if delta >= -gap_tol * (r[i] + r[j]):
                        w = 2.0 * ti.min(r[i], r[j])
                        bond0[e] = 1
                        cnf[e] = cn[c] * factor[e] * w
                        ctf[e] = ct[c] * factor[e] * w
                        dref[e] = delta if zero_at_bonding != 0 else 0.0


@kernel
def copy_1d(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=1), serial: ti.template()):
    """dst = src, element by element (dst a host NumPy array on the CPU: written in place)."""
    ti.loop_config(serialize=serial)
    for i in range(src.shape[0]):
        dst[i] = src[i]


@kernel
def copy_2d(src: ti.types.ndarray(ndim=2), dst: ti.types.ndarray(ndim=2), serial: ti.template()):
    """dst = src for 2-D scalar arrays (see :func:`copy_1d`)."""
    ti.loop_config(serialize=serial)
    for i, j in ti.ndrange(src.shape[0], src.shape[1]):
        dst[i, j] = src[i, j]


@kernel
def load_vec(src: ti.types.ndarray(ndim=2), dst: ti.types.ndarray(ndim=1), n: ti.template(),
             serial: ti.template()):
    """dst[i] = src[i, :n] for a vector ndarray dst from a host (C, n) array."""
    ti.loop_config(serialize=serial)
    for i in range(src.shape[0]):
        for k in ti.static(range(n)):
            dst[i][k] = src[i, k]


@kernel
def load_mat(src: ti.types.ndarray(ndim=3), dst: ti.types.ndarray(ndim=1), n: ti.template(),
             m: ti.template(), serial: ti.template()):
    """dst[i] = src[i] for a matrix ndarray dst from a host (C, n, m) array."""
    ti.loop_config(serialize=serial)
    for i in range(src.shape[0]):
        for a in ti.static(range(n)):
            for b in ti.static(range(m)):
                dst[i][a, b] = src[i, a, b]


@kernel
def fill_1d(dst: ti.types.ndarray(ndim=1), value: ti.f64, serial: ti.template()):
    """dst[:] = value for a 1-D scalar ndarray."""
    ti.loop_config(serialize=serial)
    for i in range(dst.shape[0]):
        dst[i] = value


@kernel
def store_vec(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=2), n: ti.template(),
              serial: ti.template()):
    """dst[i, :n] = src[i]: a vector ndarray into a host (C, n) array."""
    ti.loop_config(serialize=serial)
    for i in range(src.shape[0]):
        for k in ti.static(range(n)):
            dst[i, k] = src[i][k]


@kernel
def store_mat(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=3), n: ti.template(),
              m: ti.template(), serial: ti.template()):
    """dst[i] = src[i]: a matrix ndarray into a host (C, n, m) array."""
    ti.loop_config(serialize=serial)
    for i in range(src.shape[0]):
        for a in ti.static(range(n)):
            for b in ti.static(range(m)):
                dst[i, a, b] = src[i][a, b]
