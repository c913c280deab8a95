"""Segmented vector kernels for the batched Krylov solvers (one scalar per cell).

Vectors are (n, 3) generalized fields over all disks of the batch; per-cell scalars are
(n_cells,) arrays. Reductions loop over each cell's disk range in order (deterministic,
independent of the other cells); updates are parallel over disks. Cells whose
``active`` flag is 0 are skipped, so finished cells cost nothing.
"""


import taichi as ti

from taichi_gem.runtime.backend import cell_spread
from taichi_gem.runtime.launch import kernel


@kernel
def cell_dot(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    a: ti.types.ndarray(), b: ti.types.ndarray(), out: ti.types.ndarray(), serial: ti.template(),
):
    """out[c] = sum over disks of cell c of a_i . b_i."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            acc = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                acc += a[i].dot(b[i])
            out[c] = acc


@kernel
def lincomb(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    alpha: ti.types.ndarray(), x: ti.types.ndarray(),
    beta: ti.types.ndarray(), y: ti.types.ndarray(), out: ti.types.ndarray(), serial: ti.template(),
):
    """out_i = alpha[c] x_i + beta[c] y_i (out may alias x or y)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            out[i] = alpha[c] * x[i] + beta[c] * y[i]


@kernel
def precondition(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), Minv: ti.types.ndarray(),
    r: ti.types.ndarray(), z: ti.types.ndarray(), serial: ti.template(),
):
    """z_i = Minv_i r_i (per-disk 3x3 block-Jacobi)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            z[i] = Minv[i] @ r[i]


@ti.func
def subtract_mean_translation(c, d0: ti.template(), nd: ti.template(), v: ti.template()):
    """Subtract cell c's mean translation from v (body of remove_mean_translation)."""
    m = ti.Vector([0.0, 0.0])
    for i in range(d0[c], d0[c] + nd[c]):
        m += ti.Vector([v[i][0], v[i][1]])
    m /= nd[c]
    for i in range(d0[c], d0[c] + nd[c]):
        v[i] -= ti.Vector([m[0], m[1], 0.0])


@kernel
def remove_mean_translation(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    v: ti.types.ndarray(), serial: ti.template(),
):
    """Subtract each cell's mean translation from v: the constraint <u1> = 0 (24)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            subtract_mean_translation(c, d0, nd, v)


@ti.func
def clamped(step, cap):
    """step (u1, u2, r dtheta) with its translation and its r * rotation each capped at
    cap (mm). Built by one constructor: Taichi 1.7.4 miscompiles component stores into
    local vectors inside branches (see docs/cell_solver.md)."""
    tr = ti.sqrt(step[0] * step[0] + step[1] * step[1])
    st = ti.min(1.0, cap / ti.max(tr, 1e-30))
    sw = ti.min(1.0, cap / ti.max(ti.abs(step[2]), 1e-30))
    return ti.Vector([st * step[0], st * step[1], sw * step[2]])


@kernel
def add_clamped(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), r: ti.types.ndarray(),
    frac: float, dx: ti.types.ndarray(), du: ti.types.ndarray(), serial: ti.template(),
):
    """du_i += dx_i, each disk's translation and r*rotation capped at frac * r_i (mm)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            du[i] += clamped(dx[i], frac * r[i])


# ----------------------------------------------------------------------------------
# BiCGSTAB with its per-cell scalars on the device: st[c] = (rho, rho_prev, alpha, omega,
# |b|, relres). A cell that converges (relres <= rtol) or breaks down clears its own
# active flag, so the host only polls the flags: no per-iteration transfer of scalars. (Locals are rebuilt by constructors, never component-stored in branches.)


@ti.func
def _div(a, b):
    return a / b if b != 0.0 else 0.0


@ti.func
def _bicg_start(c, d0: ti.template(), nd: ti.template(), b: ti.template(), x: ti.template(),
                r: ti.template(), rhat: ti.template(), p: ti.template(), v: ti.template()):
    """Cell c: x = 0, r = rhat = b, p = v = 0; returns |b|^2 (summed in disk order)."""
    bb = 0.0
    for i in range(d0[c], d0[c] + nd[c]):
        bi = b[i]
        x[i] = ti.Vector([0.0, 0.0, 0.0])
        r[i] = bi
        rhat[i] = bi
        p[i] = ti.Vector([0.0, 0.0, 0.0])
        v[i] = ti.Vector([0.0, 0.0, 0.0])
        bb += bi.dot(bi)
    return bb


@kernel
def bicg_init(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    b: ti.types.ndarray(), x: ti.types.ndarray(), r: ti.types.ndarray(),
    rhat: ti.types.ndarray(), p: ti.types.ndarray(), v: ti.types.ndarray(),
    st: ti.types.ndarray(), conv: ti.types.ndarray(), iters: ti.types.ndarray(),
    serial: ti.template(),
):
    """x = 0, r = rhat = b, p = v = 0; st = (|b|^2, 1, 1, 1, |b|, 0); a zero b converges."""
    ti.loop_config(serialize=serial)
    for c in range(d0.shape[0]):
        if active[c] != 0:
            bb = _bicg_start(c, d0, nd, b, x, r, rhat, p, v)
            st[c] = ti.Vector([bb, 1.0, 1.0, 1.0, ti.sqrt(bb), 0.0])
            iters[c] = 0
            conv[c] = 0
            if bb == 0.0:
                conv[c] = 1
                active[c] = 0


# ----------------------------------------------------------------------------------
# One BiCGSTAB iteration with the exact Jacobian in two launches: each kernel's top-level
# loops run one after the other (Taichi offloads them in order), so the preconditioner,
# the matvec and the per-cell update share a launch.


@ti.func
def _kt_row(i, c, kn: ti.template(), reg, shift: ti.template(), e_cnt: ti.template(),
            e_j: ti.template(), kt_J: ti.template(), v: ti.template()):
    """Row i of (K_T + (reg + shift[c]) kn I) v: the body of kernels_stiffness.apply_kt."""
    vi = v[i]
    acc = (reg + shift[c]) * kn[c] * vi
    for q in range(e_cnt[i]):
        e = q * e_cnt.shape[0] + i
        vj = v[e_j[e]]
        acc += kt_J[e] @ ti.Vector([vj[0] - vi[0], vj[1] - vi[1], vi[2] + vj[2]])
    return acc


@kernel
def bicg_kt_first(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), d_cell: ti.types.ndarray(),
    active: ti.types.ndarray(), rtol: ti.types.ndarray(), st: ti.types.ndarray(),
    Minv: ti.types.ndarray(), kn: ti.types.ndarray(), reg: float, shift: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), kt_J: ti.types.ndarray(),
    r: ti.types.ndarray(), rhat: ti.types.ndarray(), p: ti.types.ndarray(),
    phat: ti.types.ndarray(), v: ti.types.ndarray(), s: ti.types.ndarray(),
    x: ti.types.ndarray(), conv: ti.types.ndarray(), iters: ti.types.ndarray(),
    serial: ti.template(),
):
    """p = r + beta (p - omega v), beta = (rho / rho_prev)(alpha / omega); phat = Minv p;
    v = K_T phat; alpha = rho / (rhat . v); s = r - alpha v; x += alpha phat; a cell whose
    |s| <= rtol |b| converges here (or breaks down when rhat . v = 0)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            k = st[c]
            beta = _div(k[0], k[1]) * _div(k[2], k[3])
            pi = r[i] + beta * (p[i] - k[3] * v[i])
            p[i] = pi
            phat[i] = Minv[i] @ pi
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            v[i] = _kt_row(i, c, kn, reg, shift, e_cnt, e_j, kt_J, phat)
    ti.loop_config(serialize=serial)
    for c in range(d0.shape[0]):
        if active[c] != 0:
            k = st[c]
            rv = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                rv += rhat[i].dot(v[i])
            alpha = _div(k[0], rv)
            ss = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                si = r[i] - alpha * v[i]
                s[i] = si
                x[i] += alpha * phat[i]
                ss += si.dot(si)
            relres = ti.sqrt(ss) / k[4]
            st[c] = ti.Vector([k[0], k[1], alpha, k[3], k[4], relres])
            iters[c] += 1
            if relres <= rtol[c]:
                conv[c] = 1
                active[c] = 0
            elif rv == 0.0:
                active[c] = 0  # breakdown


@kernel
def bicg_kt_second(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), d_cell: ti.types.ndarray(),
    active: ti.types.ndarray(), rtol: ti.types.ndarray(), st: ti.types.ndarray(),
    Minv: ti.types.ndarray(), kn: ti.types.ndarray(), reg: float, shift: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), kt_J: ti.types.ndarray(),
    s: ti.types.ndarray(), z: ti.types.ndarray(), t: ti.types.ndarray(),
    rhat: ti.types.ndarray(), x: ti.types.ndarray(), r: ti.types.ndarray(),
    conv: ti.types.ndarray(), serial: ti.template(),
):
    """z = Minv s; t = K_T z; omega = (t . s)/(t . t); x += omega z; r = s - omega t;
    rho_new = rhat . r; converged when |r| <= rtol |b|, broken down when rho or omega is 0."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            z[i] = Minv[i] @ s[i]
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            t[i] = _kt_row(i, c, kn, reg, shift, e_cnt, e_j, kt_J, z)
    ti.loop_config(serialize=serial)
    for c in range(d0.shape[0]):
        if active[c] != 0:
            k = st[c]
            tt = 0.0
            ts = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                tt += t[i].dot(t[i])
                ts += t[i].dot(s[i])
            omega = _div(ts, tt)
            rr = 0.0
            rho = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                x[i] += omega * z[i]
                ri = s[i] - omega * t[i]
                r[i] = ri
                rr += ri.dot(ri)
                rho += rhat[i].dot(ri)
            relres = ti.sqrt(rr) / k[4]
            st[c] = ti.Vector([rho, k[0], k[2], omega, k[4], relres])
            if relres <= rtol[c]:
                conv[c] = 1
                active[c] = 0
            elif rho == 0.0 or omega == 0.0:
                active[c] = 0  # breakdown


# ----------------------------------------------------------------------------------
# The whole BiCGSTAB solve of a cell in one pass of one thread: the same arithmetic as
# bicg_init + bicg_kt_first + bicg_kt_second, in the same order, but a cell's iterations
# run back to back, so its Jacobian blocks and vectors (~150 kB for 200 disks) stay in
# the core's cache for all of them, instead of every iteration streaming the whole
# batch's (~50 MB at 512 cells) from memory twice. No host polls. CPU only: on a GPU one
# thread per cell would leave the device idle (krylov.bicgstab picks the form).


@kernel
def bicg_kt_cells(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    rtol: ti.types.ndarray(), maxit: int, st: ti.types.ndarray(),
    Minv: ti.types.ndarray(), kn: ti.types.ndarray(), reg: float, shift: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), kt_J: ti.types.ndarray(),
    b: ti.types.ndarray(), x: ti.types.ndarray(), r: ti.types.ndarray(),
    rhat: ti.types.ndarray(), p: ti.types.ndarray(), phat: ti.types.ndarray(),
    v: ti.types.ndarray(), s: ti.types.ndarray(), z: ti.types.ndarray(), t: ti.types.ndarray(),
    conv: ti.types.ndarray(), iters: ti.types.ndarray(), serial: ti.template(),
):
    """Per active cell: x = 0, then right-preconditioned BiCGSTAB on (K_T + (reg + shift)
    kn I) x = b until |r| <= rtol |b| (conv = 1), a breakdown (rhat . v, rho or omega
    zero) or ``maxit`` iterations; st[c] = (rho, rho_prev, alpha, omega, |b|, relres),
    iters[c] the iterations; the cell's active flag is cleared. Cells spread over
    CELL_SPREAD loop slots each when parallel (see there)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            lo, hi = d0[c], d0[c] + nd[c]
            bb = _bicg_start(c, d0, nd, b, x, r, rhat, p, v)
            rho, rho_prev, alpha, omega, bn, relres = bb, 1.0, 1.0, 1.0, ti.sqrt(bb), 0.0
            ok, go, its = 0, 1, 0
            if bb == 0.0:
                ok, go = 1, 0
            while go != 0 and its < maxit:
                beta = _div(rho, rho_prev) * _div(alpha, omega)
                for i in range(lo, hi):
                    pi = r[i] + beta * (p[i] - omega * v[i])
                    p[i] = pi
                    phat[i] = Minv[i] @ pi
                for i in range(lo, hi):
                    v[i] = _kt_row(i, c, kn, reg, shift, e_cnt, e_j, kt_J, phat)
                rv = 0.0
                for i in range(lo, hi):
                    rv += rhat[i].dot(v[i])
                alpha = _div(rho, rv)
                ss = 0.0
                for i in range(lo, hi):
                    si = r[i] - alpha * v[i]
                    s[i] = si
                    x[i] += alpha * phat[i]
                    ss += si.dot(si)
                relres = ti.sqrt(ss) / bn
                its += 1
                if relres <= rtol[c]:
                    ok, go = 1, 0
                elif rv == 0.0:
                    go = 0  # breakdown
                if go != 0:
                    for i in range(lo, hi):
                        z[i] = Minv[i] @ s[i]
                    for i in range(lo, hi):
                        t[i] = _kt_row(i, c, kn, reg, shift, e_cnt, e_j, kt_J, z)
                    tt = 0.0
                    ts = 0.0
                    for i in range(lo, hi):
                        tt += t[i].dot(t[i])
                        ts += t[i].dot(s[i])
                    omega = _div(ts, tt)
                    rr = 0.0
                    rho_new = 0.0
                    for i in range(lo, hi):
                        x[i] += omega * z[i]
                        ri = s[i] - omega * t[i]
                        r[i] = ri
                        rr += ri.dot(ri)
                        rho_new += rhat[i].dot(ri)
                    relres = ti.sqrt(rr) / bn
                    rho_prev, rho = rho, rho_new
                    if relres <= rtol[c]:
                        ok, go = 1, 0
                    elif rho == 0.0 or omega == 0.0:
                        go = 0  # breakdown
            st[c] = ti.Vector([rho, rho_prev, alpha, omega, bn, relres])
            iters[c] = its
            conv[c] = ok
            active[c] = 0
