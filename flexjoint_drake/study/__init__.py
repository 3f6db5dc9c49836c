"""Monte Carlo studies over the parameter box: reproducible, batched, in parallel.

A study (:class:`StudySpec`, plain frozen data) draws ``samples`` true plants
from distributions of the uncertain parameters (default: uniform over the
configuration's box, the paper's ``PAPER_BOX``), runs every controller of the
study on each, and writes one CSV row per sample and controller.

Submodules, each importing only submodules listed above it (``files`` and
``plots`` neither the worker nor the backends):

``distributions``
    one parameter's distributions: :class:`Uniform`, :class:`TruncatedNormal`,
    :class:`Fixed`, :func:`parse_distribution`.
``spec``
    the study specification :class:`StudySpec` and the per-sample seeds
    (:func:`sample_seed`).
``worker``
    one batch, run in a worker: :func:`run_batch` (plain data in, arrays out),
    :func:`sample_rows` (one sample alone).
``backends``
    serial / processes / Dask generators of batch results.
``files``
    ``study.json``, ``samples.csv`` and the e1 files, written in index order;
    :func:`load_samples` reads ``samples.csv`` back.
``plots``
    the summary statistics (``summary.json``, ``envelope.csv``:
    :func:`summarize_study`, :func:`envelope`) and the figures.
``run``
    :func:`run_study`.
``cli``
    the ``flexjoint-drake montecarlo`` subcommand (not imported here).
"""

from .backends import BACKENDS
from .distributions import Fixed, TruncatedNormal, Uniform, parse_distribution
from .files import COLUMNS, load_samples
from .plots import ENVELOPE_QUANTILES, MAX_LISTED, envelope, spearman, summarize_study
from .run import MAX_AUTO_BATCH, run_study
from .spec import CONTROLLERS, STATUSES, StudySpec, sample_seed
from .worker import BatchResult, run_batch, sample_rows

__all__ = ["Uniform", "TruncatedNormal", "Fixed", "parse_distribution", "StudySpec",
           "sample_seed", "run_batch", "BatchResult", "run_study", "sample_rows",
           "load_samples", "COLUMNS", "CONTROLLERS", "BACKENDS", "STATUSES", "MAX_AUTO_BATCH",
           "summarize_study", "envelope", "spearman", "MAX_LISTED", "ENVELOPE_QUANTILES"]
