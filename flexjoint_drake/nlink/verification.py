"""Finite-difference checks of the n-link closed loop (its systems are float only).

Derived formulas (sigma' = f0 + J0^-1 (...), V' identities, theta_hat'') are
checked by differencing the diagram's own outputs along the diagram's own
time derivatives, which is how tests/test_nlink*.py use these helpers:
x(t +/- h) = x(t) +/- h x'(t) is exact to O(h^2) for smooth signals.
"""

from __future__ import annotations

__all__ = ["rate_along_loop", "port_reader"]


def rate_along_loop(system, context, read, h: float = 1e-6):
    """d/dt read(context) along the closed loop's own derivatives, by central differences.

    ``system`` is an :class:`~flexjoint_drake.nlink.diagram.NLinkDiagram`;
    ``read(context)`` returns an array (e.g. a :func:`port_reader`). Error:
    h^2/6 |read'''| truncation plus eps |read| / h rounding.
    """
    x = context.get_continuous_state_vector().CopyToVector()
    xdot = system.diagram.EvalTimeDerivatives(context).CopyToVector()
    vals = []
    for s in (h, -h):
        c = context.Clone()
        c.SetTime(context.get_time() + s)
        c.SetContinuousState(x + s * xdot)
        vals.append(read(c))
    return (vals[0] - vals[1]) / (2 * h)


def port_reader(system, name: str, port: str):
    """``read(root_context)`` giving a copy of output ``port`` of subsystem ``name`` (e.g. "controller")."""
    sub = getattr(system, name)
    return lambda c: sub.GetOutputPort(port).Eval(sub.GetMyContextFromRoot(c)).copy()
