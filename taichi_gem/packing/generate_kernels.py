"""Taichi kernels of the packing generator: FIRE with a barostat over a batch of cells.

Every cell of the batch is an independent periodic rectangular cell of frictionless disks
with linear normal springs (N = kn * delta, delta = r_i + r_j - |l| > 0). Each cell
minimises the enthalpy ``H = U + p A`` (U the spring energy, A = L1 L2 t with t = 1 mm) over
the disk positions and the two cell lengths, so its fixed points are force-balanced
packings with Sigma11 = Sigma22 = -p.

Degrees of freedom of a cell: fractional disk centres ``s`` (x = L * s componentwise, so a
change of L moves the disks affinely) and the cell lengths ``L = (L1, L2)`` (mm). The
generalised forces are the disk forces ``f_i = -dU/dx_i`` (N) and

    F_L_a = -dH/dL_a = (W_aa - p A) / L_a        (N),

with the virial ``W = sum_c N |l| n (x) n`` (N mm), so that Sigma = -W / A (MPa,
tension-positive). Unit masses for all degrees of freedom; the disk velocity is a real
velocity (mm per time unit) and ``ds = dx / L``.

Layout (flat arrays for all disks of all cells, per-cell offsets; see
:class:`taichi_gem.packing.generate._Batch` for how the host builds them):

==========  ==============  =====  ==============================================
array       shape           dtype  meaning
==========  ==============  =====  ==============================================
s           (n,) vec2       float  fractional centres (unwrapped between rebuilds)
v           (n,) vec2       float  velocities, mm per time unit
f           (n,) vec2       float  net contact force on the disk, N
s0          (n,) vec2       float  fractional centres at the last neighbour rebuild
r           (n,)            float  radii, mm
w           (n,) vec3       float  half virial of the disk's contacts (11, 22, 12), N mm
fsum        (n,)            float  sum of the disk's contact forces N, N
z           (n,)            i32    number of contacts (delta > 0)
nnb         (n,)            i32    neighbour-list length
cell_of     (n,)            i32    cell index of the disk
nbr         (n, K, 3)       i32    neighbour entries (j, k1, k2): disk j, image shift k
bins        (nbins, cap)    i32    disks per bin (cell lists in fractional coordinates)
bin_n       (nbins,)        i32    bin occupancy
chunks      (nch, 3)        i32    reduction chunks (lo, hi, cell), <= CHUNK disks each
csum        (nch, NS)       float  chunk partial sums (S_* columns)
cf          (ncell, NCF)    float  per-cell floats (CF_* columns)
ci          (ncell, NCI)    i32    per-cell ints (CI_* columns)
prm         (NPRM,)         float  FIRE constants (P_* entries)
==========  ==============  =====  ==============================================

Determinism: every sum is a gather in a fixed order -- a disk sums its contacts in the
order of its sorted neighbour list; a chunk sums its disks in index order; a cell sums its
chunks in order. The only atomics are integer (bin filling, whose order the sort of the
neighbour list removes), bit-or (error flags) and a float max (order-independent). So a
cell gives bit-identical results alone or in any batch, and in either execution mode:
``fire_steps_cells`` (one thread per cell, many iterations per launch: fastest on CPUs)
or ``fire_step_flat`` (one parallel loop per stage over all disks: for GPUs).
"""


import taichi as ti

from taichi_gem.runtime.errors import ERR_BIN_OVERFLOW, ERR_OVERFLOW
from taichi_gem.runtime.launch import kernel

#: disks per reduction chunk
CHUNK = 64

#: loop slots per worker in fire_steps_cells (see there)
CELL_STRIDE = 1024

#: annotation of every array argument (kernels are compiled once per dtype/ndim, not per size)
_A = ti.types.ndarray()

# ---- per-cell int columns (ci) ----
CI_LO = 0  # first disk (flat index)
CI_HI = 1  # one past the last disk
CI_CH_LO = 2  # first reduction chunk
CI_CH_HI = 3  # one past the last chunk
CI_BIN_LO = 4  # first bin
CI_NBA1 = 5  # bins allocated along axis 1
CI_NBA2 = 6  # bins allocated along axis 2
CI_NB1 = 7  # bins in use along axis 1 (at the last rebuild)
CI_NB2 = 8  # bins in use along axis 2
CI_NPOS = 9  # FIRE: consecutive steps with P > 0
CI_ITER = 10  # FIRE iterations done
CI_STATE = 11  # ACTIVE, CONVERGED, MAXITER or FAILED
CI_ERR = 12  # error bits ERR_*
CI_REBUILD = 13  # neighbour rebuild pending
CI_NREBUILD = 14  # neighbour rebuilds done
CI_MAXITER = 15  # iteration limit
CI_RESET = 16  # FIRE: this step restarts from rest (P <= 0)
CI_BARO = 17  # barostat: BARO_ISO (L2/L1 fixed) until near p, then BARO_AXES
CI_PRIME = 18  # set by the host: prime() this (new or restarted) cell
NCI = 19

# ---- per-cell float columns (cf) ----
CF_L1, CF_L2 = 0, 1  # cell lengths, mm
CF_VL1, CF_VL2 = 2, 3  # cell-length velocities
CF_FL1, CF_FL2 = 4, 5  # generalised forces on L, N
CF_L01, CF_L02 = 6, 7  # cell lengths at the last rebuild
CF_DT = 8  # FIRE time step
CF_ALPHA = 9  # FIRE mixing parameter
CF_CV = 10  # FIRE: velocity coefficient of this step (1 - alpha)
CF_CF = 11  # FIRE: force coefficient of this step (alpha |v| / |F|)
CF_DMAX = 12  # largest disk displacement since the last rebuild, mm
CF_P = 13  # target pressure p, MPa
CF_KN = 14  # normal stiffness kn, N/mm
CF_SKIN = 15  # Verlet skin, mm
CF_RMAX = 16  # largest radius in the cell, mm
CF_STEP = 17  # largest disk displacement per step, mm
CF_TOLP = 18  # tolerance on max_a |Sigma_aa + p| / p
CF_TOLF = 19  # tolerance on the unbalanced force ratio
CF_DTMAX = 20
CF_DTMIN = 21
CF_ERRP = 22  # max_a |Sigma_aa + p| / p (last evaluation)
CF_RATIO = 23  # unbalanced force ratio (last evaluation)
CF_SWITCH = 24  # isotropic -> per-axis barostat when pressure error and ratio < this
CF_SUMS = 25  # first of the NS cell sums (same order as S_*)

# ---- sums (columns of csum; cf[:, CF_SUMS + S_*]) ----
S_PW = 0  # sum f . v
S_FF = 1  # sum f . f
S_VV = 2  # sum v . v
S_W11 = 3  # virial, N mm
S_W22 = 4
S_W12 = 5
S_SUMN = 6  # sum over disks of their contact forces (each contact twice), N
S_NZ = 7  # sum of contact counts (2 x contacts)
S_FABS = 8  # sum |f| over disks with >= 3 contacts, N
S_NSTABLE = 9  # number of disks with >= 3 contacts
NS = 10
NCF = CF_SUMS + NS

# ---- FIRE constants (prm) ----
P_FINC, P_FDEC, P_ALPHA0, P_FALPHA, P_NDELAY, P_MAXSTRAIN = range(6)
NPRM = 6

# ---- barostat modes ----
BARO_ISO, BARO_AXES = 0, 1

# ---- states and error bits ----
ACTIVE, CONVERGED, MAXITER, FAILED = 0, 1, 2, 3

#: fewer contacts than this make a disk a rattler in the in-kernel stopping test
MIN_CONTACTS = 3


# ------------------------------------------------------------------ physics


@ti.func
def normal_force(delta, kn):
    """Linear frictionless spring: N = kn * delta if delta > 0 else 0 (N, compression > 0)."""
    return kn * ti.max(delta, 0.0)


@ti.func
def cell_lengths(c, cf: _A):
    """(L1, L2) of cell c, mm (read-only: do not augment-assign the result)."""
    return ti.Vector([cf[c, CF_L1], cf[c, CF_L2]])


# ------------------------------------------------------------------ FIRE stages


@ti.func
def cell_control(c, cf: _A, ci: _A, prm: _A):
    """FIRE control of one cell, then the cell-length update (semi-implicit Euler).

    Uses the sums of the last force evaluation: P = f.v + F_L.v_L decides whether to speed
    up (P > 0 for more than N_delay steps) or to stop and restart (P <= 0: half a step back,
    v = 0, dt *= f_dec). Sets CF_CV, CF_CF and CI_RESET for :func:`disk_move`.
    """
    if ci[c, CI_STATE] == ACTIVE:
        # built here, not by cell_lengths(): Taichi drops augmented assignments to a
        # variable bound directly to a ti.func's return value
        L = ti.Vector([cf[c, CF_L1], cf[c, CF_L2]])
        vL = ti.Vector([cf[c, CF_VL1], cf[c, CF_VL2]])
        FL = ti.Vector([cf[c, CF_FL1], cf[c, CF_FL2]])
        power = cf[c, CF_SUMS + S_PW] + FL.dot(vL)
        ff = cf[c, CF_SUMS + S_FF] + FL.dot(FL)
        vv = cf[c, CF_SUMS + S_VV] + vL.dot(vL)
        dt = cf[c, CF_DT]
        alpha = cf[c, CF_ALPHA]
        ndelay = ti.cast(prm[P_NDELAY], ti.i32)
        reset = 0
        if power > 0:
            ci[c, CI_NPOS] += 1
            if ci[c, CI_NPOS] > ndelay:
                dt = ti.min(dt * prm[P_FINC], cf[c, CF_DTMAX])
                alpha = alpha * prm[P_FALPHA]
        else:
            ci[c, CI_NPOS] = 0
            reset = 1
            if ci[c, CI_ITER] >= ndelay:
                dt = ti.max(dt * prm[P_FDEC], cf[c, CF_DTMIN])
            alpha = prm[P_ALPHA0]
        cfc = 0.0
        if ff > 0:
            cfc = alpha * ti.sqrt(vv / ff)
        if reset == 1:
            L -= 0.5 * dt * vL
            vL = ti.Vector([0.0, 0.0])
        else:
            vL = (1.0 - alpha) * vL + cfc * FL
        vL += dt * FL
        # vector-wide clip: a component store dL[a] = ... here was miscompiled (Taichi 1.7.4)
        cap = prm[P_MAXSTRAIN] * L
        dL = ti.min(ti.max(dt * vL, -cap), cap)
        L += dL
        cf[c, CF_L1] = L[0]
        cf[c, CF_L2] = L[1]
        cf[c, CF_VL1] = vL[0]
        cf[c, CF_VL2] = vL[1]
        cf[c, CF_DT] = dt
        cf[c, CF_ALPHA] = alpha
        cf[c, CF_CV] = 1.0 - alpha
        cf[c, CF_CF] = cfc
        cf[c, CF_DMAX] = 0.0
        ci[c, CI_RESET] = reset


@ti.func
def disk_move(i, s: _A, v: _A, f: _A, s0: _A, cell_of: _A, cf: _A, ci: _A):
    """FIRE velocity mixing and semi-implicit Euler step of disk i (step clipped to CF_STEP).

    Records |L * (s_i - s0_i)| (displacement since the last rebuild) in CF_DMAX (max).
    """
    c = cell_of[i]
    if ci[c, CI_STATE] == ACTIVE:
        L = cell_lengths(c, cf)
        dt = cf[c, CF_DT]
        vi = v[i]
        if ci[c, CI_RESET] == 1:
            s[i] -= 0.5 * dt * vi / L
            vi = ti.Vector([0.0, 0.0])
        else:
            vi = cf[c, CF_CV] * vi + cf[c, CF_CF] * f[i]
        vi += dt * f[i]
        dx = dt * vi
        step = dx.norm()
        if step > cf[c, CF_STEP]:
            dx *= cf[c, CF_STEP] / step
        s[i] += dx / L
        v[i] = vi
        ti.atomic_max(cf[c, CF_DMAX], (L * (s[i] - s0[i])).norm())


@ti.func
def start_rebuild(c, cf: _A, ci: _A, bin_n: _A):
    """Mark cell c for a neighbour rebuild: bins in use nb_a = clamp(L_a // cutoff, 1, alloc)."""
    L = cell_lengths(c, cf)
    cut = 2.0 * cf[c, CF_RMAX] + cf[c, CF_SKIN]
    nb1 = ti.min(ti.max(ti.cast(ti.floor(L[0] / cut), ti.i32), 1), ci[c, CI_NBA1])
    nb2 = ti.min(ti.max(ti.cast(ti.floor(L[1] / cut), ti.i32), 1), ci[c, CI_NBA2])
    ci[c, CI_NB1] = nb1
    ci[c, CI_NB2] = nb2
    lo = ci[c, CI_BIN_LO]
    for b in range(lo, lo + nb1 * nb2):
        bin_n[b] = 0
    ci[c, CI_REBUILD] = 1


@ti.func
def verlet_check(c, cf: _A, ci: _A, bin_n: _A):
    """Start a rebuild of cell c if its neighbour list may miss a contact.

    A pair left out at the rebuild was farther than r_i + r_j + skin; with m = min_a
    L_a / L0_a and D the largest displacement since, it is still apart while
    m * skin - max(0, 1 - m) * 2 r_max - 2 D >= 0.
    """
    if ci[c, CI_STATE] == ACTIVE:
        m = ti.min(cf[c, CF_L1] / cf[c, CF_L01], cf[c, CF_L2] / cf[c, CF_L02])
        margin = m * cf[c, CF_SKIN] - ti.max(0.0, 1.0 - m) * 2.0 * cf[c, CF_RMAX] - 2.0 * cf[c, CF_DMAX]
        if margin < 0:
            start_rebuild(c, cf, ci, bin_n)


@ti.func
def disk_bin(i, s: _A, s0: _A, cell_of: _A, ci: _A, bins: _A, bin_n: _A):
    """Wrap disk i into [0, 1)^2 and put it in its bin (cells being rebuilt only)."""
    c = cell_of[i]
    if ci[c, CI_REBUILD] == 1:
        si = s[i] - ti.floor(s[i])
        s[i] = si
        s0[i] = si
        nb1 = ci[c, CI_NB1]
        nb2 = ci[c, CI_NB2]
        b1 = ti.min(ti.max(ti.cast(ti.floor(si[0] * nb1), ti.i32), 0), nb1 - 1)
        b2 = ti.min(ti.max(ti.cast(ti.floor(si[1] * nb2), ti.i32), 0), nb2 - 1)
        b = ci[c, CI_BIN_LO] + b1 * nb2 + b2
        q = ti.atomic_add(bin_n[b], 1)
        if q < bins.shape[1]:
            bins[b, q] = i
        else:
            ti.atomic_or(ci[c, CI_ERR], ERR_BIN_OVERFLOW)


@ti.func
def entry_greater(i, a, j, k1, k2, nbr: _A):
    """Lexicographic (j, k1, k2) order of neighbour entries."""
    result = False
    if nbr[i, a, 0] != j:
        result = nbr[i, a, 0] > j
    elif nbr[i, a, 1] != k1:
        result = nbr[i, a, 1] > k1
    else:
        result = nbr[i, a, 2] > k2
    return result


@ti.func
def sort_neighbours(i, cnt, nbr: _A):
    """Insertion sort of disk i's neighbour entries by (j, k1, k2): a canonical order."""
    for a in range(1, cnt):
        j = nbr[i, a, 0]
        k1 = nbr[i, a, 1]
        k2 = nbr[i, a, 2]
        b = a - 1
        while b >= 0:
            if entry_greater(i, b, j, k1, k2, nbr):
                for q in ti.static(range(3)):
                    nbr[i, b + 1, q] = nbr[i, b, q]
                b -= 1
            else:
                break
        nbr[i, b + 1, 0] = j
        nbr[i, b + 1, 1] = k1
        nbr[i, b + 1, 2] = k2


@ti.func
def disk_neighbours(i, s: _A, r: _A, cell_of: _A, cf: _A, ci: _A, bins: _A, bin_n: _A, nbr: _A, nnb: _A):
    """Verlet list of disk i: every image (j, k) with |l| < r_i + r_j + skin, sorted.

    Bins are searched over m_a = ceil(cutoff * nb_a / L_a) bins each way, with periodic
    wrap-around giving the image shift, so cells smaller than the cutoff work too.
    """
    c = cell_of[i]
    if ci[c, CI_REBUILD] == 1:
        L = cell_lengths(c, cf)
        skin = cf[c, CF_SKIN]
        cut = 2.0 * cf[c, CF_RMAX] + skin
        nb1 = ci[c, CI_NB1]
        nb2 = ci[c, CI_NB2]
        m1 = ti.cast(ti.ceil(cut * nb1 / L[0]), ti.i32)
        m2 = ti.cast(ti.ceil(cut * nb2 / L[1]), ti.i32)
        si = s[i]
        b1 = ti.min(ti.max(ti.cast(ti.floor(si[0] * nb1), ti.i32), 0), nb1 - 1)
        b2 = ti.min(ti.max(ti.cast(ti.floor(si[1] * nb2), ti.i32), 0), nb2 - 1)
        cap = nbr.shape[1]
        cnt = 0
        for o1 in range(-m1, m1 + 1):
            t1 = b1 + o1
            w1 = t1 % nb1
            k1 = (t1 - w1) // nb1
            for o2 in range(-m2, m2 + 1):
                t2 = b2 + o2
                w2 = t2 % nb2
                k2 = (t2 - w2) // nb2
                b = ci[c, CI_BIN_LO] + w1 * nb2 + w2
                for q in range(ti.min(bin_n[b], bins.shape[1])):
                    j = bins[b, q]
                    if j != i or k1 != 0 or k2 != 0:
                        k = ti.Vector([ti.cast(k1, float), ti.cast(k2, float)])
                        l = L * (s[j] + k - si)
                        if l.norm() < r[i] + r[j] + skin:
                            if cnt < cap:
                                nbr[i, cnt, 0] = j
                                nbr[i, cnt, 1] = k1
                                nbr[i, cnt, 2] = k2
                            cnt += 1
        if cnt > cap:
            ti.atomic_or(ci[c, CI_ERR], ERR_OVERFLOW)
            cnt = cap
        nnb[i] = cnt
        sort_neighbours(i, cnt, nbr)


@ti.func
def finish_rebuild(c, cf: _A, ci: _A):
    if ci[c, CI_REBUILD] == 1:
        cf[c, CF_L01] = cf[c, CF_L1]
        cf[c, CF_L02] = cf[c, CF_L2]
        cf[c, CF_DMAX] = 0.0
        ci[c, CI_REBUILD] = 0
        ci[c, CI_NREBUILD] += 1
        if ci[c, CI_ERR] != 0:
            ci[c, CI_STATE] = FAILED


@ti.func
def disk_force(i, s: _A, r: _A, f: _A, w: _A, fsum: _A, z: _A, nbr: _A, nnb: _A, cell_of: _A, cf: _A, ci: _A):
    """Gather the contact forces on disk i over its neighbour list (fixed order).

    f_i = -sum_c N n (n from i to j), half virial w_i = 1/2 sum_c N |l| n (x) n.
    """
    c = cell_of[i]
    if ci[c, CI_STATE] == ACTIVE:
        L = cell_lengths(c, cf)
        kn = cf[c, CF_KN]
        fi = ti.Vector([0.0, 0.0])
        wi = ti.Vector([0.0, 0.0, 0.0])
        sn = 0.0
        zi = 0
        for q in range(nnb[i]):
            j = nbr[i, q, 0]
            k = ti.Vector([ti.cast(nbr[i, q, 1], float), ti.cast(nbr[i, q, 2], float)])
            l = L * (s[j] + k - s[i])
            d = l.norm()
            delta = r[i] + r[j] - d
            if delta > 0 and d > 0:
                N = normal_force(delta, kn)
                n = l / d
                fi -= N * n
                wi += 0.5 * N * d * ti.Vector([n[0] * n[0], n[1] * n[1], n[0] * n[1]])
                sn += N
                zi += 1
        f[i] = fi
        w[i] = wi
        fsum[i] = sn
        z[i] = zi


@ti.func
def chunk_sum(ch, chunks: _A, v: _A, f: _A, w: _A, fsum: _A, z: _A, csum: _A, ci: _A):
    """Partial sums S_* of one chunk, disks in index order."""
    c = chunks[ch, 2]
    if ci[c, CI_STATE] == ACTIVE:
        # named scalar accumulators (no component stores into a local vector)
        pw = 0.0
        ff = 0.0
        vv = 0.0
        w11 = 0.0
        w22 = 0.0
        w12 = 0.0
        sn = 0.0
        nz = 0.0
        fabs = 0.0
        nst = 0.0
        for i in range(chunks[ch, 0], chunks[ch, 1]):
            fi = f[i]
            vi = v[i]
            wi = w[i]
            pw += fi.dot(vi)
            ff += fi.dot(fi)
            vv += vi.dot(vi)
            w11 += wi[0]
            w22 += wi[1]
            w12 += wi[2]
            sn += fsum[i]
            nz += ti.cast(z[i], float)
            if z[i] >= MIN_CONTACTS:
                fabs += fi.norm()
                nst += 1.0
        csum[ch, S_PW] = pw
        csum[ch, S_FF] = ff
        csum[ch, S_VV] = vv
        csum[ch, S_W11] = w11
        csum[ch, S_W22] = w22
        csum[ch, S_W12] = w12
        csum[ch, S_SUMN] = sn
        csum[ch, S_NZ] = nz
        csum[ch, S_FABS] = fabs
        csum[ch, S_NSTABLE] = nst


@ti.func
def cell_sum(c, csum: _A, cf: _A, ci: _A, count_iteration: ti.template()):
    """Cell sums (chunks in order), generalised cell forces and the stopping test.

    Converged when max_a |Sigma_aa + p| / p <= CF_TOLP and the unbalanced force ratio
    (mean |f| over disks with >= 3 contacts) / (mean contact force) <= CF_TOLF.
    """
    if ci[c, CI_STATE] == ACTIVE:
        for q in ti.static(range(NS)):
            tot = 0.0
            for ch in range(ci[c, CI_CH_LO], ci[c, CI_CH_HI]):
                tot += csum[ch, q]
            cf[c, CF_SUMS + q] = tot
        w11 = cf[c, CF_SUMS + S_W11]
        w22 = cf[c, CF_SUMS + S_W22]
        nz = cf[c, CF_SUMS + S_NZ]
        nst = cf[c, CF_SUMS + S_NSTABLE]
        L = cell_lengths(c, cf)
        area = L[0] * L[1]
        p = cf[c, CF_P]
        FL = ti.Vector([(w11 - p * area) / L[0], (w22 - p * area) / L[1]])
        errp = ti.max(ti.abs(w11 / area - p), ti.abs(w22 / area - p)) / p
        ratio = 1.0e30
        if nz > 0 and nst > 0:
            ratio = (cf[c, CF_SUMS + S_FABS] / nst) / (cf[c, CF_SUMS + S_SUMN] / nz)
        if ci[c, CI_BARO] == BARO_ISO:
            # isotropic barostat: only the component of F_L along L (shape L1/L2 kept)
            Lh = L / L.norm()
            FL = FL.dot(Lh) * Lh
            perr = ti.abs(0.5 * (w11 + w22) / area - p) / p
            if perr <= cf[c, CF_SWITCH] and ratio <= cf[c, CF_SWITCH]:
                ci[c, CI_BARO] = BARO_AXES
        cf[c, CF_FL1] = FL[0]
        cf[c, CF_FL2] = FL[1]
        cf[c, CF_ERRP] = errp
        cf[c, CF_RATIO] = ratio
        if ti.static(count_iteration):
            ci[c, CI_ITER] += 1
        if errp <= cf[c, CF_TOLP] and ratio <= cf[c, CF_TOLF] and ci[c, CI_BARO] == BARO_AXES:
            ci[c, CI_STATE] = CONVERGED
        elif ci[c, CI_ITER] >= ci[c, CI_MAXITER]:
            ci[c, CI_STATE] = MAXITER


# ------------------------------------------------------------------ kernels

@kernel
def prime(
    s: _A, v: _A, f: _A, s0: _A, r: _A, w: _A, fsum: _A, z: _A, nnb: _A, cell_of: _A,
    nbr: _A, bins: _A, bin_n: _A, chunks: _A, csum: _A, cf: _A, ci: _A,
):
    """Neighbour lists, forces and sums of the cells marked CI_PRIME, without a FIRE step.

    Only marked cells are touched, so a cell's history never depends on which other cells
    of the batch are being started or restarted.
    """
    for c in range(cf.shape[0]):
        if ci[c, CI_PRIME] == 1 and ci[c, CI_STATE] == ACTIVE:
            start_rebuild(c, cf, ci, bin_n)
    for i in range(r.shape[0]):
        disk_bin(i, s, s0, cell_of, ci, bins, bin_n)
    for i in range(r.shape[0]):
        disk_neighbours(i, s, r, cell_of, cf, ci, bins, bin_n, nbr, nnb)
    for c in range(cf.shape[0]):
        finish_rebuild(c, cf, ci)
    for i in range(r.shape[0]):
        if ci[cell_of[i], CI_PRIME] == 1:
            disk_force(i, s, r, f, w, fsum, z, nbr, nnb, cell_of, cf, ci)
    for ch in range(chunks.shape[0]):
        if ci[chunks[ch, 2], CI_PRIME] == 1:
            chunk_sum(ch, chunks, v, f, w, fsum, z, csum, ci)
    for c in range(cf.shape[0]):
        if ci[c, CI_PRIME] == 1:
            cell_sum(c, csum, cf, ci, False)
            ci[c, CI_PRIME] = 0


@kernel
def fire_step_flat(
    s: _A, v: _A, f: _A, s0: _A, r: _A, w: _A, fsum: _A, z: _A, nnb: _A, cell_of: _A,
    nbr: _A, bins: _A, bin_n: _A, chunks: _A, csum: _A, cf: _A, ci: _A, prm: _A,
):
    """One FIRE iteration of every active cell, one parallel loop per stage (GPU layout)."""
    for c in range(cf.shape[0]):
        cell_control(c, cf, ci, prm)
    for i in range(r.shape[0]):
        disk_move(i, s, v, f, s0, cell_of, cf, ci)
    for c in range(cf.shape[0]):
        verlet_check(c, cf, ci, bin_n)
    for i in range(r.shape[0]):
        disk_bin(i, s, s0, cell_of, ci, bins, bin_n)
    for i in range(r.shape[0]):
        disk_neighbours(i, s, r, cell_of, cf, ci, bins, bin_n, nbr, nnb)
    for c in range(cf.shape[0]):
        finish_rebuild(c, cf, ci)
    for i in range(r.shape[0]):
        disk_force(i, s, r, f, w, fsum, z, nbr, nnb, cell_of, cf, ci)
    for ch in range(chunks.shape[0]):
        chunk_sum(ch, chunks, v, f, w, fsum, z, csum, ci)
    for c in range(cf.shape[0]):
        cell_sum(c, csum, cf, ci, True)


@kernel
def fire_steps_cells(
    n_steps: ti.i32, n_workers: ti.i32, next_cell: _A,
    s: _A, v: _A, f: _A, s0: _A, r: _A, w: _A, fsum: _A, z: _A, nnb: _A, cell_of: _A,
    nbr: _A, bins: _A, bin_n: _A, chunks: _A, csum: _A, cf: _A, ci: _A, prm: _A,
):
    """Up to ``n_steps`` FIRE iterations of every active cell, one thread per cell (CPU layout).

    The same stage functions as :func:`fire_step_flat`, each looping serially over the
    cell's disks, so both layouts give identical results. ``n_workers`` workers (about the
    number of CPU threads) take cells from the shared counter ``next_cell`` (1,) i32 in
    turn; which worker runs a cell does not change its result.
    """
    next_cell[0] = 0
    # Taichi's CPU backend hands out a range-for in tasks of 512 to 1024 items: CELL_STRIDE
    # (1024) slots per worker put each worker in its own task, i.e. on its own thread.
    for slot in range(n_workers * CELL_STRIDE):
        if slot % CELL_STRIDE == 0:
            c = ti.atomic_add(next_cell[0], 1)
            while c < cf.shape[0]:
                fire_cell_steps(c, n_steps, s, v, f, s0, r, w, fsum, z, nnb, cell_of, nbr,
                                bins, bin_n, chunks, csum, cf, ci, prm)
                c = ti.atomic_add(next_cell[0], 1)


@ti.func
def fire_cell_steps(c, n_steps, s: _A, v: _A, f: _A, s0: _A, r: _A, w: _A, fsum: _A, z: _A,
                    nnb: _A, cell_of: _A, nbr: _A, bins: _A, bin_n: _A, chunks: _A, csum: _A,
                    cf: _A, ci: _A, prm: _A):
    """Up to ``n_steps`` FIRE iterations of cell c, its stages in sequence (one thread)."""
    for _ in range(n_steps):
        if ci[c, CI_STATE] == ACTIVE:
            lo = ci[c, CI_LO]
            hi = ci[c, CI_HI]
            cell_control(c, cf, ci, prm)
            for i in range(lo, hi):
                disk_move(i, s, v, f, s0, cell_of, cf, ci)
            verlet_check(c, cf, ci, bin_n)
            if ci[c, CI_REBUILD] == 1:
                for i in range(lo, hi):
                    disk_bin(i, s, s0, cell_of, ci, bins, bin_n)
                for i in range(lo, hi):
                    disk_neighbours(i, s, r, cell_of, cf, ci, bins, bin_n, nbr, nnb)
                finish_rebuild(c, cf, ci)
            for i in range(lo, hi):
                disk_force(i, s, r, f, w, fsum, z, nbr, nnb, cell_of, cf, ci)
            for ch in range(ci[c, CI_CH_LO], ci[c, CI_CH_HI]):
                chunk_sum(ch, chunks, v, f, w, fsum, z, csum, ci)
            cell_sum(c, csum, cf, ci, True)
