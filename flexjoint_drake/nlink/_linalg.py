"""solve / inv for float arrays (numpy, unchanged) and for object arrays of CasADi SX.

The n-link math of model.py and case3.py is numpy code; run on object arrays of
SX symbols it records itself as a CasADi expression (nlink/fused.py). numpy's
linalg has no object path, so those calls go through here: float arrays get
exactly np.linalg.solve / inv; SX arrays get CasADi's symbolic solve (QR),
matrix by matrix over leading batch axes.
"""

from __future__ import annotations

import numpy as np

from ..rigid.fast import _matrix

__all__ = ["solve", "inv", "amax"]


def _symbolic(*arrays) -> bool:
    return any(np.asarray(a).dtype == object for a in arrays)


def solve(A, B):
    """np.linalg.solve(A, B): A (..., n, n), B (..., n, k) or (n,) (numpy >= 2 semantics)."""
    if not _symbolic(A, B):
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
    if not _symbolic(A):
        return np.linalg.inv(A)
    return solve(A, np.eye(np.shape(A)[-1]))


def amax(x, axis=0):
    """np.max(x, axis) (SX: CasADi's fmax folded over the axis)."""
    if not _symbolic(x):
        return np.max(x, axis=axis)
    import casadi as ca
    x = np.moveaxis(np.asarray(x, dtype=object), axis, 0)
    out = x[0]
    for row in x[1:]:
        out = np.frompyfunc(ca.fmax, 2, 1)(out, row)
    return out
