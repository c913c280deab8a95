"""Neighbour search by cell lists in fractional coordinates (STYLE rule 5).

Each disk i holds up to M neighbour entries e = q*n + i (slot-major, n disks): partner j, integer image shift
k (so the branch vector is l = H (s_j - s_i + k)), the mate entry (j's entry for the
same pair, shift -k) and whether i owns the contact (j > i, or j == i with k > 0
lexicographically). Pairs closer than r_i + r_j + skin are listed; contacts are the
listed pairs with overlap or a bond. Entries are written in a fixed scan order (bins
sorted by disk index), so the list depends only on the cell's own disks.

Bins: a cell of matrix H is split into nbx x nby bins in fractional coordinates with
nb_a = floor(width_a / cutoff) (width_a the distance between the cell's faces), so the
3x3 neighbourhood of a bin covers the cutoff; nb_a = 1 or 2 still lists each image once.
"""


import taichi as ti

from taichi_gem.runtime.backend import cell_spread
from taichi_gem.runtime.errors import ERR_LOST_CONTACT, ERR_NO_MATE, ERR_OVERFLOW
from taichi_gem.runtime.launch import kernel



@kernel
def effective_fractional(
    d_cell: ti.types.ndarray(), s: ti.types.ndarray(), du: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), active: ti.types.ndarray(),
    s_eff: ti.types.ndarray(), serial: ti.template(),
):
    """Trial fractional coordinates s + H'^-1 du with H' = (I + dE) H0."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            Hp = (ti.Matrix.identity(float, 2) + dE[c]) @ H0[c]
            s_eff[i] = s[i] + Hp.inverse() @ ti.Vector([du[i][0], du[i][1]])


@kernel
def bin_count(
    d_cell: ti.types.ndarray(), s_eff: ti.types.ndarray(), active: ti.types.ndarray(),
    nbx: ti.types.ndarray(), nby: ti.types.ndarray(), b0: ti.types.ndarray(),
    bin_of: ti.types.ndarray(), bin_cnt: ti.types.ndarray(), serial: ti.template(),
):
    """Bin of every disk (wrapped fractional coordinates) and the count per bin."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            w = s_eff[i] - ti.floor(s_eff[i])
            bx = ti.min(ti.cast(w[0] * nbx[c], ti.i32), nbx[c] - 1)
            by = ti.min(ti.cast(w[1] * nby[c], ti.i32), nby[c] - 1)
            b = b0[c] + by * nbx[c] + bx
            bin_of[i] = b
            ti.atomic_add(bin_cnt[b], 1)


@kernel
def bin_scan(
    b0: ti.types.ndarray(), nbx: ti.types.ndarray(), nby: ti.types.ndarray(),
    active: ti.types.ndarray(), bin_cnt: ti.types.ndarray(), bin_start: ti.types.ndarray(),
    bin_fill: ti.types.ndarray(), d0: ti.types.ndarray(), serial: ti.template(),
):
    """Exclusive prefix sum of bin counts within each cell (items start at the cell's d0)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(b0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            run = d0[c]
            for b in range(b0[c], b0[c] + nbx[c] * nby[c]):
                bin_start[b] = run
                bin_fill[b] = 0
                run += bin_cnt[b]


@kernel
def bin_fill_items(
    d_cell: ti.types.ndarray(), active: ti.types.ndarray(), bin_of: ti.types.ndarray(),
    bin_start: ti.types.ndarray(), bin_fill: ti.types.ndarray(), items: ti.types.ndarray(),
    serial: ti.template(),
):
    """Put each disk in its bin's item range (slot order arbitrary; sorted next)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        if active[d_cell[i]] != 0:
            b = bin_of[i]
            slot = ti.atomic_add(bin_fill[b], 1)
            items[bin_start[b] + slot] = i


@kernel
def bin_sort(
    b0: ti.types.ndarray(), nbx: ti.types.ndarray(), nby: ti.types.ndarray(),
    active: ti.types.ndarray(), bin_cnt: ti.types.ndarray(), bin_start: ti.types.ndarray(),
    items: ti.types.ndarray(), serial: ti.template(),
):
    """Insertion-sort each bin's items by disk index (determinism)."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(b0.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            for b in range(b0[c], b0[c] + nbx[c] * nby[c]):
                lo = bin_start[b]
                for a in range(lo + 1, lo + bin_cnt[b]):
                    key = items[a]
                    p = a - 1
                    while p >= lo and items[p] > key:
                        items[p + 1] = items[p]
                        p -= 1
                    items[p + 1] = key


@kernel
def find_neighbours(
    M: ti.i32, d_cell: ti.types.ndarray(), r: ti.types.ndarray(), s_eff: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), skin: ti.types.ndarray(),
    active: ti.types.ndarray(),
    nbx: ti.types.ndarray(), nby: ti.types.ndarray(), b0: ti.types.ndarray(),
    bin_of: ti.types.ndarray(), bin_cnt: ti.types.ndarray(), bin_start: ti.types.ndarray(),
    items: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_k: ti.types.ndarray(),
    e_own: ti.types.ndarray(), err: ti.types.ndarray(), serial: ti.template(),
):
    """List every pair (i, j, k) with |l| < r_i + r_j + skin (mm) in the entries of i."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            Hp = (ti.Matrix.identity(float, 2) + dE[c]) @ H0[c]
            mi = ti.floor(s_eff[i])
            b = bin_of[i] - b0[c]
            bx0 = b % nbx[c]
            by0 = b // nbx[c]
            cnt = 0
            for dy, dx in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                bx = bx0 + dx
                by = by0 + dy
                kx = 0
                ky = 0
                if bx < 0:
                    bx += nbx[c]
                    kx = -1
                elif bx >= nbx[c]:
                    bx -= nbx[c]
                    kx = 1
                if by < 0:
                    by += nby[c]
                    ky = -1
                elif by >= nby[c]:
                    by -= nby[c]
                    ky = 1
                bb = b0[c] + by * nbx[c] + bx
                for a in range(bin_start[bb], bin_start[bb] + bin_cnt[bb]):
                    j = items[a]
                    mj = ti.floor(s_eff[j])
                    k = ti.Vector([kx, ky]) + ti.cast(mi - mj, ti.i32)
                    if j != i or k[0] != 0 or k[1] != 0:
                        l = Hp @ (s_eff[j] - s_eff[i] + k * 1.0)
                        if l.norm() < r[i] + r[j] + skin[c]:
                            if cnt < M:
                                e = cnt * e_cnt.shape[0] + i
                                e_j[e] = j
                                e_k[e] = k
                                own = 0
                                if j > i or (j == i and (k[0] > 0 or (k[0] == 0 and k[1] > 0))):
                                    own = 1
                                e_own[e] = own
                            cnt += 1
            if cnt > M:
                ti.atomic_or(err[c], ERR_OVERFLOW)
                cnt = M
            e_cnt[i] = cnt


@kernel
def find_mates(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_k: ti.types.ndarray(),
    e_mate: ti.types.ndarray(), err: ti.types.ndarray(), serial: ti.template(),
):
    """For every entry (i, j, k) the index of j's entry (j, i, -k)."""
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                j = e_j[e]
                k = e_k[e]
                found = -1
                for p in range(e_cnt[j]):
                    f = p * e_cnt.shape[0] + j
                    if e_j[f] == i and e_k[f][0] == -k[0] and e_k[f][1] == -k[1]:
                        found = f
                e_mate[e] = found
                if found < 0:
                    ti.atomic_or(err[c], ERR_NO_MATE)


@kernel
def transfer_history(
    M: ti.i32, d_cell: ti.types.ndarray(), active: ti.types.ndarray(),
    o_cnt: ti.types.ndarray(), o_j: ti.types.ndarray(), o_k: ti.types.ndarray(),
    o_own: ti.types.ndarray(), o_T0: ti.types.ndarray(), o_bond0: ti.types.ndarray(),
    o_cnf: ti.types.ndarray(), o_ctf: ti.types.ndarray(), o_dref: ti.types.ndarray(),
    e_cnt: ti.types.ndarray(), e_j: ti.types.ndarray(), e_k: ti.types.ndarray(),
    e_own: ti.types.ndarray(), T0: ti.types.ndarray(), bond0: ti.types.ndarray(),
    cnf: ti.types.ndarray(), ctf: ti.types.ndarray(), dref: ti.types.ndarray(),
    err: ti.types.ndarray(), serial: ti.template(),
):
    """Carry committed contact history (T0, bond state, strengths) into the new list.

    A bonded contact, or one carrying tangential force, that is missing from the new
    list sets ERR_LOST_CONTACT (the skin was too small for the motion since the build).
    """
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            for q in range(e_cnt[i]):
                e = q * e_cnt.shape[0] + i
                tv = 0.0
                bv = 0
                cn = 0.0
                ct = 0.0
                dr = 0.0
                if e_own[e] != 0:
                    for p in range(o_cnt[i]):
                        f = p * e_cnt.shape[0] + i
                        if o_own[f] != 0 and o_j[f] == e_j[e] and o_k[f][0] == e_k[e][0] \
                                and o_k[f][1] == e_k[e][1]:
                            tv = o_T0[f]
                            bv = o_bond0[f]
                            cn = o_cnf[f]
                            ct = o_ctf[f]
                            dr = o_dref[f]
                T0[e] = tv
                bond0[e] = bv
                cnf[e] = cn
                ctf[e] = ct
                dref[e] = dr
            for p in range(o_cnt[i]):
                f = p * e_cnt.shape[0] + i
                if o_own[f] != 0 and (o_bond0[f] == 1 or o_T0[f] != 0.0):
                    found = 0
                    for q in range(e_cnt[i]):
                        e = q * e_cnt.shape[0] + i
                        if e_own[e] != 0 and e_j[e] == o_j[f] and e_k[e][0] == o_k[f][0] \
                                and e_k[e][1] == o_k[f][1]:
                            found = 1
                    if found == 0:
                        ti.atomic_or(err[c], ERR_LOST_CONTACT)


@kernel
def drift_since_build(
    d_cell: ti.types.ndarray(), s_eff: ti.types.ndarray(), s_build: ti.types.ndarray(),
    H0: ti.types.ndarray(), dE: ti.types.ndarray(), active: ti.types.ndarray(),
    drift: ti.types.ndarray(), serial: ti.template(),
):
    """Per cell max |H' (s_eff - s_build)| (mm): non-affine motion since the list was built."""
    sp = ti.static(cell_spread(serial))
    ti.loop_config(serialize=serial)
    for slot in range(drift.shape[0] * sp):
        c = slot // sp
        if slot % sp == 0 and active[c] != 0:
            drift[c] = 0.0
    ti.loop_config(serialize=serial)
    for i in range(d_cell.shape[0]):
        c = d_cell[i]
        if active[c] != 0:
            Hp = (ti.Matrix.identity(float, 2) + dE[c]) @ H0[c]
            ti.atomic_max(drift[c], (Hp @ (s_eff[i] - s_build[i])).norm())
