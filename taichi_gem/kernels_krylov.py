"""Segmented vector kernels for the batched Krylov solvers (one scalar per cell).

Vectors are (n, 3) generalized fields over all disks of the batch; per-cell scalars are
(n_cells,) arrays. Reductions loop over each cell's disk range in order (deterministic,
independent of the other cells); updates are parallel over disks. Cells whose
``active`` flag is 0 are skipped, so finished cells cost nothing.
"""


import taichi as ti


@ti.kernel
def cell_dot(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    a: ti.types.ndarray(), b: ti.types.ndarray(), out: ti.types.ndarray(),
):
    """out[c] = sum over disks of cell c of a_i . b_i."""
    for c in range(d0.shape[0]):
        if active[c] != 0:
            acc = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                acc += a[i].dot(b[i])
            out[c] = acc


@ti.kernel
def lincomb(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    alpha: ti.types.ndarray(), x: ti.types.ndarray(),
    beta: ti.types.ndarray(), y: ti.types.ndarray(), out: ti.types.ndarray(),
):
    """out_i = alpha[c] x_i + beta[c] y_i (out may alias x or y)."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            out[i] = alpha[c] * x[i] + beta[c] * y[i]


@ti.kernel
def precondition(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), Minv: ti.types.ndarray(),
    r: ti.types.ndarray(), z: ti.types.ndarray(),
):
    """z_i = Minv_i r_i (per-disk 3x3 block-Jacobi)."""
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            z[i] = Minv[i] @ r[i]


@ti.kernel
def remove_mean_translation(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    v: ti.types.ndarray(),
):
    """Subtract each cell's mean translation from v: the constraint <u1> = 0 (24)."""
    for c in range(d0.shape[0]):
        if active[c] != 0:
            m = ti.Vector([0.0, 0.0])
            for i in range(d0[c], d0[c] + nd[c]):
                m += ti.Vector([v[i][0], v[i][1]])
            m /= nd[c]
            for i in range(d0[c], d0[c] + nd[c]):
                v[i] -= ti.Vector([m[0], m[1], 0.0])


@ti.kernel
def add_clamped(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), r: ti.types.ndarray(),
    frac: float, dx: ti.types.ndarray(), du: ti.types.ndarray(),
):
    """du_i += dx_i, each disk's translation and r*rotation capped at frac * r_i (mm)."""
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            # no component stores into a local vector inside a branch: Taichi 1.7.4
            # miscompiles that pattern (see docs/cell_solver.md)
            cap = frac * r[i]
            step = dx[i]
            tr = ti.sqrt(step[0] * step[0] + step[1] * step[1])
            st = ti.min(1.0, cap / ti.max(tr, 1e-30))
            sw = ti.min(1.0, cap / ti.max(ti.abs(step[2]), 1e-30))
            du[i] += ti.Vector([st * step[0], st * step[1], sw * step[2]])


@ti.kernel
def bicg_direction(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), beta: ti.types.ndarray(),
    omega: ti.types.ndarray(), r: ti.types.ndarray(), v: ti.types.ndarray(),
    p: ti.types.ndarray(),
):
    """BiCGSTAB search direction p = r + beta (p - omega v)."""
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            p[i] = r[i] + beta[c] * (p[i] - omega[c] * v[i])


@ti.kernel
def bicg_half_step(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    alpha: ti.types.ndarray(), r: ti.types.ndarray(), v: ti.types.ndarray(),
    phat: ti.types.ndarray(), s: ti.types.ndarray(), x: ti.types.ndarray(),
    ss: ti.types.ndarray(),
):
    """s = r - alpha v, x += alpha phat, ss[c] = s.s (one pass per cell)."""
    for c in range(d0.shape[0]):
        if active[c] != 0:
            acc = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                si = r[i] - alpha[c] * v[i]
                s[i] = si
                x[i] += alpha[c] * phat[i]
                acc += si.dot(si)
            ss[c] = acc


@ti.kernel
def two_dots(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    t: ti.types.ndarray(), s: ti.types.ndarray(), tt: ti.types.ndarray(),
    ts: ti.types.ndarray(),
):
    """tt[c] = t.t and ts[c] = t.s in one pass."""
    for c in range(d0.shape[0]):
        if active[c] != 0:
            a = 0.0
            b = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                a += t[i].dot(t[i])
                b += t[i].dot(s[i])
            tt[c] = a
            ts[c] = b


@ti.kernel
def bicg_full_step(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    omega: ti.types.ndarray(), s: ti.types.ndarray(), t: ti.types.ndarray(),
    z: ti.types.ndarray(), rhat: ti.types.ndarray(), x: ti.types.ndarray(),
    r: ti.types.ndarray(), rr: ti.types.ndarray(), rho: ti.types.ndarray(),
):
    """x += omega z, r = s - omega t, rr[c] = r.r, rho[c] = rhat.r (one pass per cell)."""
    for c in range(d0.shape[0]):
        if active[c] != 0:
            a = 0.0
            b = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                x[i] += omega[c] * z[i]
                ri = s[i] - omega[c] * t[i]
                r[i] = ri
                a += ri.dot(ri)
                b += rhat[i].dot(ri)
            rr[c] = a
            rho[c] = b
