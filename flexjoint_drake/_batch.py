"""The float fast path of the one-link calcs: port views and compiled per-sample kernels.

Each calc's math is written once, on scalars of any type (``sliding_control``,
``reference_signal``, ... in their modules, with :mod:`._math` dispatching on
the type). An ensemble's calc (N > 1 samples, float64) may instead hand its
port vectors to a *kernel*: a loop over the samples that calls those same
functions on each sample's floats, compiled by numba (``cache=True``, no
fastmath, numpy's error model).

Selection. A system runs its kernels when the
:class:`~flexjoint_drake.backend.Backend` it was built with says ``kernels=True``
(the default where numba is importable, unless ``FLEXJOINT_DRAKE_JIT=0``; see
:meth:`Backend.default`): it stores that flag and passes it to :func:`use_kernel`.
With ``kernels=False``, or for AutoDiffXd / Expression, the calcs run the functions
on numpy arrays or scalars as before.

Equal results: a kernel performs the IEEE operations of the numpy path in the
same order (numba without fastmath does not contract ``a * b + c`` into an
FMA), and its ``math.sin`` / ``math.cos`` call the same libm as numpy's float64
ufuncs and Python's ``math`` on this platform, so kernel, numpy and
single-sample runs agree bitwise; tests/test_ensemble_kernels.py checks it (a platform
where they do not agree fails those tests rather than drifting silently).

numba caches a kernel by its own file's time stamp and does not notice edits
of the functions it calls; :func:`_compile` therefore drops the kernels'
cache files when the source of any compiled function (or of this module)
changed since they were written. A numba that cannot compile the kernels
raises on the first ensemble evaluation; a diagram built with
``Backend(..., kernels=False)`` then runs the numpy path.
"""

from __future__ import annotations

import glob
import hashlib
import inspect
import math
import os
import sys
import warnings

import numpy as np

__all__ = ["jitable", "kernel", "compiled", "compile_kernels", "use_kernel", "vector_reader", "parameter_reader", "blocks"]

_JITABLE: list = []   # scalar functions kernels call (compiled together with them)
_KERNELS: list = []


_INLINE: set = set()


def jitable(fn, inline: bool = False):
    """Mark a scalar function that kernels call (it is compiled for them; returned unchanged).
    ``inline``: numba inlines it into its callers' IR (``inline="always"``), for a function
    whose callers' loops LLVM must see whole to optimise."""
    _JITABLE.append(fn)
    if inline:
        _INLINE.add(fn)
    return fn


class _Kernel:
    """A per-sample loop, compiled by numba on its first call."""

    def __init__(self, fn):
        self.py_func, self._compiled = fn, None
        self.__doc__, self.__name__ = fn.__doc__, fn.__name__

    def __call__(self, *args):
        if self._compiled is None:
            _compile()
        return self._compiled(*args)


def kernel(fn) -> _Kernel:
    """Declare a kernel: ``fn`` loops over the samples (columns) of float arrays."""
    k = _Kernel(fn)
    _KERNELS.append(k)
    return k


def compiled(k: _Kernel):
    """The numba dispatcher of kernel ``k`` (compiled on this call if not yet): for a loop
    that calls a kernel many times (the numpy stepper's fused evaluation), without the
    per-call check of :class:`_Kernel`."""
    if k._compiled is None:
        _compile()
    return k._compiled


def compile_kernels() -> None:
    """Compile (or load from numba's cache) every kernel declared so far."""
    _compile()


def use_kernel(x, count: int, kernels: bool) -> bool:
    """True when a calc given the port vector ``x`` of ``count`` signal blocks runs its kernel:
    an ensemble (more than one entry per block) of float64 entries, and ``kernels`` (the
    system's :attr:`Backend.kernels <flexjoint_drake.backend.Backend.kernels>`)."""
    return kernels and len(x) > count and x.dtype == np.float64


def blocks(x, count: int):
    """View of a port vector as (count, N): one row per signal, one column per sample."""
    return x.reshape(count, -1)


def vector_reader(T):
    """``read(port, context)``: an input port's value, a view for float (no copy), else a copy
    (pydrake cannot reference object arrays)."""
    if T is float:
        return lambda port, context: port.EvalBasicVector(context).get_value()
    return lambda port, context: port.Eval(context)


def parameter_reader(T):
    """``read(context, index)``: a numeric parameter's values, a view for float, else a copy."""
    if T is float:
        return lambda context, index: context.get_numeric_parameter(index).get_value()
    return lambda context, index: context.get_numeric_parameter(index).CopyToVector()


# -- compilation ----------------------------------------------------------------------------

def _numba():
    try:
        import numba
    except ImportError:
        return None
    return numba


def _fingerprint(numba) -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for fn in [*_JITABLE, *(k.py_func for k in _KERNELS)]:
        h.update(inspect.getsource(fn).encode())
    h.update(inspect.getsource(sys.modules[__name__]).encode())
    return h.hexdigest()


def _drop_stale_caches(numba) -> None:
    """Remove the kernels' numba cache files if any compiled function changed since."""
    dirs = {os.path.join(os.path.dirname(inspect.getfile(k.py_func)), "__pycache__")
            for k in _KERNELS}
    try:
        stamp = _fingerprint(numba)
    except (OSError, TypeError):  # no source to read: nothing to compare (numba's own stamp)
        return
    stamp_name = "flexjoint_drake_kernels.sha256"
    for d in dirs:
        path = os.path.join(d, stamp_name)
        try:
            with open(path) as f:
                if f.read() == stamp:
                    continue
        except OSError:
            pass
        for k in _KERNELS:
            module = os.path.splitext(os.path.basename(inspect.getfile(k.py_func)))[0]
            for old in glob.glob(os.path.join(d, f"{module}.{k.py_func.__name__}-*.nb[ic]")):
                try:
                    os.remove(old)
                except OSError:
                    pass
        try:
            os.makedirs(d, exist_ok=True)
            with open(path, "w") as f:
                f.write(stamp)
        except OSError:  # read-only install: numba then caches elsewhere or not at all
            pass


def _register(numba) -> None:
    """Teach numba the scalar functions the kernels call: :mod:`._math`'s for floats (the
    float branches of those functions) and every :func:`jitable` function as it is."""
    from numba import types
    from numba.extending import overload, register_jitable

    from . import _math as m

    def unary(fn, impl):
        @overload(fn, jit_options={"error_model": "numpy"})
        def _ov(x):
            if isinstance(x, types.Float):
                return impl

    unary(m.sin, lambda x: math.sin(x))
    unary(m.cos, lambda x: math.cos(x))
    unary(m.exp, lambda x: math.exp(x))
    unary(m.sqrt, lambda x: math.sqrt(x))
    unary(m.value, lambda x: x)
    unary(m.sat, lambda x: 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x))
    # np.sign's values (NaN stays NaN), which the numpy path gives for float arrays
    unary(m.sign, lambda x: x if x != x else float((x > 0.0) - (x < 0.0)))

    @overload(m.where)
    def _where(cond, a, b):
        if isinstance(cond, types.Boolean):
            return lambda cond, a, b: a if cond else b

    for fn in _JITABLE:
        options = {"inline": "always"} if fn in _INLINE else {}
        register_jitable(error_model="numpy", **options)(fn)


def _compile() -> None:
    numba = _numba()
    if numba is None:
        raise RuntimeError("kernels need numba (pip install numba); build with "
                           "Backend(..., kernels=False)")
    if not getattr(_compile, "done", False):
        _register(numba)
        _drop_stale_caches(numba)
        _compile.done = True
    for k in _KERNELS:
        if k._compiled is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", numba.NumbaWarning)  # e.g. cache unavailable
                k._compiled = numba.njit(cache=True, error_model="numpy", nogil=True)(k.py_func)
