"""How the n-link laws stack N samples (an ensemble) in a port, and run a law on them.

A port (or state, or numeric parameter) is a stack of signals, each a block, as
for one sample; with N samples each block holds all N samples:

- a *joint* signal (n entries a sample: q1, e1, zd, F, ...) holds them one sample
  after another, N x n: joint j of sample s at s n + j, as
  :class:`~flexjoint_drake.SlidingController` and the
  :class:`~flexjoint_drake.simulation.DivergenceGuard` read them;
- a *parameter-indexed* signal (theta_hat, theta_r: one entry per base parameter)
  holds each parameter as its own row of N entries, p x N: parameter k of sample s
  at k N + s, as the one-link estimator stacks [theta_hat_1 of every sample,
  theta_hat_2 of every sample] and the guard reads estimates;
- a scalar signal (V, the adaptation flag) is N entries either way.

At n = 1, p = 2 this is the one-link ensembles' layout; at N = 1 it is the plain
per-sample vector. A law runs per sample on the *row* of that sample: the
concatenation of its signals in port order (:meth:`Layout.rows` gathers, and
:meth:`Layout.write` scatters back). Each sample's row goes through the same
code whatever N is: a compiled law is CasADi's serial map of the one-sample
function (the same machine code per column), a numpy law a loop over the rows.
So a sample's trajectory does not depend on the batch it is in.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Layout", "joint_signals", "rows_into"]


class Layout:
    """The signals of one port for ``N`` samples: ``signals`` = sequence of (width, by_sample).

    ``by_sample`` True: a joint signal (N x width, sample-major); False: a
    parameter-indexed one (width x N). ``size`` is the port's length, ``width``
    a row's.
    """

    def __init__(self, signals, N: int):
        self.N = int(N)
        self.parts = []                    # (start in the port, width, by_sample, start in a row)
        at = row = 0
        for width, by_sample in signals:
            self.parts.append((at, int(width), bool(by_sample), row))
            at, row = at + int(width) * self.N, row + int(width)
        self.size, self.width = at, row
        # Joint signals of one width (measurement, state, zd): each sample's row is a
        # transposed view of the (count, N, width) port, copied in one numpy call
        widths = {w for _, w, _, _ in self.parts}
        self._joints = (len(widths) == 1 and all(b for _, _, b, _ in self.parts)
                        and self.N > 1 and self.size > 0)

    def rows(self, x, out=None) -> np.ndarray:
        """(N, width): row s is sample s's vector (its signals concatenated)."""
        N = self.N
        x = np.asarray(x)
        out = np.empty((N, self.width)) if out is None else out
        if N == 1:
            out[0] = x
            return out
        if self._joints:
            w = self.parts[0][1]
            out.reshape(N, -1, w)[:] = x.reshape(-1, N, w).transpose(1, 0, 2)
            return out
        for at, w, by_sample, r in self.parts:
            block = x[at:at + w * N]
            out[:, r:r + w] = block.reshape(N, w) if by_sample else block.reshape(w, N).T
        return out

    def write(self, rows, out) -> None:
        """The inverse of :meth:`rows`: write the (N, width) ``rows`` into the port vector ``out``."""
        N = self.N
        if N == 1:
            out[:] = np.ravel(rows)
            return
        if self._joints:
            w = self.parts[0][1]
            out.reshape(-1, N, w)[:] = rows.reshape(N, -1, w).transpose(1, 0, 2)
            return
        for at, w, by_sample, r in self.parts:
            block = out[at:at + w * N]
            if by_sample:
                block.reshape(N, w)[:] = rows[:, r:r + w]
            else:
                block.reshape(w, N)[:] = rows[:, r:r + w].T

    def vector(self, rows) -> np.ndarray:
        """:meth:`write` into a new vector."""
        out = np.empty(self.size)
        self.write(rows, out)
        return out


def joint_signals(count: int, n: int, N: int) -> Layout:
    """``count`` joint signals of ``n`` entries each (e.g. ``measurement``: 5)."""
    return Layout([(n, True)] * count, N)


def rows_into(law, parts, out_rows) -> None:
    """Run the compiled one-sample ``law`` (:class:`~flexjoint_drake.compile_cache._Compiled`)
    on N rows: ``parts`` in input order, each (N, k) per sample or (k,) shared by all
    samples; the (N, outputs) result into ``out_rows``."""
    law.mapped(out_rows.shape[0]).rows_into(parts, out_rows)
