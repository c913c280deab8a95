"""The periodic cell: the batch of all cells (container), the contact law, the kernels, the
equilibrium Newton solve with its Krylov solvers, FIRE relaxation and the tangent, and the
single-cell strain-path driver behind ``taichi-gem rve``."""
