"""Arithmetic back ends for the Newton-Euler regressor: plain arrays and Taylor jets.

The regressor code in :mod:`.chain` is written once against a small set of
operations. Every product of two quantities that vary with the inputs goes
through an ``ops`` object; everything else (sums, indexing, cumulative sums,
products with constant geometry) is ordinary numpy on arrays whose *leading*
axes are batch axes and whose trailing axes are the math (joints, 3-vectors).

``PLAIN`` (numpy itself) evaluates on float arrays (one sample or a batch) and
on object arrays of ``AutoDiffXd`` (numpy dispatches ``sin``/``cos`` and the
arithmetic to the elements).

:class:`JetOps` evaluates on *Taylor jets*: an array whose extra leading axis
holds the normalised Taylor coefficients ``x_k = x^(k) / k!`` of a quantity
along a curve in time (or along a direction). Linear numpy operations act on
every coefficient alike, so only products and ``sin``/``cos`` need care, and
constants must be added to coefficient 0 alone (``add_const``). This gives
Y, Y', Y'' (or directional derivatives dY/dq . dq) exactly, with no
differencing and no new dependency.
"""

from __future__ import annotations

import math

import numpy as np


class PlainOps:
    """Ordinary numpy arithmetic (float or AutoDiffXd object arrays)."""

    order = 0

    @staticmethod
    def mul(a, b):
        return a * b

    @staticmethod
    def matmul(a, b):
        return a @ b

    @staticmethod
    def einsum(spec, a, b):
        return np.einsum(spec, a, b)

    @staticmethod
    def sin(x):
        return np.sin(x)

    @staticmethod
    def cos(x):
        return np.cos(x)

    @staticmethod
    def add_const(x, c):
        return x + c


PLAIN = PlainOps()


class JetOps:
    """Truncated Taylor arithmetic of a given order (leading axis: coefficients).

    Parameters
    ----------
    order : int
        Highest Taylor coefficient kept (1: first derivatives, 2: second ...).
    """

    def __init__(self, order: int):
        if order < 1:
            raise ValueError(f"jet order must be >= 1, got {order}")
        self.order = order
        pairs = [(i, k - i) for k in range(order + 1) for i in range(k + 1)]
        self._i = np.array([p[0] for p in pairs])
        self._j = np.array([p[1] for p in pairs])
        # The pairs are grouped by k = i + j: coefficient k sums the run starting at _starts[k].
        self._starts = np.array([k * (k + 1) // 2 for k in range(order + 1)])

    def _bilinear(self, f, a, b):
        # The Cauchy sum c_k = sum_{i+j=k} f(a_i, b_j). Small arrays: one call
        # of f on all pairs (i, j) at once and one reduceat over the pair runs
        # (fewer numpy calls; reduceat costs ~1/3 of a tensordot with 0/1
        # weights); large ones: one call per pair on views (no copies).
        if a.size + b.size <= 4096:
            return np.add.reduceat(f(a[self._i], b[self._j]), self._starts, axis=0)
        out = [f(a[0], b[0])]
        for k in range(1, self.order + 1):
            term = f(a[0], b[k])
            for i in range(1, k + 1):
                term = term + f(a[i], b[k - i])
            out.append(term)
        return np.stack(out)

    def mul(self, a, b):
        return self._bilinear(np.multiply, a, b)

    def matmul(self, a, b):
        return self._bilinear(np.matmul, a, b)

    def einsum(self, spec, a, b):
        # The pair axis is one more leading batch axis, which "..." absorbs.
        return self._bilinear(lambda x, y: np.einsum(spec, x, y), a, b)

    def _sincos(self, u):
        # s' = c u', c' = -s u'  =>  k s_k = sum_j j u_j c_{k-j}, k c_k = -sum_j j u_j s_{k-j}.
        s = [np.sin(u[0])]
        c = [np.cos(u[0])]
        for k in range(1, self.order + 1):
            s.append(sum(j * u[j] * c[k - j] for j in range(1, k + 1)) / k)
            c.append(-sum(j * u[j] * s[k - j] for j in range(1, k + 1)) / k)
        return np.stack(s), np.stack(c)

    def sin(self, u):
        return self._sincos(u)[0]

    def cos(self, u):
        return self._sincos(u)[1]

    @staticmethod
    def add_const(x, c):
        y = np.array(x, copy=True)
        y[0] = y[0] + c
        return y


def to_taylor(derivatives):
    """Derivative stack [x, x', x'', ...] (leading axis) to Taylor coefficients x^(k)/k!."""
    d = np.asarray(derivatives)
    f = np.array([1.0 / math.factorial(k) for k in range(d.shape[0])])
    return d * f.reshape((-1,) + (1,) * (d.ndim - 1))


def from_taylor(coefficients):
    """Inverse of :func:`to_taylor`."""
    c = np.asarray(coefficients)
    f = np.array([float(math.factorial(k)) for k in range(c.shape[0])])
    return c * f.reshape((-1,) + (1,) * (c.ndim - 1))
