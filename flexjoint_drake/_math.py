"""Elementwise math for every scalar the systems' calcs are given.

Each calc is written once and runs on

* Python floats (one sample, one joint: the fast path of a single run),
* float numpy arrays (a batch of samples over a leading dimension),
* AutoDiffXd scalars or object arrays (scalar conversion, for linearisation
  and automatic differentiation).

The functions below dispatch on the argument's type; arithmetic operators
already work on all of them.
"""

import math

import numpy as np
import pydrake.math as _dm


def sin(x):
    if type(x) is float:
        return math.sin(x)
    if isinstance(x, np.ndarray):
        return np.sin(x)
    return _dm.sin(x)


def cos(x):
    if type(x) is float:
        return math.cos(x)
    if isinstance(x, np.ndarray):
        return np.cos(x)
    return _dm.cos(x)


def exp(x):
    if type(x) is float:
        return math.exp(x)
    if isinstance(x, np.ndarray):
        return np.exp(x)
    return _dm.exp(x)


def sqrt(x):
    if type(x) is float:
        return math.sqrt(x)
    if isinstance(x, np.ndarray):
        return np.sqrt(x)
    return _dm.sqrt(x)


abs = abs  # noqa: A001 - builtin abs calls __abs__ of floats, arrays and AutoDiffXd


def _is_float_array(x) -> bool:
    return isinstance(x, np.ndarray) and x.dtype != object


def value(x):
    """Float value(s) of a float, AutoDiffXd, or array of either."""
    if type(x) is float or _is_float_array(x):
        return x
    if isinstance(x, np.ndarray):
        return np.array([value(xi) for xi in x.ravel()]).reshape(x.shape)
    return x.value() if hasattr(x, "value") else float(x)


def sat(x):
    """Saturation: x clipped to [-1, 1] (derivative 0 where clipped)."""
    if type(x) is float:
        return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
    if _is_float_array(x):
        return np.minimum(np.maximum(x, -1.0), 1.0)
    if isinstance(x, np.ndarray):
        return np.array([sat(xi) for xi in x.ravel()], dtype=object).reshape(x.shape)
    v = value(x)
    return x if -1.0 <= v <= 1.0 else x * 0.0 + (1.0 if v > 0 else -1.0)


def sign(x):
    """Signum: 1, 0 or -1 (derivative 0)."""
    if type(x) is float:
        return float((x > 0.0) - (x < 0.0))
    if _is_float_array(x):
        return np.sign(x)
    if isinstance(x, np.ndarray):
        return np.array([sign(xi) for xi in x.ravel()], dtype=object).reshape(x.shape)
    v = value(x)
    return x * 0.0 + float((v > 0.0) - (v < 0.0))


def where(cond, a, b):
    """``a`` where ``cond`` holds, else ``b`` (cond: bool or bool array)."""
    if isinstance(cond, (bool, np.bool_)):
        return a if cond else b
    return np.where(cond, a, b)


def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a study with seed ``seed`` (a 64-bit integer):
    ``SeedSequence(entropy=seed, spawn_key=(index,))`` reduced to one integer."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, np.uint64)[0])
