"""Results of a run: logged arrays, the summary contract, CSV and JSON files.

``summary.json`` holds ``{"runs": {NAME: RUN}}``; RUN is :meth:`SimulationResult.summary`.
``trajectory.csv`` has a header row and one row per logged sample with the
columns of :data:`CSV_COLUMNS` (per joint i from 1, then per estimate j).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import KwanYeungConfig
from .estimator import THETA_NAMES, TRACKING_NAMES
from .lyapunov import LYAPUNOV_NAMES
from .plant import MEASUREMENT_NAMES
from .reference import ZD_NAMES
from .sliding import SLIDING_NAMES
from .testing import largest_rise

__all__ = ["SimulationResult", "collect_result", "write_summary", "CSV_COLUMNS",
           "max_rise", "load_trajectory_csv"]

JOINT_COLUMNS = ("q1", "q1_dot", "q1_ddot", "q2", "q2_dot", "q1d", "e1", "u", "d",
                 "sigma", "eta", "zd")
N_JOINTS = 1
N_THETA = 2
CSV_COLUMNS = (["t"] + [f"{c}_{i + 1}" for i in range(N_JOINTS) for c in JOINT_COLUMNS]
               + [f"theta_hat_{j + 1}" for j in range(N_THETA)] + ["V", "V_dot"])


def max_rise(t, V, t_from: float | None = None) -> float:
    """Largest increase V(t2) - V(t1) over t_from <= t1 <= t2 (0 if V never rises).

    Returns NaN when ``t_from`` is None (no such window).
    """
    if t_from is None or not np.isfinite(t_from):
        return float("nan")
    sel = t >= t_from
    if not np.any(sel):
        return float("nan")
    return largest_rise(t[sel], V[sel])[0]


def _window_max(t, x, t_lo):
    sel = t >= t_lo
    return float(np.max(np.abs(x[sel]))) if np.any(sel) else float("nan")


@dataclass
class SimulationResult:
    """Logged signals of one run, with its configuration and outcome.

    ``signals`` maps a signal name (``q1``, ``q1_dot``, ``q1_ddot``, ``q2``,
    ``q2_dot``, ``q1d`` and its derivatives, ``e1``, ``r``, ``theta_hat_1``,
    ..., ``zd``, ``sigma``, ``eta``, ``k_s``, ``f0``, ``u``, ``d``, ``V``,
    ``V_dot``, ``r_eta``) to an array over ``t``.
    """

    name: str
    t: np.ndarray
    signals: dict
    config: KwanYeungConfig
    reaching_time: float | None
    diverged: bool
    divergence_time: float | None
    divergence_reason: str | None
    wall_time: float
    steps: int
    controller: str = "kwan_yeung"
    extra: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    @property
    def t_end(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def summary(self) -> dict:
        """The RUN record of ``summary.json``."""
        cfg, t = self.config, self.t
        e1, V, u = self["e1"], self["V"], self["u"]
        t_final = cfg.simulation.t_final
        reach = self.reaching_time
        run = {
            "controller": self.controller,
            "t_final": t_final,
            "t_end": self.t_end,
            "true_parameters": dataclasses.asdict(cfg.plant),
            "nominal_parameters": dataclasses.asdict(cfg.box.nominal),
            "parameter_box": {"lower": dataclasses.asdict(cfg.box.lower),
                              "upper": dataclasses.asdict(cfg.box.upper)},
            "gains": dataclasses.asdict(cfg.gains),
            "initial_state": dataclasses.asdict(cfg.initial),
            "disturbance": dataclasses.asdict(cfg.disturbance),
            "trajectory": cfg.trajectory.kind,
            "diverged": bool(self.diverged),
            "divergence_time": self.divergence_time,
            "divergence_reason": self.divergence_reason,
            "reaching_time": reach,
            "max_abs_e1": {
                "whole": _window_max(t, e1, -np.inf),
                "last_half": _window_max(t, e1, t_final / 2),
                "last_second": _window_max(t, e1, t_final - 1.0),
            },
            "u_range": [float(np.min(u)), float(np.max(u))] if len(u) else [None, None],
            "V": {
                "initial": float(V[0]) if len(V) else None,
                "max": float(np.max(V)) if len(V) else None,
                "final": float(V[-1]) if len(V) else None,
                "max_rise_after_reaching": max_rise(t, V, reach),
            },
            "steps": self.steps,
            "wall_time_s": self.wall_time,
        }
        run.update(self.extra)
        # NaN/inf (e.g. no window after reaching) become null in the JSON contract.
        return json.loads(json.dumps(run, default=float), parse_constant=lambda c: None)

    def table(self) -> str:
        """A short human-readable table of the run's outcome."""
        s = self.summary()
        e = s["max_abs_e1"]
        fmt = lambda x, spec=".3g": "n/a" if x is None else format(x, spec)  # noqa: E731
        rows = [
            ("run", self.name),
            ("diverged", f"{s['diverged']}" + (f" at t = {fmt(s['divergence_time'], '.3f')} s: "
                                              f"{s['divergence_reason']}" if s["diverged"] else "")),
            ("reaching time |sigma|<=delta", "not reached" if s["reaching_time"] is None
             else f"{s['reaching_time']:.3f} s"),
            ("max |e1| whole / last half / last second",
             f"{fmt(e['whole'])} / {fmt(e['last_half'])} / {fmt(e['last_second'])} rad"),
            ("torque range u", f"[{fmt(s['u_range'][0])}, {fmt(s['u_range'][1])}] N m"),
            ("V initial / max / final", f"{fmt(s['V']['initial'])} / {fmt(s['V']['max'])} / "
                                         f"{fmt(s['V']['final'])}"),
            ("V max rise after reaching", fmt(s["V"]["max_rise_after_reaching"])),
            ("steps, wall time", f"{self.steps}, {self.wall_time:.2f} s"),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)

    def csv_rows(self):
        cols = {"t": self.t}
        for c in JOINT_COLUMNS:
            cols[f"{c}_1"] = self[c]
        for j in range(N_THETA):
            cols[f"theta_hat_{j + 1}"] = self[f"theta_hat_{j + 1}"]
        cols["V"], cols["V_dot"] = self["V"], self["V_dot"]
        return np.column_stack([cols[c] for c in CSV_COLUMNS])

    def to_csv(self, path) -> Path:
        """Write ``trajectory.csv`` (columns :data:`CSV_COLUMNS`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            for row in self.csv_rows():
                w.writerow([repr(float(x)) for x in row])
        return path

    def plot(self, path=None, **kwargs):
        """The Fig. 1 panels plus V and theta_hat (see :func:`plotting.plot_run`)."""
        from .plotting import plot_run
        return plot_run(self, path=path, **kwargs)


def load_trajectory_csv(path) -> dict:
    """Read a ``trajectory.csv`` back into ``{column: array}``."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: np.asarray(data[name]) for name in data.dtype.names}


def write_summary(path, runs: dict) -> Path:
    """Write ``{"runs": {name: summary}}`` to ``path`` (merging into an existing file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"runs": {}}
    if path.exists():
        try:
            doc = json.loads(path.read_text())
            doc.setdefault("runs", {})
        except json.JSONDecodeError:
            doc = {"runs": {}}
    doc["runs"].update(runs)
    path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return path


def collect_result(*, name, system, context, config, wall_time, steps, diverged,
                   divergence_time, divergence_reason) -> SimulationResult:
    """Copy the logs out of ``context`` into a :class:`SimulationResult`."""
    names = {
        "measurement": MEASUREMENT_NAMES,
        "q1d": ("q1d", "q1d_dot", "q1d_ddot", "q1d_dddot", "q1d_ddddot"),
        "d": ("d",),
        "tracking_error": TRACKING_NAMES,
        "theta_hat": THETA_NAMES,
        "zd": ZD_NAMES,
        "sliding": SLIDING_NAMES,
        "lyapunov": LYAPUNOV_NAMES,
    }
    signals, t = {}, None
    for key, log_sink in system.logs.items():
        log = log_sink.FindLog(context)
        data = np.array(log.data(), copy=True)  # the log's view dies with the simulator
        times = np.array(log.sample_times(), copy=True)
        if t is None:
            t = times
        n = min(len(t), len(times))
        t = t[:n]
        for i, sig in enumerate(names[key]):
            signals[sig] = data[i]
    n = len(t)
    signals = {k: v[:n] for k, v in signals.items()}
    reach = system.controller.reaching_time(system.controller.GetMyContextFromRoot(context))
    return SimulationResult(
        name=name, t=t, signals=signals, config=config,
        reaching_time=None if not np.isfinite(reach) else reach, diverged=diverged,
        divergence_time=divergence_time, divergence_reason=divergence_reason,
        wall_time=wall_time, steps=steps)
