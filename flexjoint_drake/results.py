"""Results of a run: logged arrays, the summary contract, CSV and JSON files.

``summary.json`` holds ``{"runs": {NAME: RUN}}``; RUN is :meth:`Result.summary`, the same keys for every arm.
``trajectory.csv`` has a header row and one row per logged sample with the
columns of :data:`CSV_COLUMNS` (per joint i from 1, then per estimate j).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ConfigError
from .estimator import THETA_NAMES
from .tracking import TRACKING_NAMES
from .lyapunov import LYAPUNOV_NAMES
from .plant import MEASUREMENT_NAMES
from .reference import ZD_NAMES
from .trajectories import Q1D_NAMES
from .sliding import SLIDING_NAMES
from .testing import rise_after

__all__ = ["Result", "run_contract", "collect_result", "write_summary", "check_writable", "CSV_COLUMNS",
           "max_rise", "load_trajectory_csv", "logged_ports", "signals_of", "config_record",
           "arm_record", "one_link_arm_record", "ONE_LINK_THETA_R", "reaching_of", "PORT_SIGNALS", "chatter_band", "CHATTER_SIGNALS"]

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
    return float("nan") if t_from is None else rise_after(t, V, t_from)


def _window_max(t, x, t_lo):
    sel = t >= t_lo
    return float(np.max(np.abs(x[sel]))) if np.any(sel) else float("nan")


def _jsonable(run: dict) -> dict:
    """NaN/inf (e.g. no window after reaching) become null in the JSON contract."""
    return json.loads(json.dumps(run, default=_plain), parse_constant=lambda c: None)


def _plain(x):
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


def run_contract(t, e1, u, V, sigma, *, t_final: float, reaching_time, diverged: bool,
                 divergence_time, divergence_reason, reaching_times=None) -> dict:
    """The outcome part of every RUN record in ``summary.json``, for one joint or n.

    Parameters
    ----------
    t : array (T,)
        Logged times [s].
    e1, u, sigma : array (T,) or (T, n)
        Tracking error [rad], torque [N m] and sliding variable, one column per joint
        (sigma all NaN for a controller without a sliding surface).
    V : array (T,)
        The run's Lyapunov function.
    t_final : float
        The requested final time [s] (the windows ``last_half``, ``last_second`` are
        measured from it, so a run that diverged early has empty windows: null).
    reaching_time : float or None
        First time every joint has had |sigma_i| <= delta_i (the witness function's).
    reaching_times : sequence of float or None, optional
        The same per joint.

    Returns
    -------
    dict
        ``diverged``, ``divergence_time``, ``divergence_reason``, ``reaching_time``,
        ``max_abs_e1`` {``whole``, ``last_half``, ``last_second``} and ``u_range`` [min, max]
        over all joints, ``max_abs_sigma``, ``V`` {``initial``, ``max``, ``final``,
        ``max_rise_after_reaching``}, and ``per_joint`` with the same windows, ``u_range``,
        ``max_abs_sigma`` and ``reaching_time`` per joint.
    """
    e1, u = np.asarray(e1, float), np.asarray(u, float)
    e1 = e1.reshape(len(t), -1)
    u = u.reshape(len(t), -1)
    sigma = np.asarray(sigma, float).reshape(len(t), -1)
    per_sigma = [_window_max(t, sigma[:, i], -np.inf) for i in range(sigma.shape[1])]
    windows = {"whole": -np.inf, "last_half": t_final / 2, "last_second": t_final - 1.0}
    per_e1 = {k: [_window_max(t, e1[:, i], lo) for i in range(e1.shape[1])]
              for k, lo in windows.items()}
    per_u = [[float(np.min(u[:, i])), float(np.max(u[:, i]))] if len(u) else [None, None]
             for i in range(u.shape[1])]
    n = e1.shape[1]
    times = [reaching_time] * n if reaching_times is None else list(reaching_times)
    run = {
        "diverged": bool(diverged),
        "divergence_time": divergence_time,
        "divergence_reason": divergence_reason,
        "reaching_time": reaching_time,
        "max_abs_e1": {k: _nanmax(v) for k, v in per_e1.items()},
        "u_range": [float(np.min(u)), float(np.max(u))] if u.size else [None, None],
        "max_abs_sigma": _nanmax(per_sigma),
        "V": {
            "initial": float(V[0]) if len(V) else None,
            "max": float(np.max(V)) if len(V) else None,
            "final": float(V[-1]) if len(V) else None,
            "max_rise_after_reaching": max_rise(t, V, reaching_time),
        },
        "per_joint": {"max_abs_e1": per_e1, "u_range": per_u, "max_abs_sigma": per_sigma,
                      "reaching_time": [None if x is None or not np.isfinite(x) else float(x)
                                        for x in times]},
    }
    return run


def _nanmax(values) -> float:
    """The largest of ``values``; NaN when any is NaN (an empty window)."""
    return float("nan") if any(np.isnan(values)) else float(max(values))


@dataclass
class Result:
    """Logged signals of one run of any closed loop (one link, n links, Spong), its outcome.

    ``signals`` maps a signal name (``q1``, ``q1_dot``, ``q1_ddot``, ``q2``, ``q2_dot``,
    ``q1d`` and its derivatives, ``e1``, ``r``, ..., ``zd``, ``sigma``, ``eta``, ``k_s``,
    ``f0``, ``u``, ``d``, ``theta_hat`` (the whole estimate port), ``V``, ``V_dot``,
    ``r_eta``) to an array over ``t``: shape (T,) for one joint, (T, n) for n joints (V and
    its terms are (T,)). The one-link example also names ``theta_hat_1``, ``theta_hat_2``
    and their rates. ``ports`` holds the logged ports as (T, size) arrays;
    :meth:`block` slices one signal block of n joints out of a port.

    ``record`` is the run's description in ``summary.json`` (model, true and nominal
    parameters, gains, start, ...); :meth:`summary` adds the outcome
    (:func:`run_contract`), the same keys for every arm.
    """

    name: str
    t: np.ndarray
    signals: dict
    t_final: float
    reaching_time: float | None
    diverged: bool
    divergence_time: float | None
    divergence_reason: str | None
    wall_time: float
    steps: int
    controller: str = "kwan_yeung"
    n: int = 1
    config: object = None
    record: dict = field(default_factory=dict)
    ports: dict = field(default_factory=dict)
    reaching_times: tuple | None = None
    estimates: int = 2
    extra: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"unknown signal {name!r}; this run has {sorted(self.signals)}") from None

    def block(self, port: str, index: int) -> np.ndarray:
        """Signal ``index`` (block of n joints) of a logged port, shape (time, n)."""
        return self.ports[port][:, index * self.n:(index + 1) * self.n]

    @property
    def t_end(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    @property
    def q1(self) -> np.ndarray:
        return self["q1"]

    @property
    def sigma(self) -> np.ndarray:
        return self["sigma"]

    @property
    def V(self) -> np.ndarray:
        return self["V"]

    def summary(self) -> dict:
        """The RUN record of ``summary.json``: :attr:`record` plus :func:`run_contract`."""
        run = {"controller": self.controller, "n": self.n, "t_final": self.t_final,
               "t_end": self.t_end, **self.record}
        run.update(run_contract(self.t, self["e1"], self["u"], self["V"], self["sigma"],
                                t_final=self.t_final,
                                reaching_time=self.reaching_time, diverged=self.diverged,
                                divergence_time=self.divergence_time,
                                divergence_reason=self.divergence_reason,
                                reaching_times=self.reaching_times))
        run.update(steps=self.steps, wall_time_s=self.wall_time)
        run.update(self.extra)
        return _jsonable(run)

    def table(self) -> str:
        """A short human-readable table of the run's outcome (the same for every arm)."""
        s = self.summary()
        e = s["max_abs_e1"]
        fmt = lambda x, spec=".3g": "n/a" if x is None else format(x, spec)  # noqa: E731
        joints = "" if self.n == 1 else f" (max over {self.n} joints)"
        rows = [
            ("run", self.name),
            ("diverged", f"{s['diverged']}" + (f" at t = {fmt(s['divergence_time'], '.3f')} s: "
                                              f"{s['divergence_reason']}" if s["diverged"] else "")),
            ("reaching time |sigma|<=delta", "not reached" if s["reaching_time"] is None
             else f"{s['reaching_time']:.3f} s"),
            ("max |e1| whole / last half / last second",
             f"{fmt(e['whole'])} / {fmt(e['last_half'])} / {fmt(e['last_second'])} rad{joints}"),
            ("torque range u", f"[{fmt(s['u_range'][0])}, {fmt(s['u_range'][1])}] N m{joints}"),
            ("V initial / max / final", f"{fmt(s['V']['initial'])} / {fmt(s['V']['max'])} / "
                                         f"{fmt(s['V']['final'])}"),
            ("V max rise after reaching", fmt(s["V"]["max_rise_after_reaching"])),
            ("steps, wall time", f"{self.steps}, {self.wall_time:.2f} s"),
        ]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)

    def columns(self) -> dict:
        """{column: array} of ``trajectory.csv``: ``t``, per joint i (from 1) the
        :data:`JOINT_COLUMNS` suffixed ``_i``, ``theta_hat_j`` per estimate, ``V``, ``V_dot``;
        a sgn run recorded at every step adds ``sigma_min_i``, ``sigma_max_i``, ``sigma_mean_i``,
        ``u_min_i``, ... (:func:`chatter_band`)."""
        cols = {"t": self.t}
        for i in range(self.n):
            for c in JOINT_COLUMNS:
                x = self[c]
                cols[f"{c}_{i + 1}"] = x if x.ndim == 1 else x[:, i]
        theta = self["theta_hat"]
        for j in range(self.estimates):
            cols[f"theta_hat_{j + 1}"] = theta[:, j]
        cols["V"], cols["V_dot"] = self["V"], self["V_dot"]
        band = [f"{s}_{stat}" for s in CHATTER_SIGNALS for stat in ("min", "max", "mean")
                if f"{s}_{stat}" in self.signals]
        for i in range(self.n):
            for name in band:
                x = self[name]
                cols[f"{name}_{i + 1}"] = x if x.ndim == 1 else x[:, i]
        return cols

    def to_csv(self, path) -> Path:
        """Write ``trajectory.csv`` (columns :meth:`columns`; floats as ``repr``, exact)."""
        cols = self.columns()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(cols))
            for row in np.column_stack(list(cols.values())):
                w.writerow([repr(float(x)) for x in row])
        return path

    def plot(self, path=None, **kwargs):
        """The Fig. 1 panels plus V and theta_hat (see :func:`plotting.plot_run`)."""
        from .plotting import plot_arm_run, plot_run
        return (plot_run if self.n == 1 else plot_arm_run)(self, path=path, **kwargs)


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


#: The named signal blocks of each logged port (n entries each; ``theta_hat`` is whole).
PORT_SIGNALS = {
    "measurement": MEASUREMENT_NAMES,
    "q1d": Q1D_NAMES,
    "d": ("d",),
    "tracking_error": TRACKING_NAMES,
    "zd": ZD_NAMES,
    "sliding": SLIDING_NAMES,
}


def logged_ports(logs: dict, context) -> tuple[np.ndarray, dict]:
    """``(t, {port: (T, size) array})`` copied out of the log sinks ``logs`` in ``context``
    (the logs' views die with the simulator), cut to the shortest log."""
    ports, t = {}, None
    for key, sink in logs.items():
        log = sink.FindLog(context)
        ports[key] = np.array(log.data(), copy=True).T
        times = np.array(log.sample_times(), copy=True)
        t = times if t is None or len(times) < len(t) else t
    t = np.zeros(0) if t is None else t
    return t, {k: v[:len(t)] for k, v in ports.items()}


#: Signals of the sliding port whose range per log interval a sgn run records
#: (:func:`chatter_band`): ``<name>_min``, ``<name>_max`` and ``<name>_mean``.
CHATTER_SIGNALS = ("sigma", "u")


def chatter_band(t, step_log, context, n: int) -> dict:
    """The chattering of a sgn run on its log grid ``t``: for each of :data:`CHATTER_SIGNALS`,
    ``<name>_min``, ``<name>_max`` and ``<name>_mean`` over the samples of ``step_log`` (the
    sliding port logged at every step, :func:`~flexjoint_drake.diagram.add_step_log`) within
    half a log period of each logged time ((T,) for one joint, (T, n) for n). The mean of a
    chattering torque is its equivalent control. Empty without a ``step_log``."""
    if step_log is None or len(t) == 0:
        return {}
    log = step_log.FindLog(context)
    t_step = np.array(log.sample_times(), copy=True)
    fine = signals_of({"sliding": np.array(log.data(), copy=True).T}, n)
    half = 0.5 * (t[-1] - t[-2]) if len(t) > 1 else 0.0
    keep = t_step <= t[-1] + half          # a diverged run's last steps past its last log
    k = np.searchsorted(0.5 * (t[1:] + t[:-1]), t_step[keep], side="right")
    band = {}
    for name in CHATTER_SIGNALS:
        x = fine[name][keep]
        shape = (len(t),) + x.shape[1:]
        lo, hi, total = np.full(shape, np.inf), np.full(shape, -np.inf), np.zeros(shape)
        np.minimum.at(lo, k, x)
        np.maximum.at(hi, k, x)
        np.add.at(total, k, x)
        count = np.bincount(k, minlength=len(t)).reshape((-1,) + (1,) * (x.ndim - 1))
        empty = np.broadcast_to(count == 0, shape)
        with np.errstate(invalid="ignore", divide="ignore"):
            band[f"{name}_min"] = np.where(empty, np.nan, lo)
            band[f"{name}_max"] = np.where(empty, np.nan, hi)
            band[f"{name}_mean"] = np.where(empty, np.nan, total / count)
    return band


def signals_of(ports: dict, n: int) -> dict:
    """Named signals of logged ``ports``: each name of :data:`PORT_SIGNALS` a block of ``n``
    joints ((T,) when n = 1), ``theta_hat`` the whole estimate port, V, V_dot, r_eta."""
    signals = {}
    for port, names in PORT_SIGNALS.items():
        if port in ports:
            for i, name in enumerate(names):
                block = ports[port][:, i * n:(i + 1) * n]
                signals[name] = block[:, 0] if n == 1 else block
    if "theta_hat" in ports:
        theta = ports["theta_hat"]
        signals["theta_hat"] = theta
        if n == 1 and theta.shape[1] == len(THETA_NAMES):
            signals.update({name: theta[:, j] for j, name in enumerate(THETA_NAMES)})
    if "lyapunov" in ports:
        signals.update({name: ports["lyapunov"][:, j] for j, name in enumerate(LYAPUNOV_NAMES)})
    return signals


#: The one-link example's theta_r in the n-link pendulum basis
#: (:mod:`flexjoint_drake.rigid.pendulum`, theta_r = [MgL, I]): per base parameter the
#: paper's name and the pendulum regressor's (``Regressor.names()``: m c_x at gravity 1 m/s^2
#: is MgL, Iyy about the joint is I), so a one-link record names theta_r as the n-link
#: record of the same arm (:func:`~flexjoint_drake.nlink.one_link.one_link_nlink_config`) does.
ONE_LINK_THETA_R = (("MgL", "link1.mcx"), ("I", "link1.Iyy"))


def arm_record(theta_r, theta_r_names, J, K) -> dict:
    """The true arm of a run as every RUN record carries it (``"arm"``), one link or n, Kwan-Yeung
    or Spong: ``theta_r`` (the rigid base parameters in the controller's regressor basis),
    ``theta_r_names`` (one name per entry, the regressor's), ``J`` [kg m^2] and ``K``
    [N m/rad] per joint, all lists."""
    theta_r = [float(x) for x in np.ravel(theta_r)]
    names = [str(x) for x in theta_r_names]
    if len(names) != len(theta_r):
        raise ValueError(f"theta_r has {len(theta_r)} entries but {len(names)} names")
    J, K = [float(x) for x in np.ravel(J)], [float(x) for x in np.ravel(K)]
    if len(J) != len(K):
        raise ValueError(f"J has {len(J)} joints, K {len(K)}")
    return {"theta_r": theta_r, "theta_r_names": names, "J": J, "K": K}


def one_link_arm_record(plant) -> dict:
    """:func:`arm_record` of a one-link plant (I, J, MgL, k): theta_r = [MgL, I] in the n-link
    pendulum basis (:data:`ONE_LINK_THETA_R`), J = [J], K = [k]."""
    return arm_record([getattr(plant, paper) for paper, _ in ONE_LINK_THETA_R],
                      [name for _, name in ONE_LINK_THETA_R], [plant.J], [plant.k])


def config_record(config) -> dict:
    """The description of a one-link run (:class:`~flexjoint_drake.config.ClosedLoopConfig`)
    in its summary: the true arm (``arm``, :func:`one_link_arm_record`, the keys of every
    arm's record), true and nominal parameters in the paper's names, box, gains, start,
    disturbance, trajectory."""
    return {
        "arm": one_link_arm_record(config.plant),
        "true_parameters": dataclasses.asdict(config.plant),
        "nominal_parameters": dataclasses.asdict(config.box.nominal),
        "parameter_box": {"lower": dataclasses.asdict(config.box.lower),
                          "upper": dataclasses.asdict(config.box.upper)},
        "gains": dataclasses.asdict(config.gains),
        "initial_state": dataclasses.asdict(config.initial),
        "disturbance": dataclasses.asdict(config.disturbance),
        "trajectory": config.trajectory.kind,
    }


def reaching_of(controller, context) -> tuple[float | None, tuple]:
    """The reaching time of a run (None if not reached) and one per joint, from the sliding
    controller's witness function."""
    ctx = controller.GetMyContextFromRoot(context)
    reach = controller.reaching_time(ctx)
    per_joint = tuple(None if not np.isfinite(x) else float(x)
                      for x in controller.reaching_times(ctx)[:controller.n])
    return (None if not np.isfinite(reach) else float(reach)), per_joint


def collect_result(*, name, system, context, config, outcome) -> Result:
    """Copy the logs of a one-link Kwan-Yeung run out of ``context`` into a :class:`Result`."""
    t, ports = logged_ports(system.logs, context)
    reach, per_joint = reaching_of(system.controller, context)
    signals = {**signals_of(ports, 1), **chatter_band(t, system.step_log, context, 1)}
    return Result(
        name=name, t=t, signals=signals, t_final=config.simulation.t_final,
        reaching_time=reach, reaching_times=per_joint, diverged=outcome.diverged,
        divergence_time=outcome.divergence_time, divergence_reason=outcome.divergence_reason,
        wall_time=outcome.wall_time, steps=outcome.steps, config=config,
        record=config_record(config), ports=ports)


def check_writable(out) -> Path:
    """Create the output folder ``out`` if needed and check that files can be written in it,
    before anything is simulated; raises :class:`ConfigError` naming ``--out`` otherwise."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check-"):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"cannot write --out {out}: {reason}") from None
    return path
