"""taichi-gem: batched granular-element (GEM) unit cells in Taichi for FE2 analysis.

``import taichi_gem`` allocates nothing and does not initialise Taichi; call
:func:`taichi_gem.init` once, at the edge of the program (a command, a test session).
"""

from taichi_gem.runtime.backend import init, runtime_info

__all__ = ["init", "runtime_info"]
__version__ = "0.1.0"
