"""solve / inv / max / where / clip for float arrays (numpy, unchanged) and for object
arrays of CasADi SX.

The n-link math of model.py and case3.py is numpy code; run on object arrays of
SX symbols it records itself as a CasADi expression (nlink/fused.py). numpy's
linalg has no object path, so those calls go through here: float arrays get
exactly np.linalg.solve / inv; SX arrays get CasADi's symbolic solve (QR),
matrix by matrix over leading batch axes; comparisons of SX give SX, so where /
clip / maximum / logic_and / logic_not / greater / less go through CasADi's if_else / fmin /
fmax / logic_and / logic_not.
"""

from __future__ import annotations

import numpy as np

from ..rigid.fast import _matrix

__all__ = ["solve", "inv", "amax", "where", "clip", "maximum", "logic_and", "logic_not", "greater", "less", "symbolic"]


def _is_sx(a) -> bool:
    return type(a).__module__.startswith("casadi")


def symbolic(*arrays) -> bool:
    """Whether any of ``arrays`` holds SX entries (object arrays): the code is being recorded."""
    return any(_is_sx(a) or np.asarray(a).dtype == object for a in arrays)


def _object(a):
    # an array of objects; an SX scalar as a 0-d one (np.asarray would ask it for numbers)
    if _is_sx(a):
        out = np.empty((), dtype=object)
        out[()] = a
        return out
    return np.asarray(a, dtype=object)


def _elementwise(fn, *arrays):
    arrays = np.broadcast_arrays(*(_object(a) for a in arrays))
    out = np.empty(arrays[0].shape, dtype=object)
    for idx in np.ndindex(*out.shape):
        out[idx] = fn(*(a[idx] for a in arrays))
    return out


def where(cond, a, b):
    """np.where(cond, a, b); a symbolic ``cond`` (SX comparisons) through CasADi's if_else."""
    if not symbolic(cond):
        return np.where(cond, a, b)
    import casadi as ca
    return _elementwise(ca.if_else, cond, a, b)


def _pointwise(numpy_fn, sx_fn, doc):
    """``numpy_fn`` on float arrays; on SX entries, ``sx_fn(casadi)`` element by element."""
    def fn(*args):
        if not symbolic(*args):
            return numpy_fn(*args)
        import casadi as ca
        return _elementwise(sx_fn(ca), *args)
    fn.__doc__ = doc
    return fn


clip = _pointwise(np.clip, lambda ca: lambda v, a, b: ca.fmin(ca.fmax(v, a), b),
                  "np.clip(x, lo, hi) = min(max(x, lo), hi) (SX: fmin / fmax).")
maximum = _pointwise(np.maximum, lambda ca: ca.fmax, "np.maximum(a, b) (SX: fmax).")
# numpy's object comparisons would ask SX for a truth value: these compare entry by entry
greater = _pointwise(np.greater, lambda ca: lambda x, y: x > y, "a > b elementwise.")
less = _pointwise(np.less, lambda ca: lambda x, y: x < y, "a < b elementwise.")
logic_and = _pointwise(np.logical_and, lambda ca: ca.logic_and,
                       "np.logical_and(a, b) (SX: logic_and, 1.0 / 0.0).")
logic_not = _pointwise(np.logical_not, lambda ca: ca.logic_not, "np.logical_not(a) (SX: logic_not, 1.0 / 0.0).")


def solve(A, B):
    """np.linalg.solve(A, B): A (..., n, n), B (..., n, k) or (n,) (numpy >= 2 semantics)."""
    if not symbolic(A, B):
        return np.linalg.solve(A, B)
    import casadi as ca
    A, B = np.asarray(A, dtype=object), np.asarray(B, dtype=object)
    if B.ndim == 1:                              # a vector right-hand side
        return solve(A, B[:, None])[..., 0]
    shape = np.broadcast_shapes(A.shape[:-2], B.shape[:-2])
    A, B = np.broadcast_to(A, shape + A.shape[-2:]), np.broadcast_to(B, shape + B.shape[-2:])
    out = np.empty(shape + B.shape[-2:], dtype=object)
    for idx in np.ndindex(*shape):
        X = ca.solve(_matrix(ca, A[idx]), _matrix(ca, B[idx]))
        out[idx] = np.array([[X[i, j] for j in range(X.shape[1])] for i in range(X.shape[0])],
                            dtype=object)
    return out


def inv(A):
    """np.linalg.inv(A) for one matrix A (n, n)."""
    if not symbolic(A):
        return np.linalg.inv(A)
    return solve(A, np.eye(np.shape(A)[-1]))


def amax(x, axis=0):
    """np.max(x, axis) (SX: CasADi's fmax folded over the axis)."""
    if not symbolic(x):
        return np.max(x, axis=axis)
    import casadi as ca
    x = np.moveaxis(np.asarray(x, dtype=object), axis, 0)
    out = x[0]
    for row in x[1:]:
        out = np.frompyfunc(ca.fmax, 2, 1)(out, row)
    return out
