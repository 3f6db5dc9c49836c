"""The study's files: writing ``study.json``, ``samples.csv`` and the e1 files
in index order (:class:`_StudyFiles`), reading ``samples.csv`` back
(:func:`load_samples`).

Files under the output directory:

``study.json``
    the spec (``StudySpec.to_dict``), the CSV columns and the e1 grid; a
    resumed study must match it.
``samples.csv``
    :data:`COLUMNS`; floats as ``repr(float)`` (shortest round trip, ``nan``
    where undefined); no timings.
``e1_<controller>.npy``
    float32, shape (len(grid), samples): e1 on the coarse grid
    ``spec.grid`` (every ``envelope_period`` s), NaN after a divergence. Time
    major, so the envelope's quantiles are computed one time point at a time
    (memory O(samples), never O(samples x time)).
``summary.json``, ``envelope.csv`` and the figures (:mod:`~flexjoint_drake.study.plots`)
    written when the study completes.

Resume: rows are only ever appended in index order, a whole batch per write
(SIGINT deferred during the write), so the file is always a prefix of the
finished study; ``resume=True`` drops a torn last line, keeps every complete
sample and continues after it.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
from array import array
from pathlib import Path

import numpy as np

from ..config import NAMES, ConfigError
from ..ensemble import METRIC_NAMES
from .spec import STATUSES, StudySpec

__all__ = ["load_samples", "COLUMNS"]

COLUMNS = (("index", "controller", "seed", "status", "reason") + NAMES
           + ("divergence_time",) + METRIC_NAMES)


class _deferred_sigint:
    """Hold Ctrl-C while a batch is written (raised right after), so files end on whole rows."""

    def __enter__(self):
        self.hit = False
        self.main = threading.current_thread() is threading.main_thread()
        if self.main:
            self.old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        self.hit = True

    def __exit__(self, *exc):
        if self.main:
            signal.signal(signal.SIGINT, self.old)
            if self.hit and exc[0] is None:
                raise KeyboardInterrupt
        return False


class _StudyFiles:
    """``samples.csv`` and the e1 files of one study directory (append-only, in index order)."""

    def __init__(self, out: Path, spec: StudySpec, resume: bool, overwrite: bool):
        self.out, self.spec = out, spec
        self.csv_path = out / "samples.csv"
        self.columns = getattr(spec, "columns", COLUMNS)    # the n-link studies' own
        self.header = ",".join(self.columns) + "\n"
        self.counts = {c: dict.fromkeys(STATUSES, 0) for c in spec.controllers}
        out.mkdir(parents=True, exist_ok=True)
        study_path = out / "study.json"
        meta = {"spec": spec.to_dict(), "columns": list(self.columns), "grid_period": spec.envelope_period,
                "grid_points": len(spec.grid), "e1_files": {c: f"e1_{c}.npy" for c in spec.controllers},
                "format": 1}
        exists = self.csv_path.exists() or study_path.exists()
        if exists and resume:
            self._check_same(study_path, meta)
            self.done = self._recover()
        elif exists and not overwrite:
            raise ConfigError(f"{out} already holds a study; pass resume=True (--resume) to "
                              "continue it, overwrite=True (--overwrite) to start again, or "
                              "choose another output directory")
        else:
            study_path.write_text(json.dumps(meta, indent=2) + "\n")
            self.csv_path.write_text(self.header)
            self.done = 0
        self.e1 = {}
        for c in spec.controllers:
            path = out / f"e1_{c}.npy"
            shape = (len(spec.grid), spec.samples)
            if not path.exists() and self.done > 0:
                raise ConfigError(f"cannot resume: {path} is missing")
            if self.done == 0:
                np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape).flush()
            mm = np.load(path, mmap_mode="r")
            if mm.shape != shape or mm.dtype != np.float32:
                raise ConfigError(f"{path} has shape {mm.shape}, expected {shape}")
            offset = mm.offset
            del mm
            self.e1[c] = (open(path, "r+b"), offset)
        self.csv = open(self.csv_path, "a", newline="")

    def _check_same(self, study_path: Path, meta: dict):
        if not study_path.exists():
            raise ConfigError(f"cannot resume: {study_path} is missing")
        saved = json.loads(study_path.read_text())
        if saved.get("spec") != meta["spec"]:
            diff = sorted(k for k in set(saved.get("spec", {})) | set(meta["spec"])
                          if saved.get("spec", {}).get(k) != meta["spec"].get(k))
            raise ConfigError(f"cannot resume: the study in {self.out} was made with a different "
                              f"specification (differs in: {', '.join(diff)})")

    def _recover(self) -> int:
        """Keep the longest prefix of complete samples; truncate the rest. Returns its length.

        Streams the file (memory O(one row)); a torn last line (no newline, from a
        hard kill) and any row out of sequence end the prefix.
        """
        if not self.csv_path.exists():
            self.csv_path.write_text(self.header)
            return 0
        ctrls, n_c = self.spec.controllers, len(self.spec.controllers)
        with open(self.csv_path, "rb") as fh:
            if fh.readline() != self.header.encode():
                raise ConfigError(f"cannot resume: {self.csv_path} does not start with the "
                                  "expected header")
            keep = pos = fh.tell()
            done, group = 0, []
            while done < self.spec.samples:
                line = fh.readline()
                if not line.endswith(b"\n"):
                    break
                pos += len(line)
                row = next(csv.reader([line.decode()]))
                if len(row) != len(self.columns) or row[0] != str(done) \
                        or row[1] != ctrls[len(group)] or row[3] not in STATUSES:
                    break
                group.append(row)
                if len(group) == n_c:
                    for r in group:
                        self.counts[r[1]][r[3]] += 1
                    done, keep, group = done + 1, pos, []
            size = fh.seek(0, os.SEEK_END)
        if keep != size:
            with open(self.csv_path, "r+b") as fh:
                fh.truncate(keep)
        return done

    def write(self, batch):
        """Append one batch, a :class:`~flexjoint_drake.study.worker.BatchResult` (e1 first,
        then the rows: the CSV is the record of what is done)."""
        S = self.spec.samples
        with _deferred_sigint():
            for c, (fh, offset) in self.e1.items():
                block = np.ascontiguousarray(batch.e1[c], dtype=np.float32)
                for j in range(block.shape[0]):
                    fh.seek(offset + 4 * (j * S + batch.start))
                    fh.write(block[j].tobytes())
                fh.flush()
            self.csv.write(batch.csv_text)
            self.csv.flush()
            for c, n in batch.counts.items():
                for s, k in n.items():
                    self.counts[c][s] += k
            self.done = batch.stop

    def close(self):
        self.csv.close()
        for fh, _ in self.e1.values():
            fh.close()


def load_samples(path) -> dict:
    """``samples.csv`` (a path or a study directory) as {column: array}.

    Numeric columns are float arrays (``index`` and ``seed``: int arrays),
    ``controller`` and ``status`` str arrays, ``reason`` an object array of str. The
    columns are the file's (:data:`COLUMNS` for one-link studies, the spec's for n-link
    studies); the first five are every study's.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "samples.csv"
    text_cols = ("controller", "status", "reason")
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = tuple(next(reader))
        if header[:5] != COLUMNS[:5] or len(set(header)) != len(header):
            raise ConfigError(f"{path}: unexpected columns {list(header)[:8]}...")
        cols: dict = {c: ([] if c in text_cols else array("q") if c == "index"
                          else array("Q") if c == "seed" else array("d")) for c in header}
        for row in reader:
            for c, v in zip(header, row):
                cols[c].append(v if c in text_cols else int(v) if c in ("index", "seed")
                               else float(v))
    # numeric columns arrive as typed arrays (8 bytes a value), not lists of objects
    # (reasons as objects: a fixed-width str array would take 4 bytes x the longest reason)
    return {c: np.array(v, dtype=object if c == "reason" else str if c in text_cols else None)
            for c, v in cols.items()}
