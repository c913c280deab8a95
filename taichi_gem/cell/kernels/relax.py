"""Fused kernels of the FIRE relaxation (taichi_gem/cell/relax.py): two launches per step
(``fire_power``, ``fire_move``), or, per cell in one thread (``backend.cell_loops``), up to
n whole steps in one launch (``fire_steps``).

Per cell c (active): z_i = Minv_i r_i (acceleration with the block-Jacobi mass),
P = sum v_i . r_i, |v|^2, |z|^2 (per-cell serial sums in disk order: deterministic and
independent of the other cells); then per disk the FIRE update with per-cell coefficients
coef[c] = (a, b, dt): v <- a v + b z + dt z, du += dt v with the translation and the
r * rotation of each disk capped at frac * r_i (mm).
"""


import taichi as ti

from taichi_gem.runtime.backend import cell_spread
from taichi_gem.cell.kernels.contact import contact_entry, disk_out_of_balance
from taichi_gem.cell.kernels.krylov import clamped, subtract_mean_translation
from taichi_gem.runtime.launch import kernel


@ti.func
def _power(c, d0: ti.template(), nd: ti.template(), Minv: ti.template(), res: ti.template(),
           v: ti.template(), z: ti.template()):
    """z = Minv res over cell c's disks; returns (v . res, v . v, z . z) (body of fire_power)."""
    P = 0.0
    vv = 0.0
    zz = 0.0
    for i in range(d0[c], d0[c] + nd[c]):
        zi = Minv[i] @ res[i]
        z[i] = zi
        P += v[i].dot(res[i])
        vv += v[i].dot(v[i])
        zz += zi.dot(zi)
    return P, vv, zz


@ti.func
def _move(i, a, b, dt, z: ti.template(), r: ti.template(), frac, v: ti.template(),
          du: ti.template()):
    """v_i = a v_i + (b + dt) z_i; du_i += dt v_i, capped (body of fire_move)."""
    vi = a * v[i] + (b + dt) * z[i]
    v[i] = vi
    du[i] += clamped(dt * vi, frac * r[i])


@kernel
def fire_power(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    Minv: ti.types.ndarray(), res: ti.types.ndarray(), v: ti.types.ndarray(),
    z: ti.types.ndarray(), out: ti.types.ndarray(), serial: ti.template(),
):
    """z = Minv res per disk; out[c] = (v . res, v . v, z . z) per cell."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            P, vv, zz = _power(c, d0, nd, Minv, res, v, z)
            out[c] = ti.Vector([P, vv, zz])


@kernel
def fire_move(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), coef: ti.types.ndarray(),
    z: ti.types.ndarray(), r: ti.types.ndarray(), frac: float, v: ti.types.ndarray(),
    du: ti.types.ndarray(), serial: ti.template(),
):
    """v = a v + (b + dt) z; du += dt v, capped per disk (coef[c] = (a, b, dt))."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            k = coef[c]
            _move(i, k[0], k[1], k[2], z, r, frac, v, du)


# ----------------------------------------------------------------------------------
# Up to n FIRE steps of every active cell in one launch, each cell's in one thread (CPU,
# backend.cell_loops): the same arithmetic as a step of cell/relax.py's host loop (fire_power,
# the host's FIRE update of the cell's dt, alpha and positive-power count, fire_move,
# remove_mean_translation, update_contacts, disk_residual), in the same order.


@kernel
def fire_steps(
    n_steps: ti.i32, n_min: ti.i32, f_inc: float, f_dec: float, alpha0: float,
    f_alpha: float, dt_max: float, frac: float,
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    fire_f: ti.types.ndarray(), fire_i: ti.types.ndarray(), Minv: ti.types.ndarray(),
    res: ti.types.ndarray(), v: ti.types.ndarray(), z: ti.types.ndarray(),
    r: ti.types.ndarray(), s: ti.types.ndarray(), du: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), kn: ti.types.ndarray(),
    kt: ti.types.ndarray(), mu: ti.types.ndarray(), e_cnt: ti.types.ndarray(),
    e_j: ti.types.ndarray(), e_k: ti.types.ndarray(), e_own: ti.types.ndarray(),
    e_mate: ti.types.ndarray(), T0: ti.types.ndarray(), bond0: ti.types.ndarray(),
    cnf: ti.types.ndarray(), ctf: ti.types.ndarray(), dref: ti.types.ndarray(),
    N: ti.types.ndarray(), T: ti.types.ndarray(), status: ti.types.ndarray(),
    bond: ti.types.ndarray(), nvec: ti.types.ndarray(), dist: ti.types.ndarray(),
    lvec: ti.types.ndarray(), l0vec: ti.types.ndarray(), bonds: ti.template(),
    serial: ti.template(),
):
    """Per active cell c, while fire_i[c] = (n_pos, steps, cap) has steps < cap, at most
    ``n_steps`` FIRE steps with fire_f[c] = (dt, alpha, -): power P = v . r, mixing
    v <- (1 - alpha) v + alpha |v| z/|z| and dt growth after n_min positive steps, or
    v = 0, dt *= f_dec, alpha = alpha0 when P <= 0; then v += dt z, du += dt v (capped),
    the mean translation removed, the cell's contacts and residual updated. Cells spread
    over CELL_SPREAD loop slots each when parallel (kernels_krylov.CELL_SPREAD)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(d0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            k = fire_f[c]
            dt, alpha = k[0], k[1]
            cnt = fire_i[c]
            npos, steps, cap = cnt[0], cnt[1], cnt[2]
            done = 0
            while done < n_steps and steps < cap:
                P, vv, zz = _power(c, d0, nd, Minv, res, v, z)
                vv = ti.sqrt(ti.max(vv, 0.0))
                zz = ti.sqrt(ti.max(zz, 0.0))
                mix = 0.0
                if zz > 0:
                    mix = alpha * vv / zz
                a = 0.0
                b = 0.0
                if P > 0:
                    npos += 1
                    a = 1.0 - alpha
                    b = mix
                    if npos > n_min:
                        dt = ti.min(dt * f_inc, dt_max)
                        alpha *= f_alpha
                else:
                    dt *= f_dec
                    alpha = alpha0
                    npos = 0
                for i in range(d0[c], d0[c] + nd[c]):
                    _move(i, a, b, dt, z, r, frac, v, du)
                subtract_mean_translation(c, d0, nd, du)
                for i in range(d0[c], d0[c] + nd[c]):
                    for q in range(e_cnt[i]):
                        e = q * e_cnt.shape[0] + i
                        if e_own[e] != 0:
                            contact_entry(e, i, c, r, s, du, H0, dE, kn, kt, mu, e_j, e_k,
                                          T0, bond0, cnf, ctf, dref, N, T, status, bond, nvec,
                                          dist, lvec, l0vec, bonds)
                for i in range(d0[c], d0[c] + nd[c]):
                    res[i] = disk_out_of_balance(i, e_cnt, e_own, e_mate, N, T, nvec)
                steps += 1
                done += 1
            fire_f[c] = ti.Vector([dt, alpha, 0.0])
            fire_i[c] = ti.Vector([npos, steps, cap])
