"""Small cells for the tests (no I/O, deterministic)."""

import numpy as np

from taichi_gem.packing.disks import Packing, hexagonal_packing


def jammed_hex(nx=6, ny=6, seed=0, spread=0.005, swell=0.01, jitter=5e-4):
    """Disordered, prestressed cell: hex sites, random radii all overlapping, small jitter.

    Out of balance as built (the solver must equilibrate it); every contact is pressed,
    so the cell is rigid (coordination 6).
    """
    rng = np.random.default_rng(seed)
    p = hexagonal_packing(nx, ny, 0.5)
    r = p.r * (1.0 + swell + spread * rng.random(p.n))
    x = p.x + jitter * rng.standard_normal(p.x.shape)
    return Packing(x, r, p.cell)


def brute_force_contacts(x, r, H, kn):
    """O(N^2) overlap search over the 3x3 images: (i, j, l, N) for every pressed pair, i<=j."""
    n = len(r)
    Hinv = np.linalg.inv(H)
    out = []
    for i in range(n):
        for j in range(i, n):
            for kx in (-1, 0, 1):
                for ky in (-1, 0, 1):
                    if i == j and (kx, ky) <= (0, 0):
                        continue
                    l = x[j] - x[i]
                    # nearest image along H, then the 3x3 shifts around it
                    base = np.round(Hinv @ l)
                    l = l - H @ base + H @ np.array([kx, ky])
                    d = np.linalg.norm(l)
                    delta = r[i] + r[j] - d
                    if delta > 0:
                        out.append((i, j, l, kn * delta))
    return out
