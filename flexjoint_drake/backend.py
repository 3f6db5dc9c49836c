"""The numeric back end a diagram is built with: which route its calcs take.

A :class:`Backend` names two independent choices:

- ``laws``: how the n-link control laws and regressor products are evaluated:
  ``"compiled"`` (recorded on CasADi SX, generated as C, compiled by the machine's C
  compiler and cached on disk; :mod:`flexjoint_drake.compile_cache`), ``"casadi-vm"``
  (the same recording evaluated by CasADi's SX virtual machine, nothing compiled) or
  ``"numpy"`` (the reference route: the formulas on numpy arrays). All three give the
  same numbers to rounding (tests/test_rigid.py, tests/test_nlink*.py).
- ``kernels``: whether ensemble calcs (N > 1 float samples) and the n-joint sliding law
  run numba-compiled per-sample loops (:mod:`flexjoint_drake._batch`); bitwise the same
  numbers as the numpy route (tests/test_ensemble_kernels.py).

The builders (:func:`~flexjoint_drake.diagram.build_kwan_yeung_diagram`,
:func:`~flexjoint_drake.nlink.build_nlink_diagram`, the ensemble builders) take
``backend=Backend(...)`` and hand it to every system at construction; a system decides
its route once, from that object. ``backend=None`` means :meth:`Backend.default`: the
fastest route available on this machine, where the environment variables
``FLEXJOINT_DRAKE_REGRESSOR`` (``numpy`` | ``casadi`` | ``auto``),
``FLEXJOINT_DRAKE_COMPILE`` (``auto`` | ``never``) and ``FLEXJOINT_DRAKE_JIT`` (``0``
turns kernels off) are read, as defaults only (this module is the one place they are
read).

This module imports nothing from the package (it sits below everything else).
"""

from __future__ import annotations

import functools
import importlib.util
import os
import shutil
from dataclasses import dataclass

__all__ = ["Backend", "LAWS", "find_compiler", "REGRESSOR_ENV", "COMPILE_ENV", "JIT_ENV"]

#: The routes of :attr:`Backend.laws`, fastest first.
LAWS = ("compiled", "casadi-vm", "numpy")

#: The environment variables :meth:`Backend.default` reads (and nothing else does).
REGRESSOR_ENV = "FLEXJOINT_DRAKE_REGRESSOR"
COMPILE_ENV = "FLEXJOINT_DRAKE_COMPILE"
JIT_ENV = "FLEXJOINT_DRAKE_JIT"
_REGRESSOR_CHOICES = ("auto", "numpy", "casadi")
_COMPILE_CHOICES = ("auto", "never")


@functools.lru_cache(maxsize=None)
def _importable(module: str) -> bool:
    """Whether ``module`` can be imported (found on the path; not imported here)."""
    return importlib.util.find_spec(module) is not None


@functools.lru_cache(maxsize=None)
def _which(names: tuple) -> str | None:
    for name in names:
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def find_compiler() -> str | None:
    """The machine's C compiler: ``$CC``, else ``cc``, else ``gcc`` (a path), or None."""
    return _which((os.environ.get("CC"), "cc", "gcc"))


@dataclass(frozen=True)
class Backend:
    """The route of a diagram's calcs (module notes): ``laws`` in :data:`LAWS`, ``kernels``.

    ``compiler``: the C compiler of ``laws="compiled"`` (default :func:`find_compiler`);
    None for the other routes. Construction checks that the route can run here: casadi
    importable for ``compiled`` / ``casadi-vm``, a C compiler for ``compiled``, numba for
    ``kernels=True``.
    """

    laws: str
    kernels: bool = False
    compiler: str | None = None

    def __post_init__(self):
        if self.laws not in LAWS:
            raise ValueError(f"Backend.laws must be one of {LAWS}, got {self.laws!r}")
        if not isinstance(self.kernels, bool):
            raise TypeError(f"Backend.kernels must be True or False, got {self.kernels!r}")
        if self.laws != "numpy" and not _importable("casadi"):
            raise ImportError(f"Backend(laws={self.laws!r}) needs casadi, which is not "
                              "installed (pip install casadi); use laws='numpy'")
        if self.kernels and not _importable("numba"):
            raise ImportError("Backend(kernels=True) needs numba, which is not installed "
                              "(pip install numba); use kernels=False")
        if self.laws == "compiled":
            if self.compiler is None:
                cc = find_compiler()
                if cc is None:
                    raise ValueError("Backend(laws='compiled') needs a C compiler ($CC, cc or "
                                     "gcc); none found: use laws='casadi-vm'")
                object.__setattr__(self, "compiler", cc)
        elif self.compiler is not None:
            raise ValueError(f"Backend.compiler is for laws='compiled', got laws={self.laws!r} "
                             f"with compiler={self.compiler!r}")

    @property
    def casadi(self) -> bool:
        """Whether the laws are recorded on CasADi (``compiled`` or ``casadi-vm``)."""
        return self.laws != "numpy"

    @classmethod
    def default(cls) -> "Backend":
        """The fastest back end available here, within the environment's defaults.

        Laws: ``compiled`` when casadi is importable and a C compiler exists, else
        ``casadi-vm`` when casadi is importable, else ``numpy``;
        ``FLEXJOINT_DRAKE_REGRESSOR=numpy`` selects ``numpy``, ``=casadi`` requires casadi
        (``auto``, the default: whatever is available), ``FLEXJOINT_DRAKE_COMPILE=never``
        stops at ``casadi-vm``. Kernels: when numba is importable, unless
        ``FLEXJOINT_DRAKE_JIT=0``.
        """
        regressor = os.environ.get(REGRESSOR_ENV, "auto")
        if regressor not in _REGRESSOR_CHOICES:
            raise ValueError(f"{REGRESSOR_ENV} must be one of {_REGRESSOR_CHOICES}, "
                             f"got {regressor!r}")
        compile_ = os.environ.get(COMPILE_ENV, "auto")
        if compile_ not in _COMPILE_CHOICES:
            raise ValueError(f"{COMPILE_ENV} must be one of {_COMPILE_CHOICES}, got {compile_!r}")
        if regressor == "casadi" and not _importable("casadi"):
            raise ImportError(f"{REGRESSOR_ENV}=casadi but casadi is not installed "
                              "(pip install casadi)")
        if regressor == "numpy" or not _importable("casadi"):
            laws = "numpy"
        elif compile_ == "auto" and find_compiler() is not None:
            laws = "compiled"
        else:
            laws = "casadi-vm"
        kernels = os.environ.get(JIT_ENV, "1") != "0" and _importable("numba")
        return cls(laws, kernels)

    fastest = default

    def describe(self) -> str:
        """E.g. "compiled CasADi laws (gcc), numba kernels"."""
        laws = {"compiled": f"compiled CasADi laws ({os.path.basename(self.compiler or '')})",
                "casadi-vm": "CasADi virtual-machine laws", "numpy": "numpy laws"}[self.laws]
        return f"{laws}, {'numba kernels' if self.kernels else 'no kernels'}"

    __str__ = describe


def resolve(backend: Backend | None) -> Backend:
    """``backend``, or :meth:`Backend.default` for None (what every builder does)."""
    if backend is None:
        return Backend.default()
    if not isinstance(backend, Backend):
        raise TypeError(f"backend must be a Backend or None, got {type(backend).__name__}")
    return backend
