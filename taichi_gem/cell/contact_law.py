"""The contact law, once, as a pure function: Taichi ``@ti.func`` and its NumPy twin.

Inputs per contact (i -> j): overlap ``delta = r_i + r_j - |l|`` (mm, > 0 when pressed),
the bond's zero overlap ``dref`` (mm), tangential relative displacement increment over
the step ``dut`` (mm; j relative to i along t, minus the rotation terms, DESIGN.md §3),
the committed tangential force ``T0`` (N), whether a bond holds, the bond's force
strengths ``cnf``, ``ctf`` (N) and the parameters kn, kt (N/mm), mu = tan(phi).

Outputs: normal force N (N, >= 0 in compression; a bond may carry N < 0 down to -cnf),
tangential force T (N; the force of i on j is N n + T t), a status code and a break
code. Paper (A.2)-(A.6):

* bonded: N = kn (delta - dref), T = T0 - kt dut; the bond breaks in tension when
  N < -cnf, in shear when |T| > mu N + ctf, and the contact then follows the
  unbonded law at once;
* unbonded: N = kn delta; open (N = T = 0) when N <= 0; else T = T0 - kt dut,
  returned to the Coulomb cone |T| <= mu N (A.5): stick or slip.
"""


import numpy as np
import taichi as ti

OPEN, STICK, SLIP, BONDED = 0, 1, 2, 3
NO_BREAK, BREAK_TENSION, BREAK_SHEAR = 0, 1, 2


@ti.func
def contact_law(delta, dref, dut, T0, bonded, cnf, ctf, kn, kt, mu):
    """Return (N, T, status, brk) for one contact; see the module docstring."""
    N = 0.0 * delta
    T = 0.0 * delta
    status = OPEN
    brk = NO_BREAK
    unbonded = 1
    if bonded != 0:
        Nb = kn * (delta - dref)
        Tb = T0 - kt * dut
        if Nb < -cnf:
            brk = BREAK_TENSION
        elif ti.abs(Tb) > mu * Nb + ctf:
            brk = BREAK_SHEAR
        else:
            N = Nb
            T = Tb
            status = BONDED
            unbonded = 0
    if unbonded != 0:
        Nu = kn * delta
        if Nu > 0.0:
            Tt = T0 - kt * dut
            cap = mu * Nu
            N = Nu
            if ti.abs(Tt) > cap:
                T = cap if Tt > 0.0 else -cap
                status = SLIP
            else:
                T = Tt
                status = STICK
    return N, T, status, brk


def contact_law_np(delta, dref, dut, T0, bonded, cnf, ctf, kn, kt, mu):
    """NumPy twin of :func:`contact_law`, vectorised over contacts (arrays broadcast)."""
    delta, dref, dut, T0, cnf, ctf = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (delta, dref, dut, T0, cnf, ctf))
    )
    bonded = np.broadcast_to(np.asarray(bonded) != 0, delta.shape)
    N = np.zeros(delta.shape)
    T = np.zeros(delta.shape)
    status = np.full(delta.shape, OPEN, dtype=np.int32)
    brk = np.full(delta.shape, NO_BREAK, dtype=np.int32)

    Nb = kn * (delta - dref)
    Tb = T0 - kt * dut
    tension = bonded & (Nb < -cnf)
    shear = bonded & ~tension & (np.abs(Tb) > mu * Nb + ctf)
    holds = bonded & ~tension & ~shear
    brk[tension] = BREAK_TENSION
    brk[shear] = BREAK_SHEAR
    N[holds], T[holds], status[holds] = Nb[holds], Tb[holds], BONDED

    unb = ~holds
    Nu = kn * delta
    closed = unb & (Nu > 0)
    Tt = T0 - kt * dut
    cap = mu * Nu
    slip = closed & (np.abs(Tt) > cap)
    stick = closed & ~slip
    N[closed] = Nu[closed]
    T[stick], status[stick] = Tt[stick], STICK
    T[slip], status[slip] = np.sign(Tt[slip]) * cap[slip], SLIP
    return N, T, status, brk
