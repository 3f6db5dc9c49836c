"""The on-disk cache of CasADi functions compiled to C (shared by every recorded law).

When the back end's laws are ``"compiled"`` (:class:`~flexjoint_drake.backend.Backend`),
each recorded function (:mod:`flexjoint_drake.rigid.fast`'s bundles,
:mod:`flexjoint_drake.nlink.fused`'s laws) is generated as C, compiled once by the
back end's compiler (``-O2 -march=native``, see ``_CFLAGS``) and loaded with
``casadi.external``; the library is cached under ``$FLEXJOINT_DRAKE_CACHE`` (default
~/.cache/flexjoint_drake), keyed by what the caller records (the chain's geometry, the
recording code in memory: :func:`source_hash`), CasADi's version, the compiler and the
CPU, so later processes load it at once with no recording. A failed compilation warns and
falls back to the virtual machine. Libraries not loaded for :data:`PRUNE_AFTER_DAYS` are
removed when another is compiled (``flexjoint-drake cache`` shows, prunes or clears the
cache: :func:`cache_info`, :func:`prune_cache`).

:class:`_Compiled` evaluates a function (compiled or not) through preallocated buffers.
It sits low: it imports only :mod:`flexjoint_drake.backend` from the package.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from .backend import find_compiler

__all__ = ["cache_dir", "cache_info", "prune_cache", "source_hash", "compiled", "library",
           "load", "COMPILE_TIMES", "PRUNE_AFTER_DAYS"]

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


def library(name: str, key: str, cc: str) -> Path:
    """The cache path of ``name``'s library for ``key`` compiled by ``cc`` (a path)."""
    import casadi as ca
    full = hashlib.sha256(" ".join((key, cc, *_CFLAGS, ca.__version__, _cpu())).encode()).hexdigest()[:20]
    return cache_dir() / f"{name}-{full}.so"


def compiled(function, lib: Path | None = None, cc: str | None = None):
    """``function`` compiled to C by ``cc``, loaded from ``lib``.

    ``cc`` None: the machine's compiler (:func:`~flexjoint_drake.backend.find_compiler`);
    ``lib`` None: cached under the hash of the generated source (``lib`` given: a
    :func:`library` path for the same ``cc``). Returns ``function`` itself when there is
    no compiler or compilation fails (a warning; the virtual machine gives the same
    numbers, tests/test_nlink_fused.py).
    """
    import casadi as ca
    name = function.name()
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    gen.add(function)
    code = gen.dump().encode()
    cc = find_compiler() if cc is None else cc
    if cc is None:
        return function
    if lib is None:
        lib = library(name, hashlib.sha256(code).hexdigest(), cc)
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
    loaded = load(ca, name, lib)
    return function if loaded is None else loaded


def load(ca, name, lib):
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


_LIBRARIES: dict = {}   # path -> ctypes.CDLL: kept loaded while entry points are used


def entry_point(lib: Path, name: str) -> tuple:
    """The C entry point of the compiled ``name`` in ``lib``, for compiled loops that call it
    without Python (:func:`~flexjoint_drake._batch.c_call`): (address, sizes of its arg and
    res pointer arrays, of its integer and real work arrays), from the library's own
    ``name_work``. The library stays loaded for the process."""
    import ctypes
    handle = _LIBRARIES.get(str(lib))
    if handle is None:
        handle = _LIBRARIES[str(lib)] = ctypes.CDLL(str(lib))
    sizes = [ctypes.c_longlong() for _ in range(4)]
    if getattr(handle, f"{name}_work")(*(ctypes.byref(x) for x in sizes)) != 0:
        raise RuntimeError(f"{lib}: {name}_work failed")
    address = ctypes.cast(getattr(handle, name), ctypes.c_void_p).value
    return (address, *(int(x.value) for x in sizes))


class _Compiled:
    """A CasADi Function evaluated through a preallocated buffer (zero-copy in and out).

    ``Function.buffer`` skips the Python <-> DM conversions of ``f(x)`` (~5-20 us a
    call). The buffers are shared, so a lock makes concurrent calls (threads) safe.
    """

    def __init__(self, function, library: Path | None = None):
        self.function = function
        #: The shared library the function was loaded from (compiled C), or None (CasADi's
        #: virtual machine): :meth:`entry` is then None.
        self.library = library if function.class_name() == "External" else None
        self._in = np.zeros(function.nnz_in(0))
        self._out = np.zeros(function.nnz_out(0))
        self._buf, self._trigger = function.buffer()
        self._buf.set_arg(0, memoryview(self._in))
        self._buf.set_res(0, memoryview(self._out))
        self._lock = threading.Lock()
        self._maps: dict[int, _Compiled] = {}

    def entry(self):
        """:func:`entry_point` of this compiled function (one input, one output), or None
        when it runs on CasADi's virtual machine or has another signature."""
        if self.library is None or self.function.n_in() != 1 or self.function.n_out() != 1:
            return None
        return entry_point(self.library, self.function.name())

    def mapped(self, N: int) -> "_Compiled":
        """This function on N samples at once: CasADi's serial map, which calls the one
        (compiled) function per sample, so each sample gets the same numbers as alone."""
        c = self._maps.get(N)
        if c is None:
            c = self._maps[N] = self if N == 1 else _Compiled(self.function.map(N, "serial"))
        return c

    def rows_into(self, parts, out) -> None:
        """A mapped function's :meth:`into`: ``parts`` in input order, each (N, k) (one row
        per sample) or (k,) (the same for every sample); ``out`` (N, outputs)."""
        N = out.shape[0]
        with self._lock:
            x, at = self._in.reshape(N, -1), 0
            for part in parts:
                k = part.shape[-1]
                x[:, at:at + k] = part
                at += k
            if at != x.shape[1]:
                raise ValueError(f"{self.function.name()}: got {at} inputs a sample, needs {x.shape[1]}")
            self._trigger()
            out[:] = self._out.reshape(N, -1)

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

