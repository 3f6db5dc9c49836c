"""Process-wide settings that only a command-line process (or a pool worker) may make.

:func:`freeze_long_lived`: Python's cyclic garbage collector scans every tracked object
at each full collection, and at interpreter exit several times more. After the
package's imports (Drake, numba, matplotlib: ~10^6 objects) and a study's start-up, almost
every object alive lives until the process ends, so each scan of them is wasted work:
measured on the one-link study of 2000 samples (benchmarks/README.md, "The collector"),
~0.6 s of its sampling, figures and exit. ``gc.freeze()`` moves the objects alive now to
the collector's permanent generation, which it no longer scans; objects made later are
collected as before. The cost is that garbage cycles among the frozen objects (temporaries
of start-up) are never freed: a bounded, one-off amount, which is why it only acts in a
process that :func:`own_process` claimed (the console command ``flexjoint-drake`` and
``python -m flexjoint_drake``, the process pool's fork server), never in a notebook or in a
test calling ``cli.main([...])``.
"""

from __future__ import annotations

import gc

__all__ = ["own_process", "freeze_long_lived"]

_owned = False


def own_process() -> None:
    """Declare that this process runs one command and then exits (see the module)."""
    global _owned
    _owned = True


def freeze_long_lived() -> bool:
    """In a process :func:`own_process` claimed, exempt every object alive now from the
    garbage collector's scans (``gc.freeze``) and return True; elsewhere do nothing and
    return False. Called after the command line's imports, after a study's start-up, and in
    the fork server; calling it again freezes what was made since."""
    if _owned:
        gc.freeze()
    return _owned
