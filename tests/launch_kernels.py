"""Kernels for tests/test_launch.py (Taichi compiles kernels from files)."""

import taichi as ti

from taichi_gem.runtime.launch import kernel


@kernel
def axpy_k(x: ti.types.ndarray(), y: ti.types.ndarray(), a: float, k: ti.i32,
           serial: ti.template()):
    """y_i += a x_i + k."""
    ti.loop_config(serialize=serial)
    for i in range(x.shape[0]):
        y[i] += a * x[i] + k


@kernel
def scaled_copy(src: ti.types.ndarray(), dst: ti.types.ndarray(), a: float):
    """dst_i = a src_i for i < len(dst) (either may be a NumPy array)."""
    for i in range(dst.shape[0]):
        dst[i] = a * src[i]
