"""Distributions of one uncertain parameter of a study: :class:`Uniform`,
:class:`TruncatedNormal` and :class:`Fixed` (plain frozen data), their dict form
(``study.json``) and the command line's text form (:func:`parse_distribution`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..config import ConfigError, _finite, _positive

__all__ = ["Uniform", "TruncatedNormal", "Fixed", "parse_distribution"]


@dataclass(frozen=True)
class Uniform:
    """Uniform on [lo, hi]; ``None`` bounds are the box's (filled in by :class:`StudySpec`)."""

    lo: float | None = None
    hi: float | None = None

    def resolve(self, name: str, lo: float, hi: float) -> "Uniform":
        a = lo if self.lo is None else _finite(f"{name}: uniform lower bound", self.lo)
        b = hi if self.hi is None else _finite(f"{name}: uniform upper bound", self.hi)
        if not a <= b:
            raise ConfigError(f"{name}: uniform bounds must satisfy lo <= hi, got [{a}, {b}]")
        return Uniform(a, b)

    def support(self) -> tuple[float, float]:
        return (self.lo, self.hi)

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.lo, self.hi))

    def to_dict(self) -> dict:
        return {"kind": "uniform", "lo": self.lo, "hi": self.hi}


@dataclass(frozen=True)
class TruncatedNormal:
    """Gaussian N(mean, std^2) truncated to [lo, hi] (``None``: the box's bound).

    Drawn by rejection (deterministic for a given generator); the truncation
    must keep at least 1e-3 of the probability.
    """

    mean: float
    std: float
    lo: float | None = None
    hi: float | None = None

    def resolve(self, name: str, lo: float, hi: float) -> "TruncatedNormal":
        mean = _finite(f"{name}: normal mean", self.mean)
        std = _positive(f"{name}: normal std", self.std)
        a = lo if self.lo is None else _finite(f"{name}: normal lower bound", self.lo)
        b = hi if self.hi is None else _finite(f"{name}: normal upper bound", self.hi)
        if not a <= b:
            raise ConfigError(f"{name}: truncation bounds must satisfy lo <= hi, got [{a}, {b}]")
        cdf = lambda x: 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))  # noqa: E731
        if cdf(b) - cdf(a) < 1e-3:
            raise ConfigError(
                f"{name}: N({mean}, {std}^2) puts less than 1e-3 of its mass in [{a}, {b}]")
        return TruncatedNormal(mean, std, a, b)

    def support(self) -> tuple[float, float]:
        return (self.lo, self.hi)

    def sample(self, rng: np.random.Generator) -> float:
        while True:  # acceptance >= 1e-3 (checked in resolve)
            x = float(rng.normal(self.mean, self.std))
            if self.lo <= x <= self.hi:
                return x

    def to_dict(self) -> dict:
        return {"kind": "normal", "mean": self.mean, "std": self.std, "lo": self.lo, "hi": self.hi}


@dataclass(frozen=True)
class Fixed:
    """A parameter held at one value in every sample."""

    value: float

    def resolve(self, name: str, lo: float, hi: float) -> "Fixed":
        return Fixed(_finite(f"{name}: fixed value", self.value))

    def support(self) -> tuple[float, float]:
        return (self.value, self.value)

    def sample(self, rng: np.random.Generator) -> float:
        return float(self.value)

    def to_dict(self) -> dict:
        return {"kind": "fixed", "value": self.value}


_KINDS = {"uniform": Uniform, "normal": TruncatedNormal, "fixed": Fixed}


def _distribution_from_dict(d: Mapping) -> Any:
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in _KINDS:
        raise ConfigError(f"distribution kind must be one of {sorted(_KINDS)}, got {kind!r}")
    return _KINDS[kind](**d)


def parse_distribution(text: str):
    """A distribution from the CLI's text form.

    ``uniform`` (the box), ``uniform:LO:HI``, ``normal:MEAN:STD`` (truncated to
    the box), ``normal:MEAN:STD:LO:HI``, ``fixed:VALUE`` or a bare number (fixed).
    """
    parts = text.strip().split(":")
    kind, args = parts[0].lower(), parts[1:]
    try:
        nums = [float(a) for a in args]
        if kind == "uniform" and len(nums) in (0, 2):
            return Uniform(*nums)
        if kind == "normal" and len(nums) in (2, 4):
            return TruncatedNormal(*nums)
        if kind == "fixed" and len(nums) == 1:
            return Fixed(nums[0])
        if not args:
            return Fixed(float(kind))
    except ValueError:
        pass
    raise ConfigError(f"cannot read distribution {text!r}; use uniform, uniform:LO:HI, "
                      "normal:MEAN:STD, normal:MEAN:STD:LO:HI, fixed:VALUE or a number")
