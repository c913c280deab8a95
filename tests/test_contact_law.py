"""The contact law: Taichi @ti.func against its NumPy twin over a table of cases,
and the closed-form outcomes of each branch (Coulomb cap, bond breaks, phi = 0, kt = 0)."""

import math

import numpy as np
import pytest
import taichi as ti

from taichi_gem.cell.contact_law import (BONDED, BREAK_SHEAR, BREAK_TENSION, NO_BREAK, OPEN, SLIP,
                                    STICK, contact_law, contact_law_np)

KN, KT = 50.0, 35.0
pytestmark = pytest.mark.float32_core  # run again in float32 (tests/test_float32_mode.py)
MU = math.tan(math.radians(25.0))

# delta, dref, dut, T0, bonded, cnf, ctf, kn, kt, mu, expected status, expected break
CASES = [
    (0.004, 0.0, 0.0, 0.0, 0, 0.0, 0.0, KN, KT, MU, STICK, NO_BREAK),  # pressed, no shear
    (0.004, 0.0, 1e-3, 0.0, 0, 0.0, 0.0, KN, KT, MU, STICK, NO_BREAK),  # below the cap
    (0.004, 0.0, 1e-2, 0.0, 0, 0.0, 0.0, KN, KT, MU, SLIP, NO_BREAK),  # past the cap
    (0.004, 0.0, -1e-2, 0.05, 0, 0.0, 0.0, KN, KT, MU, SLIP, NO_BREAK),  # past, negative
    (-0.001, 0.0, 0.0, 0.0, 0, 0.0, 0.0, KN, KT, MU, OPEN, NO_BREAK),  # gap
    (0.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, KN, KT, MU, OPEN, NO_BREAK),  # touching, unbonded
    (0.004, 0.0, 1e-4, 0.0, 0, 0.0, 0.0, KN, KT, 0.0, SLIP, NO_BREAK),  # phi = 0
    (0.004, 0.0, 1e-2, 0.0, 0, 0.0, 0.0, KN, 0.0, MU, STICK, NO_BREAK),  # kt = 0: T stays 0
    (-0.001, 0.0, 0.0, 0.0, 1, 0.1, 0.1, KN, KT, MU, BONDED, NO_BREAK),  # bond in tension
    (-0.003, 0.0, 0.0, 0.0, 1, 0.1, 0.1, KN, KT, MU, OPEN, BREAK_TENSION),  # past cn
    (0.001, 0.0, 2e-3, 0.0, 1, 0.1, 0.1, KN, KT, MU, BONDED, NO_BREAK),  # sheared, holds
    (0.001, 0.0, 1e-2, 0.0, 1, 0.1, 0.1, KN, KT, MU, SLIP, BREAK_SHEAR),  # past ct + mu N
    (0.003, 0.002, 0.0, 0.0, 1, 0.1, 0.1, KN, KT, MU, BONDED, NO_BREAK),  # zero at bonding
    (-0.002, 0.0, 1e-2, 0.0, 1, 0.1, 0.5, KN, KT, MU, BONDED, NO_BREAK),  # tension + shear ok
]


@ti.kernel
def _law_kernel(tab: ti.types.ndarray(), out: ti.types.ndarray()):
    for c in range(tab.shape[0]):
        N, T, st, brk = contact_law(tab[c, 0], tab[c, 1], tab[c, 2], tab[c, 3],
                                    ti.cast(tab[c, 4], ti.i32), tab[c, 5], tab[c, 6],
                                    tab[c, 7], tab[c, 8], tab[c, 9])
        out[c, 0] = N
        out[c, 1] = T
        out[c, 2] = st
        out[c, 3] = brk


def _numpy_cases():
    a = np.array([c[:10] for c in CASES], dtype=np.float64)
    return a, np.array([c[10] for c in CASES]), np.array([c[11] for c in CASES])


def test_taichi_and_numpy_twins_agree(ti_runtime):
    tab, _, _ = _numpy_cases()
    out = np.zeros((len(tab), 4))
    _law_kernel(tab, out)
    for row, (t_row, o) in enumerate(zip(tab, out)):
        Nn, Tn, sn, bn = contact_law_np(*t_row[:10])
        assert o[0] == pytest.approx(float(Nn), abs=1e-15), f"case {row}: N {o[0]} vs {Nn}"
        assert o[1] == pytest.approx(float(Tn), abs=1e-15), f"case {row}: T {o[1]} vs {Tn}"
        assert int(o[2]) == int(sn) and int(o[3]) == int(bn), f"case {row}: status {o[2:]} vs {sn},{bn}"


def test_each_branch_gives_its_closed_form():
    tab, status, brk = _numpy_cases()
    N, T, st, br = contact_law_np(*[tab[:, k] for k in range(10)])
    assert np.array_equal(st, status), f"status {st} expected {status}"
    assert np.array_equal(br, brk), f"breaks {br} expected {brk}"
    for row, c in enumerate(CASES):
        delta, dref, dut, T0, bonded, cnf, ctf, kn, kt, mu = c[:10]
        if st[row] == SLIP:
            assert abs(T[row]) == pytest.approx(mu * kn * delta, rel=1e-15), f"case {row}: |T| != mu N"
            if mu > 0:
                assert np.sign(T[row]) == np.sign(T0 - kt * dut), f"case {row}: slip direction"
            else:
                assert T[row] == 0.0, f"case {row}: phi = 0 must carry no tangential force"
        elif st[row] in (STICK, BONDED):
            assert T[row] == pytest.approx(T0 - kt * dut, rel=1e-15), f"case {row}: elastic T"
        if st[row] == BONDED:
            assert N[row] == pytest.approx(kn * (delta - dref), rel=1e-15), f"case {row}: bond N"
        if st[row] == OPEN:
            assert N[row] == 0.0 and T[row] == 0.0, f"case {row}: open contact carries force"


def test_coulomb_cap_is_exact_along_a_loading_ramp():
    delta = 0.004
    dut = np.linspace(-0.02, 0.02, 401)
    N, T, st, _ = contact_law_np(delta, 0.0, dut, 0.0, 0, 0.0, 0.0, KN, KT, MU)
    assert np.all(np.abs(T) <= MU * N * (1 + 1e-15)), "Coulomb cone violated"
    sliding = st == SLIP
    assert sliding.any() and (~sliding).any()
    assert np.allclose(np.abs(T[sliding]), MU * KN * delta, rtol=0, atol=1e-16)
    # the switch happens exactly where kt |dut| = mu N
    assert np.all(sliding == (KT * np.abs(dut) > MU * KN * delta))


def test_bond_breaks_at_its_strength_in_each_mode():
    cnf = ctf = 0.1
    # tension: N = kn (delta) crosses -cnf at delta = -cnf/kn
    dc = -cnf / KN
    _, _, st, br = contact_law_np(np.array([dc * 0.999, dc * 1.001]), 0.0, 0.0, 0.0, 1, cnf, ctf, KN, KT, MU)
    assert list(br) == [NO_BREAK, BREAK_TENSION], f"tension breaks {br}"
    # shear at N = kn * 0.001: limit |T| = mu N + ctf
    lim = MU * KN * 0.001 + ctf
    dut = np.array([0.999, 1.001]) * lim / KT
    _, T, st, br = contact_law_np(0.001, 0.0, dut, 0.0, 1, cnf, ctf, KN, KT, MU)
    assert list(br) == [NO_BREAK, BREAK_SHEAR], f"shear breaks {br}"
    assert st[1] == SLIP and abs(T[1]) == pytest.approx(MU * KN * 0.001), "after a shear break friction only"
