"""Kernel launches without Taichi's per-call Python argument handling (CPU backend).

Taichi 1.7's ``Kernel.__call__`` re-derives, at every launch, the compiled instance from
every argument's type (``TaichiCallableTemplateMapper.lookup``), looks the compiled
kernel up again and sets each argument through a chain of Python type tests: ~4 us per
array argument, so ~150 us for ``update_contacts`` with its 33 arrays, whatever the
batch holds. In the small batches of a sub-stepped cell (``cell/compact.py``) that Python
path was a third of the wall time of the full biaxial run (py-spy, 2026-12-18).

:func:`kernel` is ``ti.kernel`` plus a cache: the first call with a given set of
argument *identities* (a Taichi ndarray by its object, a NumPy array by its dtype and
number of dimensions, a template argument by its value) goes through Taichi, which compiles and runs
it; the cache then keeps the compiled kernel and a launch context with every Taichi ndarray
already set (by its host memory, as an external array: the CPU backend passes both the
same way), and later calls with the same identities only set their scalars and NumPy
arrays and launch it. The same compiled code runs on the same data: the same bits
(tested). An entry holding a Taichi ndarray is dropped when that ndarray is collected,
before its memory could be reused.

Only on the CPU backend (and :data:`taichi_gem.runtime.backend.FAST_LAUNCH` switches it off);
elsewhere, for keyword calls, and for arguments the plan does not know, the call goes to
Taichi unchanged. It uses Taichi 1.7's launch internals (``make_launch_context``,
``Program.compile_kernel`` / ``launch_kernel``, ``get_ndarray_data_ptr_as_int``): should
building an entry fail, that kernel goes back to Taichi's path for good, with a warning.
"""

import functools
import warnings
import weakref

import numpy as np
import taichi as ti
from taichi.lang import impl
from taichi.lang._ndarray import Ndarray
from taichi.lang.util import cook_dtype
from taichi.types import ndarray_type, primitive_types, template
from taichi.types.utils import is_signed

from taichi_gem.runtime import backend

MAX_ENTRIES = 32  # per kernel; first in, first out

_ARRAY, _FLOAT, _INT, _UINT, _TEMPLATE = range(5)
_kernels = []  # every FastKernel, for _forget
_watched = set()  # ids of the Taichi ndarrays with a finalizer registered
_state = {"prog": None}


def kernel(fn):
    """``ti.kernel(fn)`` with cached launches (see the module docstring)."""
    return FastKernel(ti.kernel(fn))


def enabled() -> bool:
    """Whether cached launches are in force: on the CPU backend once ``taichi_gem.init``
    ran, unless :data:`backend.FAST_LAUNCH` is False. Never elsewhere (a GPU's launcher
    moves external arrays between host and device)."""
    rt = backend._runtime
    if rt is None or not rt.on_cpu:
        return False
    return backend.FAST_LAUNCH is None or bool(backend.FAST_LAUNCH)


def _forget(aid: int) -> None:
    """Drop every cached entry that holds the (collected) Taichi ndarray ``aid``."""
    _watched.discard(aid)
    for k in _kernels:
        for key in [key for key, e in k.cache.items() if aid in e.ids]:
            del k.cache[key]


class _Entry:
    """One compiled instance with its argument plan and the arrays it was built on."""

    __slots__ = ("ctx", "ckd", "launch", "np_idx", "scal", "ids")


class FastKernel:
    """A Taichi kernel whose repeated launches skip Taichi's Python argument path."""

    def __init__(self, wrapped):
        self.wrapped = wrapped
        self.primal = wrapped._primal
        functools.update_wrapper(self, wrapped)
        self.cache = {}
        self.kinds = []  # per argument: _ARRAY, _FLOAT, _INT, _UINT, _TEMPLATE or None
        for a in self.primal.arguments:
            ann = a.annotation
            if isinstance(ann, template):
                self.kinds.append(_TEMPLATE)
            elif isinstance(ann, ndarray_type.NdarrayType) and ann.dtype is None:
                self.kinds.append(_ARRAY)  # element shapes typed in the annotation: not here
            elif id(ann) in primitive_types.real_type_ids:
                self.kinds.append(_FLOAT)
            elif id(ann) in primitive_types.integer_type_ids:
                self.kinds.append(_INT if is_signed(cook_dtype(ann)) else _UINT)
            else:
                self.kinds.append(None)
        self.usable = None not in self.kinds
        self.n_args = len(self.kinds)
        _kernels.append(self)

    def __call__(self, *args, **kwargs):
        if kwargs or len(args) != self.n_args or not self.usable or not enabled():
            return self.wrapped(*args, **kwargs)
        prog = impl.get_runtime().prog
        if prog is not _state["prog"]:  # a new Taichi program: nothing cached is valid
            for k in _kernels:
                k.cache.clear()
            _state["prog"] = prog
        key = []
        for a, kind in zip(args, self.kinds):
            if kind == _ARRAY:
                if type(a) is np.ndarray:
                    if not a.flags.c_contiguous:
                        return self.wrapped(*args)
                    key.append((a.dtype.num, a.ndim))
                else:
                    key.append(id(a))
            elif kind == _TEMPLATE:
                key.append(a)
        try:
            key = tuple(key)
            e = self.cache.get(key)
        except TypeError:  # an unhashable template argument
            return self.wrapped(*args)
        if e is None:
            self.wrapped(*args)  # compiles if needed, and runs
            try:
                self._store(key, args, prog)
            except Exception as err:  # Taichi internals not as expected: its own path only
                self.usable = False
                warnings.warn(f"taichi_gem.runtime.launch: cached launches off for {self.__name__} "
                              f"({type(err).__name__}: {err})", RuntimeWarning, stacklevel=2)
            return None
        ctx = e.ctx
        for ind, i in e.np_idx:
            a = args[i]
            ctx.set_arg_external_array_with_shape(ind, a.ctypes.data, a.nbytes, a.shape, 0)
        for ind, i, kind in e.scal:
            if kind == _FLOAT:
                ctx.set_arg_float(ind, float(args[i]))
            elif kind == _INT:
                ctx.set_arg_int(ind, int(args[i]))
            else:
                ctx.set_arg_uint(ind, int(args[i]))
        e.launch(e.ckd, ctx)
        return None

    def _store(self, key, args, prog) -> None:
        """Cache the compiled instance of ``args`` (just run by Taichi) under ``key``."""
        if self.primal.return_type is not None or getattr(self.primal, "has_print", False):
            return
        e = _Entry()
        t_kernel = self.primal.compiled_kernels[self.primal.ensure_compiled(*args)]
        e.ckd = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        e.launch = prog.launch_kernel
        e.ctx = t_kernel.make_launch_context()
        e.np_idx, e.scal, ids = [], [], set()
        slot = 0
        for i, (a, kind) in enumerate(zip(args, self.kinds)):
            if kind == _TEMPLATE:
                continue
            ind = (slot,)
            slot += 1
            if kind == _ARRAY:
                if type(a) is np.ndarray:
                    e.np_idx.append((ind, i))
                elif isinstance(a, Ndarray) and a.grad is None:
                    # its host memory, set once: the context is reused as it stands
                    arr = a.arr
                    e.ctx.set_arg_external_array_with_shape(
                        ind, prog.get_ndarray_data_ptr_as_int(arr),
                        arr.nelement() * arr.element_size(), list(a.shape), 0)
                    ids.add(id(a))
                else:
                    return  # another array type: Taichi's path
            else:
                e.scal.append((ind, i, kind))
        e.ids = frozenset(ids)
        for a in args:
            if isinstance(a, Ndarray) and id(a) not in _watched:
                _watched.add(id(a))
                weakref.finalize(a, _forget, id(a))
        if len(self.cache) >= MAX_ENTRIES:
            del self.cache[next(iter(self.cache))]
        self.cache[key] = e
