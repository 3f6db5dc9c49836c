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
cache files when any module that declares kernels or jitable functions (or
this module, or :mod:`._math`) changed since they were written: the modules
found on disk, so the stamp is the same whichever of them a process imported.
A module imported after the first compilation has its jitable functions
registered when its kernels first compile. A numba that cannot compile the kernels
raises on the first ensemble evaluation; a diagram built with
``Backend(..., kernels=False)`` then runs the numpy path.
"""

from __future__ import annotations

import glob
import hashlib
import math
import os
import warnings

import numpy as np

__all__ = ["jitable", "kernel", "compiled", "compile_kernels", "use_kernel", "vector_reader", "parameter_reader", "blocks",
           "c_call"]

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


def c_call(address, arg, res, iw, w):
    """Inside a kernel: call the C function at ``address`` with the signature CasADi's code
    generator gives every function, ``int f(const double **arg, double **res, long long *iw,
    double *w, int mem)`` (``mem`` 0), and return its int. ``arg``, ``res``: addresses of
    arrays of pointers (uint64) to the inputs and outputs; ``iw``, ``w``: addresses of its
    work arrays (:func:`~flexjoint_drake.compile_cache.entry_point` gives the address and the
    sizes). Compiled kernels only (an LLVM call through the pointer, ~10 ns); in Python it
    raises."""
    raise RuntimeError("c_call runs inside compiled kernels only")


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


def _kernel_sources() -> list:
    """The package's modules that declare kernels or jitable functions (or that those call
    through :mod:`._math`), found on disk: the same list whichever of them a process has
    imported, so the cache stamp does not change with the import order."""
    root = os.path.dirname(os.path.abspath(__file__))
    found = []
    for folder, _, files in os.walk(root):
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                with open(path, encoding="utf-8") as f:
                    text = f.read()
                if ("batch.kernel" in text or "batch.jitable" in text
                        or path in (__file__, os.path.join(root, "_math.py"))):
                    found.append((os.path.relpath(path, root), text))
    return sorted(found)


def _fingerprint(numba) -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for name, text in _kernel_sources():
        h.update(name.encode())
        h.update(text.encode())
    return h.hexdigest()


def _drop_stale_caches(numba) -> None:
    """Remove the kernels' numba cache files (those of every module :func:`_kernel_sources`
    lists) if any of those modules changed since they were written."""
    try:
        sources = _kernel_sources()
        stamp = _fingerprint(numba)
    except (OSError, TypeError):  # no source to read: nothing to compare (numba's own stamp)
        return
    root = os.path.dirname(os.path.abspath(__file__))
    dirs: dict = {}
    for name, _ in sources:
        folder, module = os.path.split(os.path.splitext(name)[0])
        dirs.setdefault(os.path.join(root, folder, "__pycache__"), []).append(module)
    stamp_name = "flexjoint_drake_kernels.sha256"
    for d, modules in dirs.items():
        path = os.path.join(d, stamp_name)
        try:
            with open(path) as f:
                if f.read() == stamp:
                    continue
        except OSError:
            pass
        for module in modules:
            for old in glob.glob(os.path.join(d, f"{module}.*.nb[ic]")):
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
    float branches of those functions) and :func:`c_call` (every :func:`jitable` function:
    :func:`_register_jitables`)."""
    from numba import types
    from numba.extending import overload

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

    from numba.extending import intrinsic
    from llvmlite import ir

    @intrinsic
    def _c_call(typingctx, address, arg, res, iw, w):
        def codegen(context, builder, signature, args):
            ptr = ir.IntType(8).as_pointer()
            fnty = ir.FunctionType(ir.IntType(32), [ptr, ptr, ptr, ptr, ir.IntType(32)])
            fn = builder.inttoptr(args[0], fnty.as_pointer())
            return builder.call(fn, [builder.inttoptr(a, ptr) for a in args[1:]]
                                + [ir.Constant(ir.IntType(32), 0)])
        return types.int32(address, arg, res, iw, w), codegen

    @overload(c_call)
    def _c_call_overload(address, arg, res, iw, w):
        if all(isinstance(x, types.Integer) for x in (address, arg, res, iw, w)):
            return lambda address, arg, res, iw, w: _c_call(address, arg, res, iw, w)



def _register_jitables() -> None:
    """Register with numba every :func:`jitable` function not registered yet (a module
    imported after the first compilation adds its own)."""
    from numba.extending import register_jitable
    done = _register_jitables.__dict__.setdefault("done", set())
    for fn in _JITABLE:
        if id(fn) not in done:
            options = {"inline": "always"} if fn in _INLINE else {}
            register_jitable(error_model="numpy", **options)(fn)
            done.add(id(fn))


def _compile() -> None:
    numba = _numba()
    if numba is None:
        raise RuntimeError("kernels need numba (pip install numba); build with "
                           "Backend(..., kernels=False)")
    if not getattr(_compile, "done", False):
        _register(numba)
        _drop_stale_caches(numba)
        _compile.done = True
    _register_jitables()
    for k in _KERNELS:
        if k._compiled is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", numba.NumbaWarning)  # e.g. cache unavailable
                k._compiled = numba.njit(cache=True, error_model="numpy", nogil=True)(k.py_func)
