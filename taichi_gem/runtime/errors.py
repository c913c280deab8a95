"""The error bits the kernels set, one vocabulary for the cells and the packing generator.

Each cell (of the cell solver's batch, or of the packing generator's) carries an int of these
bits; the host reads them to say why a cell failed (:func:`describe`). Values are powers of
two; a bit means the same wherever it is set.
"""

from __future__ import annotations

__all__ = ["ERR_OVERFLOW", "ERR_NO_MATE", "ERR_LOST_CONTACT", "ERR_NONFINITE",
           "ERR_NOT_CONVERGED", "ERR_KRYLOV", "ERR_STALLED", "ERR_LOOSE", "ERR_ABANDONED",
           "ERR_BIN_OVERFLOW", "NAMES", "describe"]

ERR_OVERFLOW = 1  # a disk has more neighbours than its list holds (M slots; generator: K)
ERR_NO_MATE = 2  # neighbour relation not symmetric (should not happen)
ERR_LOST_CONTACT = 4  # a bonded or loaded contact fell out of the list
ERR_NONFINITE = 8  # NaN or inf in a residual
ERR_NOT_CONVERGED = 16  # equilibrium not reached in max_newton iterations
ERR_KRYLOV = 32  # a tangent solve did not converge
ERR_STALLED = 64  # equilibrium iteration stopped making progress
ERR_LOOSE = 128  # accepted at tol_stall after a stall (not an error: a flag)
ERR_ABANDONED = 256  # left unsolved: more cells of its trial had failed than it may lose (host)
ERR_BIN_OVERFLOW = 512  # a bin of the cell lists holds more disks than its capacity

NAMES = ((ERR_NOT_CONVERGED, "not converged"), (ERR_STALLED, "stalled"),
         (ERR_NONFINITE, "non-finite"), (ERR_KRYLOV, "tangent solve"),
         (ERR_LOST_CONTACT, "lost contact"), (ERR_OVERFLOW, "overflow"),
         (ERR_ABANDONED, "abandoned"), (ERR_NO_MATE, "no mate"), (ERR_LOOSE, "loose"),
         (ERR_BIN_OVERFLOW, "bin overflow"))


def describe(bits: int) -> str:
    """``'not converged|stalled'`` for the set bits of ``bits`` ('none' if none).

    >>> describe(ERR_NOT_CONVERGED | ERR_STALLED)
    'not converged|stalled'
    """
    names = [name for bit, name in NAMES if int(bits) & bit]
    return "|".join(names) if names else "none"
