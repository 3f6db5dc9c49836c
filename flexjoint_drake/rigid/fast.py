"""Optional CasADi back end: the regressor at one sample through CasADi's SX virtual machine.

Why. One sample of the n-link closed loop needs Y, its Taylor jets and
products at a handful of points. In numpy that is ~100 array operations per
regressor call on arrays of a few dozen numbers, i.e. 0.15-0.5 ms of call
overhead whatever the arithmetic (see :mod:`.regressor`). The same numpy code
(:mod:`.chain`, :mod:`.jet`) also runs on object arrays of CasADi ``SX``
scalars: run once on symbols, it records the expression graph, and CasADi's
SX virtual machine then evaluates it in C++ (no code generation, no C
compiler). Products with the constant geometry's zeros and ones are folded
while recording, so the graph is much smaller than numpy's work.

Measured (2 shared cores, casadi 3.8.2; ``python benchmarks/nlink.py`` and
tests/test_rigid.py): the reference bundle of
:func:`flexjoint_drake.nlink.model.reference_regressors` is ~950 SX
instructions on the planar 2-link arm (~2 us a call through the buffer,
~9 us with the numpy unpacking) and ~58k on chain7 (~0.18 ms; ~0.26 ms
unpacked), against ~0.4 ms and ~1.5 ms in numpy; Y^T r costs ~3 / ~9 us.
Recording takes ~0.6 s (2-link) and ~3.5 s (chain7) on the first
single-sample call, once per regressor (it is dropped when pickling).

Compilation. When the machine has a C compiler (``$CC``, ``cc`` or ``gcc``), each
recorded function is also generated as C, compiled once (``-O2 -march=native``,
see ``_CFLAGS``) and loaded with ``casadi.external``; the library is cached under
``$FLEXJOINT_DRAKE_CACHE`` (default ~/.cache/flexjoint_drake), keyed by the
chain's geometry, the recording code in memory (:func:`source_hash`), CasADi's
version, the compiler and the CPU, so later processes load it at once with no
recording. Measured on chain7 (at -O1): the 58k-instruction reference bundle
runs in 21 us instead of 168 us and compiles in ~6 s. ``FLEXJOINT_DRAKE_COMPILE=never``
(or :func:`set_compile`) keeps the virtual machine; a failed compilation warns
and falls back to it. Libraries not loaded for :data:`PRUNE_AFTER_DAYS` are
removed when another is compiled (``flexjoint-drake cache`` shows, prunes or
clears the cache).

The n-link control laws recorded on these building blocks live in
:mod:`flexjoint_drake.nlink.fused`.

Selection. ``FLEXJOINT_DRAKE_REGRESSOR`` = ``numpy`` (never), ``casadi``
(always; error if CasADi is missing) or ``auto`` (default: CasADi when it is
importable), read at import. :func:`set_backend` overrides it in-process. numpy stays
the reference path; both give the same numbers to rounding
(tests/test_rigid.py, tests/test_nlink.py).

CasADi is optional (``pip install casadi``, ~280 MB installed, 93 MB wheel).
"""

from __future__ import annotations

import hashlib
import inspect
import os
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from .chain import _Terms
from .jet import PLAIN, JetOps, from_taylor, to_taylor

_BACKENDS = ("auto", "numpy", "casadi")
_override: str | None = None
_GENERATION = [0]   # counts back-end changes (LawCache looks its law up again)
#: Read once, at import (the check runs several times per evaluation).
_ENV = os.environ.get("FLEXJOINT_DRAKE_REGRESSOR", "auto")


def set_backend(name: str | None) -> None:
    """``numpy``, ``casadi``, ``auto``, or None (back to ``FLEXJOINT_DRAKE_REGRESSOR``)."""
    global _override
    if name is not None and name not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {name!r}")
    _override = name
    _GENERATION[0] += 1


def backend() -> str:
    """The back end in force: :func:`set_backend`'s, else ``FLEXJOINT_DRAKE_REGRESSOR``'s."""
    name = _override or _ENV
    if name not in _BACKENDS:
        raise ValueError(f"FLEXJOINT_DRAKE_REGRESSOR must be one of {_BACKENDS}, got {name!r}")
    return name


_AVAILABLE: bool | None = None


def casadi_available() -> bool:
    global _AVAILABLE
    if _AVAILABLE is None:
        try:
            import casadi  # noqa: F401
            _AVAILABLE = True
        except ImportError:
            _AVAILABLE = False
    return _AVAILABLE


def use_casadi(reg) -> bool:
    """Whether ``reg``'s per-sample products go through CasADi now."""
    name = backend()
    if name == "numpy":
        return False
    if name == "casadi":
        if not casadi_available():
            raise ImportError("FLEXJOINT_DRAKE_REGRESSOR=casadi but casadi is not installed "
                              "(pip install casadi)")
        return True
    return casadi_available()


def _symbols(ca, name, shape):
    sym = ca.SX.sym(name, int(np.prod(shape)))
    arr = np.empty(int(np.prod(shape)), dtype=object)
    for i in range(arr.size):
        arr[i] = sym[i]
    return sym, arr.reshape(shape)


def _column(ca, arr):
    return ca.vertcat(*[ca.SX(x) if not isinstance(x, ca.SX) else x for x in np.ravel(arr)])


_COMPILE_CHOICES = ("auto", "never")
#: ``auto`` (default): compile the recorded functions to C with the machine's C compiler
#: (``$CC``, else ``cc``/``gcc``) when there is one, cached on disk; ``never``: CasADi's
#: SX virtual machine only. Read at import; :func:`set_compile` overrides it in-process.
_COMPILE_ENV = os.environ.get("FLEXJOINT_DRAKE_COMPILE", "auto")
_compile_override: str | None = None
#: -O2 -march=native (the library is built for, and cached per, this machine's CPU):
#: chain7's controller 43 us against 53 us at -O1, Case 3's 86 against 143 us, for ~25 %
#: more compile time (96 vs 77 s for all of chain7's laws; measured, benchmarks/nlink.py).
#: -O1 alone or -march=native with -O1 gain little. A compiler that refuses -march=native
#: builds with _PORTABLE_CFLAGS.
_CFLAGS = ("-O2", "-march=native", "-fPIC", "-shared")
_PORTABLE_CFLAGS = ("-O1", "-fPIC", "-shared")


def _cpu() -> str:
    """This machine's processor (model and instruction-set flags): part of every cache key,
    since -march=native code may not run on another CPU sharing the cache."""
    key = _cpu.__dict__.get("key")
    if key is None:
        import platform
        text = platform.machine() + platform.processor()
        try:
            with open("/proc/cpuinfo") as f:
                seen = set()
                for line in f:
                    name = line.split(":", 1)[0].strip()
                    if name in ("model name", "flags", "Features", "CPU part") and name not in seen:
                        seen.add(name)
                        text += line
        except OSError:
            pass
        key = _cpu.key = hashlib.sha256(text.encode()).hexdigest()
    return key


def set_compile(choice: str | None) -> None:
    """``auto``, ``never``, or None (back to ``FLEXJOINT_DRAKE_COMPILE``)."""
    global _compile_override
    if choice is not None and choice not in _COMPILE_CHOICES:
        raise ValueError(f"compile must be one of {_COMPILE_CHOICES}, got {choice!r}")
    _compile_override = choice
    _GENERATION[0] += 1


def _compiler() -> str | None:
    choice = _compile_override or _COMPILE_ENV
    if choice not in _COMPILE_CHOICES:
        raise ValueError(f"FLEXJOINT_DRAKE_COMPILE must be one of {_COMPILE_CHOICES}, got {choice!r}")
    if choice == "never":
        return None
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> Path:
    """Where compiled functions are kept: ``$FLEXJOINT_DRAKE_CACHE``, else ~/.cache/flexjoint_drake."""
    root = os.environ.get("FLEXJOINT_DRAKE_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "flexjoint_drake"


#: name -> seconds spent compiling in this process (0 for a cache hit), for benchmarks/notes.
COMPILE_TIMES: dict = {}

#: A compiled library not loaded for this many days is removed when another is compiled
#: (every load marks its file as used): editing the recording code or using many arms
#: leaves libraries no key names any more.
PRUNE_AFTER_DAYS = 30.0


def cache_info() -> dict:
    """The compile cache: ``dir``, ``files`` (count of libraries), ``bytes``, ``oldest_days``
    (since the least recently used library was last loaded)."""
    d = cache_dir()
    libs = sorted(d.glob("*.so")) if d.is_dir() else []
    stats = [f.stat() for f in libs]
    now = time.time()
    return {"dir": str(d), "files": len(libs), "bytes": sum(st.st_size for st in stats),
            "oldest_days": max(((now - st.st_mtime) / 86400.0 for st in stats), default=0.0)}


def prune_cache(older_than_days: float = PRUNE_AFTER_DAYS) -> int:
    """Remove the cached libraries not loaded for ``older_than_days`` (0: all of them);
    returns how many were removed. Libraries that are in use stay valid (they are mapped)."""
    if not older_than_days >= 0.0:
        raise ValueError(f"older_than_days must be >= 0, got {older_than_days}")
    d = cache_dir()
    if not d.is_dir():
        return 0
    limit = time.time() - older_than_days * 86400.0
    removed = 0
    for f in d.glob("*.so"):
        try:
            if older_than_days == 0.0 or f.stat().st_mtime < limit:
                f.unlink()
                removed += 1
        except OSError:             # removed by another process meanwhile
            pass
    return removed

def _stable(x) -> str:
    # repr of plain values; other objects by their type alone (their repr may hold a
    # memory address, which would make the key differ from process to process)
    if x is None or isinstance(x, (bool, int, float, complex, str, bytes)):
        return repr(x)
    if isinstance(x, (tuple, list, frozenset, set)):
        items = sorted(map(_stable, x)) if isinstance(x, (frozenset, set)) else map(_stable, x)
        return f"{type(x).__name__}({', '.join(items)})"
    if isinstance(x, dict):
        return "dict(" + ", ".join(f"{_stable(k)}: {_stable(v)}" for k, v in x.items()) + ")"
    return f"<{type(x).__module__}.{type(x).__qualname__}>"


def _hash_code(h, code) -> None:
    # The compiled code itself (bytecode, names, constants, nested code), not its file or
    # line numbers: editing other parts of a module, or moving a function, keeps the key.
    h.update(code.co_code)
    h.update(repr((code.co_names, code.co_varnames, code.co_freevars)).encode())
    for c in code.co_consts:
        if hasattr(c, "co_code"):
            _hash_code(h, c)
        else:
            h.update(_stable(c).encode())


def _hash_function(h, fn) -> None:
    fn = inspect.unwrap(getattr(fn, "__func__", fn))
    h.update(fn.__qualname__.encode())
    _hash_code(h, fn.__code__)
    h.update(_stable(fn.__defaults__).encode())
    h.update(_stable(fn.__kwdefaults__).encode())


def source_hash(functions=(), modules=()) -> str:
    """sha256 of the code in memory of ``functions``, and of ``modules``' functions, their
    classes' methods (LeafSystems and classes marked ``system_glue = True``, a system's law
    object, excepted: calcs are glue, not recorded math) and their
    numeric / string constants: the part of a cache key that changes when the recording
    code or the formulas it runs change (their docstrings are constants of their code, so
    those count too), and not when a system's calc or the layout of the file does."""
    from pydrake.systems.framework import LeafSystem
    h = hashlib.sha256()
    for fn in functions:
        _hash_function(h, fn)
    for module in modules:
        for name, obj in sorted(vars(module).items()):
            if getattr(obj, "__module__", None) != module.__name__:
                if isinstance(obj, (int, float, str, tuple)) and not name.startswith("__"):
                    h.update(f"{name}={_stable(obj)}".encode())
                continue
            if inspect.isfunction(obj):
                _hash_function(h, obj)
            elif (inspect.isclass(obj) and not issubclass(obj, LeafSystem)
                  and not vars(obj).get("system_glue", False)):
                for _, member in sorted(vars(obj).items()):
                    member = getattr(member, "__func__", getattr(member, "fget", member))
                    if inspect.isfunction(member):
                        _hash_function(h, member)
    return h.hexdigest()


def _sources() -> str:
    # The recording code of this module (the SX helpers, the blocks and bundles) and the
    # math it runs (chain.py, jet.py): a change to any changes every cache key.
    key = _sources.__dict__.get("key")
    if key is None:
        from . import chain, jet
        methods = [f for name, f in vars(CasadiRegressor).items()
                   if name.startswith("_record_") or name.endswith("_bundle")]
        key = _sources.key = source_hash(
            [_symbols, _column, _cse, _matrix, _elements, unpack_craig, _weightless, *methods],
            [chain, jet])
    return key


def _library(name: str, key: str) -> Path | None:
    """The cache path of ``name``'s compiled library for ``key`` (None: compilation off)."""
    import casadi as ca
    cc = _compiler()
    if cc is None:
        return None
    full = hashlib.sha256(" ".join((key, cc, *_CFLAGS, ca.__version__, _cpu())).encode()).hexdigest()[:20]
    return cache_dir() / f"{name}-{full}.so"


def compiled(function, lib: Path | None = None):
    """``function`` compiled to C by the machine's compiler, loaded from ``lib``.

    ``lib`` None: cached under the hash of the generated source. Returns ``function``
    itself when compilation is off or fails (a warning; the virtual machine gives the
    same numbers, tests/test_nlink_fused.py).
    """
    import casadi as ca
    name = function.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(function)
    code = gen.dump().encode()
    if lib is None:
        lib = _library(name, hashlib.sha256(code).hexdigest())
        if lib is None:
            return function
    cc = _compiler()
    start = time.perf_counter()
    if not lib.exists():
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_bytes(code)
            try:
                lib.parent.mkdir(parents=True, exist_ok=True)
                part = lib.with_suffix(f".{os.getpid()}.part")
                try:
                    subprocess.run([cc, *_CFLAGS, str(src), "-o", str(part)], check=True,
                                   capture_output=True, timeout=900)
                except subprocess.CalledProcessError:      # e.g. no -march=native here
                    subprocess.run([cc, *_PORTABLE_CFLAGS, str(src), "-o", str(part)],
                                   check=True, capture_output=True, timeout=900)
                os.replace(part, lib)   # atomic: concurrent processes see all or nothing
                prune_cache()
            except (OSError, subprocess.SubprocessError) as exc:
                warnings.warn(f"flexjoint_drake: compiling {name} with {cc} failed ({exc}); "
                              "using CasADi's virtual machine", RuntimeWarning, stacklevel=2)
                return function
    COMPILE_TIMES[name] = COMPILE_TIMES.get(name, 0.0) + time.perf_counter() - start
    loaded = _load(ca, name, lib)
    return function if loaded is None else loaded


def _load(ca, name, lib):
    """The compiled ``name`` from ``lib``, or None (with a warning) when it does not load
    (a damaged or foreign file): the file is removed so that the next use compiles anew."""
    try:
        function = ca.external(name, str(lib))
        try:
            os.utime(lib)           # marks it as used (prune_cache removes the unused)
        except OSError:             # a read-only cache: it is simply never pruned
            pass
        return function
    except RuntimeError as exc:
        warnings.warn(f"flexjoint_drake: could not load {lib} ({str(exc).splitlines()[0]}); "
                      "removed it, recording again", RuntimeWarning, stacklevel=3)
        lib.unlink(missing_ok=True)
        return None


class _Compiled:
    """A CasADi Function evaluated through a preallocated buffer (zero-copy in and out).

    ``Function.buffer`` skips the Python <-> DM conversions of ``f(x)`` (~5-20 us a
    call). The buffers are shared, so a lock makes concurrent calls (threads) safe.
    """

    def __init__(self, function):
        self.function = function
        self._in = np.zeros(function.nnz_in(0))
        self._out = np.zeros(function.nnz_out(0))
        self._buf, self._trigger = function.buffer()
        self._buf.set_arg(0, memoryview(self._in))
        self._buf.set_res(0, memoryview(self._out))
        self._lock = threading.Lock()

    def __call__(self, x):
        with self._lock:
            self._in[:] = x
            self._trigger()
            return self._out.copy()

    def into(self, parts, out) -> None:
        """Evaluate on the concatenation of ``parts`` (vectors, in input order) and write the
        result into ``out`` (e.g. a Drake output's ``get_mutable_value()``): no intermediate
        arrays, for the calcs that run every derivative evaluation."""
        with self._lock:
            x, at = self._in, 0
            for part in parts:
                k = len(part)
                x[at:at + k] = part
                at += k
            if at != len(x):
                raise ValueError(f"{self.function.name()}: got {at} inputs, needs {len(x)}")
            self._trigger()
            out[:] = self._out


class LawCache:
    """A system's compiled law for the regressor ``reg``, looked up again only when the back
    end changes (:func:`set_backend`, :func:`set_compile`).

    ``get()`` returns ``make(for_regressor(reg))`` (a :class:`_Compiled`), or None for the
    numpy route (no CasADi, or ``make`` returns None): a calc that runs every derivative
    evaluation then pays one integer comparison.
    """

    def __init__(self, reg, make):
        self._reg, self._make, self._generation, self._law = reg, make, -1, None

    def get(self):
        if self._generation != _GENERATION[0]:
            cr = for_regressor(self._reg)
            self._law = None if cr is None else self._make(cr)
            self._generation = _GENERATION[0]
        return self._law


def _matrix(ca, arr):
    """An object array (r, c) of SX entries as an SX matrix."""
    out = ca.SX(*arr.shape)
    for i in range(arr.shape[0]):
        for k in range(arr.shape[1]):
            out[i, k] = arr[i, k]
    return out


def _elements(sx) -> np.ndarray:
    """The entries of an SX column as an object array (for numpy-style formulas)."""
    return np.array([sx[i] for i in range(sx.numel())], dtype=object)


def _fingerprint(reg) -> str:
    """What the recorded functions depend on: the chain's geometry and the base-parameter
    columns (not its inertial parameters, which enter as symbols)."""
    c = reg.chain
    h = hashlib.sha256()
    for x in (c.parent_R, c.parent_p, c.axes, c.body_joint, c.body_R, c.body_p, c.gravity,
              reg.independent):
        h.update(np.ascontiguousarray(x).tobytes())
        h.update(str(np.shape(x)).encode())
    return h.hexdigest()


class CasadiRegressor:
    """The per-sample products of a :class:`~.regressor.Regressor`, recorded as SX functions.

    Built lazily by :func:`for_regressor`. Each bundle is recorded on first use, unless
    its compiled library is in the cache (its key: the chain's geometry, the recording
    code, CasADi's version and the compiler; see :func:`_library`), which then loads at
    once. ``record_time`` [s]: the recording done in this process.
    """

    def __init__(self, reg):
        import casadi as ca
        self._ca = ca
        self.n, self.p = reg.n, reg.n_theta
        self._chain, self._idx, self._lumped = reg.chain, reg.independent, reg.lumped_from_theta
        self._key = _fingerprint(reg) + _sources()
        self._blocks = {}
        self._compiled = {}
        self.record_time = 0.0

    # ---- the SX building blocks, recorded once on first use; the bundles call them ----
    def _block(self, name):
        f = self._blocks.get(name)
        if f is None:
            f = getattr(self, f"_record_{name}")(self._ca)
            self._blocks[name] = f
        return f

    def _record_Y(self, ca, chain=None):      # [q, q', v, a] -> Y (n p)
        xs, x = _symbols(ca, "x", (4, self.n))
        Y = _Terms(self._chain if chain is None else chain, *x, PLAIN).regressor()[..., self._idx]
        return ca.Function("Y", [xs], [_column(ca, Y)])

    def _record_J(self, ca):         # order-2 derivative stacks (4, 3, n) -> Y, Y', Y'' (3 n p)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Yjet", [js], [_column(ca, from_taylor(t.regressor()[..., self._idx]))])

    def _record_tau(self, ca, chain=None):    # [q, q', v, a, theta] -> Y theta (n)
        xs, x = _symbols(ca, "x", (4, self.n))
        ths, th = _symbols(ca, "th", (self.p,))
        tau = _Terms(self._chain if chain is None else chain, *x, PLAIN).times(self._lumped(th))
        return ca.Function("Ytheta", [ca.vertcat(xs, ths)], [_column(ca, tau)])

    # The *_free blocks: the chain without gravity, so Y(q, w, v, a) - Y(q, 0, 0, 0) (D a +
    # C(q, w) v) in one evaluation, e.g. the mass columns Y(q, 0, 0, e_k) - Y(q, 0, 0, 0)
    # with no G to compute and subtract (nlink/fused.py's Case 3 laws).
    def _record_Y_free(self, ca):    # [q, q', v, a] -> Y without gravity (n p)
        return self._record_Y(ca, _weightless(self._chain))

    def _record_tau_free(self, ca):  # [q, q', v, a, theta] -> Y theta without gravity (n)
        return self._record_tau(ca, _weightless(self._chain))

    def _record_tauJ_free(self, ca):  # [stacks (4, 3, n), theta] -> the jet of Y theta without gravity
        return self._record_tauJ(ca, _weightless(self._chain))

    def _record_tauJ(self, ca, chain=None):   # [stacks (4, 3, n), theta] -> (Y theta)^(0..2) (3 n)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        ths, th = _symbols(ca, "th", (self.p,))
        t = _Terms(self._chain if chain is None else chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Ythetajet", [ca.vertcat(js, ths)],
                           [_column(ca, from_taylor(t.times(self._lumped(th))))])

    def _record_tauJt(self, ca):     # [stacks (4, 3, n), theta stack (3, p)] -> (Y theta)^(0..2) (3 n)
        js, jx = _symbols(ca, "j", (4, 3, self.n))
        ths, th = _symbols(ca, "th", (3, self.p))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(2))
        return ca.Function("Ythetajetjet", [ca.vertcat(js, ths)],
                           [_column(ca, from_taylor(t.times_jet(self._lumped(to_taylor(th)))))])

    def _record_yt(self, ca):        # [q, q', v, a, r] -> Y^T r (p)
        xs, x = _symbols(ca, "x", (4, self.n))
        rs, r = _symbols(ca, "r", (self.n,))
        yt = _Terms(self._chain, *x, PLAIN).transpose_times(r)[..., self._idx]
        return ca.Function("YTr", [ca.vertcat(xs, rs)], [_column(ca, yt)])

    def _record_ytJ(self, ca):       # [stacks (4, 2, n), r, r'] -> Y^T r, (Y^T r)' (2 p)
        js, jx = _symbols(ca, "j", (4, 2, self.n))
        rs, r = _symbols(ca, "r", (2, self.n))
        t = _Terms(self._chain, *(to_taylor(s) for s in jx), JetOps(1))
        yt = from_taylor(t.transpose_times(to_taylor(r))[..., self._idx])
        return ca.Function("YTrjet", [ca.vertcat(js, rs)], [_column(ca, yt)])

    @property
    def _Y(self):
        return self._block("Y")

    @property
    def _J(self):
        return self._block("J")

    @property
    def _tau(self):
        return self._block("tau")

    @property
    def _yt(self):
        return self._block("yt")

    def block(self, name):
        """A recorded SX building block for other modules' functions (:meth:`function`):
        ``Y``, ``J``, ``tau``, ``tauJ``, ``tauJt`` (theta a jet too), ``yt``, ``ytJ`` (see the
        ``_record_*`` methods), and ``Y_free``, ``tau_free``, ``tauJ_free``: ``Y``, ``tau``,
        ``tauJ`` with gravity 0 (Y(q, w, v, a) - Y(q, 0, 0, 0) in one evaluation)."""
        return self._block(name)

    def function(self, name: str, build, source: str = "") -> "_Compiled":
        """The function ``name`` recorded by ``build(self, casadi)`` (a ``casadi.Function``),
        compiled and cached as the bundles here are; ``source``: a hash of the code that
        records it (part of the cache key, with this regressor's)."""
        return self._get(name, build, source)

    def _get(self, name, build=None, source=""):
        c = self._compiled.get(name)
        if c is None:
            ca = self._ca
            lib = _library(name, self._key + source)
            function = _load(ca, name, lib) if lib is not None and lib.exists() else None
            if function is None:
                start = time.perf_counter()
                if build is not None:
                    function = build(self, ca)
                else:
                    function = getattr(self, f"_{name}_bundle")(ca)
                if function.name() != name:         # the library's symbol is the bundle's name
                    xs = function.sx_in()
                    function = ca.Function(name, xs, function.call(xs))
                self.record_time += time.perf_counter() - start
                if lib is not None:
                    function = compiled(function, lib)
            c = _Compiled(function)
            self._compiled[name] = c
        return c

    @property
    def reference(self):
        return self._get("reference")

    @property
    def plant(self):
        return self._get("plant")

    def _transpose_bundle(self, ca):
        return self._yt

    def _plain_bundle(self, ca):
        return self._Y

    def _jet2_bundle(self, ca):
        return self._J

    def _mass_bias_bundle(self, ca):
        # Inputs [q, q']; outputs Y at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n = self.n
        s = ca.SX.sym("s", 2 * n)
        q, qd = s[:n], s[n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._Y(ca.vertcat(q, w, vv, aa)) for w, vv, aa in pts]))
        return ca.Function("mass_bias", [s], [out])

    def _reference_bundle(self, ca):
        # Inputs [q, q', q'', v, a, a', a''(j = 0)]; outputs, n p each, in the order
        # Yg, Y(q, 0, 0, e_k) (k = 1..n), Y(q, e_i, v, 0) (i = 1..n), jet of the Yb
        # point (3 rows), jet of the Step 1 point (3 rows) (see model.reference_regressors).
        n = self.n
        s = ca.SX.sym("s", 7 * n)
        q, qd, qdd, v, a, ad, add0 = (s[i * n:(i + 1) * n] for i in range(7))
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        outs = [self._Y(ca.vertcat(q, zero, zero, zero))]
        outs += [self._Y(ca.vertcat(q, zero, zero, eye[:, k])) for k in range(n)]
        outs += [self._Y(ca.vertcat(q, eye[:, i], v, zero)) for i in range(n)]
        qj = ca.vertcat(q, qd, qdd)
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, qdd, zero, zero)))
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, v, a, ad, a, ad, add0)))
        out = _cse(ca, ca.vertcat(*outs))
        return ca.Function("reference", [s], [out])

    def _plant_bundle(self, ca):
        # Inputs [q, q', theta]; outputs Y theta at (q, 0, 0, 0), (q, 0, 0, e_k), (q, q', q', 0).
        n, p = self.n, self.p
        s = ca.SX.sym("s", 2 * n + p)
        q, qd, th = s[:n], s[n:2 * n], s[2 * n:]
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        pts = ([(zero, zero, zero)] + [(zero, zero, eye[:, k]) for k in range(n)]
               + [(qd, qd, zero)])
        out = _cse(ca, ca.vertcat(*[self._tau(ca.vertcat(q, w, vv, aa, th)) for w, vv, aa in pts]))
        return ca.Function("plant", [s], [out])

    def _craig_bundle(self, ca):
        # Inputs [q, q', q'', a_c, a_c', a_c''(j = 0)]; outputs, n p each, in the order
        # jet of G (3 rows), jets of Y(q, 0, 0, e_k) (k = 1..n, 3 rows each), jet of the
        # Y1m point (3), jet of the Yc point (3), Y(q, e_k, q', 0) and Y(q, q', e_k, 0)
        # (k = 1..n) (see nlink.case3.craig_regressors).
        n = self.n
        s = ca.SX.sym("s", 6 * n)
        q, qd, qdd, ac, acd, acdd0 = (s[i * n:(i + 1) * n] for i in range(6))
        zero, eye = ca.SX.zeros(n), ca.SX.eye(n)
        qj = ca.vertcat(q, qd, qdd)
        still = ca.vertcat(zero, zero, zero, zero, zero, zero)
        outs = [self._J(ca.vertcat(qj, still, zero, zero, zero))]
        outs += [self._J(ca.vertcat(qj, still, eye[:, k], zero, zero)) for k in range(n)]
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, qdd, zero, zero)))
        outs.append(self._J(ca.vertcat(qj, qd, qdd, zero, qd, qdd, zero, ac, acd, acdd0)))
        outs += [self._Y(ca.vertcat(q, eye[:, k], qd, zero)) for k in range(n)]
        outs += [self._Y(ca.vertcat(q, qd, eye[:, k], zero)) for k in range(n)]
        out = _cse(ca, ca.vertcat(*outs))
        return ca.Function("craig", [s], [out])

    def craig_regressors(self, q, qdot, qddot, ac, acd, acdd0):
        """The dict of :func:`flexjoint_drake.nlink.case3.craig_regressors`."""
        out = self._get("craig")(np.concatenate([q, qdot, qddot, ac, acd, acdd0]))
        return unpack_craig(out, self.n, self.p)

    # ---- the products (numpy in, numpy out) ---------------------------------------------
    def reference_regressors(self, q, qdot, qddot, v, a, adot, addot0):
        n, p = self.n, self.p
        out = self.reference(np.concatenate([q, qdot, qddot, v, a, adot, addot0]))
        plain = out[:(2 * n + 1) * n * p].reshape(2 * n + 1, n, p)
        jets = out[(2 * n + 1) * n * p:].reshape(2, 3, n, p)
        Yg = plain[0]
        T = np.swapaxes(plain[1:n + 1] - Yg, 0, 1)
        Yq = plain[n + 1:] - Yg
        return T, Yg, jets[0, 1], jets[1, 0], jets[1, 1], jets[1, 2], Yq

    def mass_and_bias(self, q, qdot, theta):
        n = self.n
        tau = self.plant(np.concatenate([q, qdot, theta])).reshape(n + 2, n)
        return (tau[1:n + 1] - tau[0]).T, tau[n + 1]

    def transpose_times(self, q, qdot, v, a, r):
        return self._get("transpose")(np.concatenate([q, qdot, v, a, r]))

    def regressor(self, q, qdot, v, a):
        return self._get("plain")(np.concatenate([q, qdot, v, a])).reshape(self.n, self.p)

    def jet2(self, q, qdot, v, a):
        """Y, Y', Y'' (3, n, p) from derivative stacks (3, n)."""
        x = np.concatenate([np.ravel(q), np.ravel(qdot), np.ravel(v), np.ravel(a)])
        return self._get("jet2")(x).reshape(3, self.n, self.p)

    def mass_and_bias_regressors(self, q, qdot):
        n, p = self.n, self.p
        Y = self._get("mass_bias")(np.concatenate([q, qdot])).reshape(n + 2, n, p)
        return np.swapaxes(Y[1:n + 1] - Y[0], 0, 1), Y[0], Y[n + 1]


def unpack_craig(out, n, p):
    """The dict of nlink.case3.craig_regressors from the Case 3 bundle's output vector
    (floats, or an object array of SX entries)."""
    k = 3 * (n + 3) * n * p
    jets = out[:k].reshape(n + 3, 3, n, p)
    plain = out[k:].reshape(2 * n, n, p)
    G = jets[0]
    Tj = jets[1:n + 1] - G
    return dict(T=np.swapaxes(Tj[:, 0], 0, 1), Td=np.swapaxes(Tj[:, 1], 0, 1),
                Y1m=jets[n + 1, 0], Y1m_d0=jets[n + 1, 1], Yb=jets[n + 1, 1],
                Yc=jets[n + 2, 0], Yc_d=jets[n + 2, 1], Yc_dd0=jets[n + 2, 2],
                Yqv=plain[:n] - G[0], Yvq=plain[n:] - G[0])


def _weightless(chain):
    """``chain`` with gravity 0 (the *_free blocks of :class:`CasadiRegressor`)."""
    import dataclasses
    return dataclasses.replace(chain, gravity=np.zeros(3))


def _cse(ca, expr):
    # Common subexpressions of the inlined calls (the kinematics of q, shared by all
    # points) are merged when CasADi has cse (>= 3.6); the values are unchanged.
    return ca.cse(expr) if hasattr(ca, "cse") else expr


def for_regressor(reg) -> CasadiRegressor | None:
    """The recorded CasADi functions of ``reg`` (built on first use), or None (numpy path)."""
    if not use_casadi(reg):
        return None
    fast = reg.__dict__.get("_casadi")
    if fast is None:
        fast = CasadiRegressor(reg)
        reg.__dict__["_casadi"] = fast
    return fast
