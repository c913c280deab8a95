"""Taichi kernels of the cell solver, over the batch's flat ndarrays: contact forces and
stress, neighbour search, the stiffness operators, Krylov vector algebra, FIRE, state moves."""
