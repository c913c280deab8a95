"""Fused kernels of the FIRE relaxation (taichi_gem/relax.py): two launches per step.

Per cell c (active): z_i = Minv_i r_i (acceleration with the block-Jacobi mass),
P = sum v_i . r_i, |v|^2, |z|^2 (per-cell serial sums in disk order: deterministic and
independent of the other cells); then per disk the FIRE update with per-cell coefficients
coef[c] = (a, b, dt): v <- a v + b z + dt z, du += dt v with the translation and the
r * rotation of each disk capped at frac * r_i (mm).
"""


import taichi as ti

from taichi_gem.kernels_krylov import clamped


@ti.kernel
def fire_power(
    d0: ti.types.ndarray(), nd: ti.types.ndarray(), active: ti.types.ndarray(),
    Minv: ti.types.ndarray(), res: ti.types.ndarray(), v: ti.types.ndarray(),
    z: ti.types.ndarray(), out: ti.types.ndarray(), serial: ti.template(),
):
    """z = Minv res per disk; out[c] = (v . res, v . v, z . z) per cell."""
    ti.loop_config(serialize=serial)
    for c in range(d0.shape[0]):
        if active[c] != 0:
            P = 0.0
            vv = 0.0
            zz = 0.0
            for i in range(d0[c], d0[c] + nd[c]):
                zi = Minv[i] @ res[i]
                z[i] = zi
                P += v[i].dot(res[i])
                vv += v[i].dot(v[i])
                zz += zi.dot(zi)
            out[c] = ti.Vector([P, vv, zz])


@ti.kernel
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
            vi = k[0] * v[i] + (k[1] + k[2]) * z[i]
            v[i] = vi
            du[i] += clamped(k[2] * vi, frac * r[i])
