"""Small shared helpers for writing scalar-convertible LeafSystems."""

from __future__ import annotations

import sys

import numpy as np
from pydrake.systems.framework import BasicVector_
from pydrake.systems.scalar_conversion import TemplateSystem


def template_system(name: str, module: str):
    """``TemplateSystem.define(name)`` for a template defined in ``module`` (its ``__name__``).

    Without a scope pydrake finds the defining module with ``inspect.stack()``, which reads
    the source of every frame on the stack: ~7 ms a template, 0.2 s of the package's
    0.54 s import (measured; the study command pays it at every start).
    """
    return TemplateSystem.define(name, scope=sys.modules[module])


def declare_parameter(system, T, values) -> int:
    """Declare a numeric parameter (a vector of floats) and return its index."""
    return system.DeclareNumericParameter(BasicVector_[T](np.asarray(values, dtype=float)))


def unpack(x, count: int):
    """Split a port vector into ``count`` equal blocks.

    With one entry per block (a single sample of a one-joint arm) the blocks
    are Python scalars, which the calcs' arithmetic handles far faster than
    one-element arrays; otherwise they are array views.
    """
    if len(x) == count:
        return x.tolist()
    size = len(x) // count
    return [x[i * size:(i + 1) * size] for i in range(count)]


def pack(parts) -> np.ndarray:
    """Inverse of :func:`unpack`: scalars or equal-length arrays to one vector."""
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(parts)
    return np.array(parts)


def apply_mask(context, index, rates, count: int):
    """``rates`` times an ensemble's 0/1 sample mask (parameter ``index``), repeated over
    ``count`` signal blocks; unchanged when ``index`` is None (no mask declared)."""
    if index is None:
        return rates
    return rates * np.tile(context.get_numeric_parameter(index).CopyToVector(), count)


def freeze_samples(context, index, samples) -> None:
    """Zero the ensemble mask (parameter ``index``) of the given samples."""
    if index is None:
        raise ValueError("freeze needs an ensemble (batch_size > 1)")
    mask = context.get_numeric_parameter(index).CopyToVector()
    mask[list(samples)] = 0.0
    context.get_mutable_numeric_parameter(index).SetFromVector(mask)


def require_fused(system, ok: bool, what: str = "one-link ensemble") -> None:
    """Raise unless ``system`` can hand its law to the numpy stepper's fused evaluation
    (``fused_parameters``, ``fused_law``): a float ensemble (more than one sample) of
    ``what`` (the one-link closed form, or an n-link arm's sliding law without the
    reaching witness) whose backend runs kernels."""
    if not (ok and system.backend.kernels):
        raise ValueError(f"{system.get_name() or type(system).__name__}: fused calcs need a "
                         f"float {what} (batch_size > 1) built with kernels")


def parameters(context, index: int, count: int | None = None) -> list:
    """A numeric parameter's values: a list of scalars, or ``count`` blocks (see unpack)."""
    values = context.get_numeric_parameter(index).CopyToVector()
    return values.tolist() if count is None else unpack(values, count)


def law_attribute(system, name: str):
    """``__getattr__`` of a system whose math is a regressor model's law (``system._impl``):
    the law's attributes and methods (``n``, ``p``, ``reg``, ``signals``, ...)."""
    if name.startswith("__"):
        raise AttributeError(name)
    impl = system.__dict__.get("_impl")
    if impl is None:
        raise AttributeError(f"{type(system).__name__} has no attribute {name!r}")
    return getattr(impl, name)
