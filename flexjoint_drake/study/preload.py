"""What the process pool's fork server loads once, so that every worker forked from it starts
with it: this package (Drake, the systems, the study's worker) and the compiled kernels of
the one-link calcs (numba's cache loaded, or the kernels compiled; ~1 s per process
otherwise). Imported by the fork server only (:mod:`.backends`), never by the package."""

from __future__ import annotations

from .. import _batch
from ..backend import Backend
from . import worker  # noqa: F401  (the systems' modules: they declare the kernels)

if Backend.default().kernels:
    try:
        _batch.compile_kernels()
    except Exception:  # noqa: BLE001 - a worker then compiles, or runs numpy, as without this
        pass

# The fork server lives only to fork workers: what it loaded is theirs for life, and frozen
# objects are neither scanned by the workers' collections nor copied on write by them.
from .._process import freeze_long_lived, own_process  # noqa: E402

own_process()
freeze_long_lived()
