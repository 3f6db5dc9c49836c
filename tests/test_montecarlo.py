"""Monte Carlo studies: reproducibility across backends and batch sizes, failures, resume.

One small study (12 samples, 2 s each) is the reference; every other way of
running it must give the same ``samples.csv`` byte for byte. Its spec makes
all three statuses appear deterministically: I is drawn from [-0.2, 1.1]
outside the box, so a draw I <= 0 is an ``error`` row, and the estimate bound
|theta_hat| <= 6.1 is crossed near t = 2 s by about half the samples, which
are ``diverged`` rows (the divergence guard's bound, as a runaway estimate
would cross it).
"""

from __future__ import annotations

import csv
import io
import json
import math
import signal

import numpy as np
import pytest

from flexjoint_drake import (ConfigError, DivergenceBounds, KwanYeungConfig, PlantParameters,
                             SimulationOptions, simulate)
from flexjoint_drake.cli import main as cli_main
from flexjoint_drake.ensemble import METRIC_NAMES, simulate_ensemble
from flexjoint_drake.study import (COLUMNS, Fixed, StudySpec, TruncatedNormal, Uniform,
                                   load_samples, parse_distribution, run_study, sample_rows)
from flexjoint_drake.study import backends, files, run, worker  # where patched names live

SPEC = StudySpec(
    samples=12, seed=5, distributions={"I": Uniform(-0.2, 1.1)}, allow_outside_box=True,
    base=KwanYeungConfig(simulation=SimulationOptions(
        t_final=2.0, divergence=DivergenceBounds(theta_hat=6.1))))


def _study(path, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("plot", False)
    return run_study(SPEC, path, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The study run in-process, one batch of all 12 samples."""
    out = tmp_path_factory.mktemp("mc_ref")
    summary = _study(out, batch_size=12)
    return out, summary


def _same_files(a, b):
    assert (a / "samples.csv").read_bytes() == (b / "samples.csv").read_bytes()
    assert (a / "e1_kwan_yeung.npy").read_bytes() == (b / "e1_kwan_yeung.npy").read_bytes()


def test_reference_has_every_status_and_complete_rows(reference):
    out, summary = reference
    lines = (out / "samples.csv").read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    rows = list(csv.DictReader(io.StringIO("\n".join(lines))))
    assert [int(r["index"]) for r in rows] == list(range(12))
    assert [int(r["seed"]) for r in rows] == [SPEC.sample_seed(i) for i in range(12)]
    status = [r["status"] for r in rows]
    assert {"ok", "diverged", "error"} <= set(status)
    for r in rows:
        if r["status"] == "ok":
            assert r["reason"] == "" and math.isnan(float(r["divergence_time"]))
            assert all(math.isfinite(float(r[m])) for m in ("max_abs_e1", "rms_e1", "tv_u"))
        elif r["status"] == "diverged":  # recorded with time and reason; metrics up to then
            assert "theta_hat" in r["reason"] and 0 < float(r["divergence_time"]) <= 2.0
            assert math.isfinite(float(r["max_abs_e1"]))
        else:  # the invalid draw I <= 0, recorded with its seed and parameters
            assert float(r["I"]) <= 0 and "I (link inertia)" in r["reason"]
    assert summary["counts"]["kwan_yeung"] == {s: status.count(s) for s in ("ok", "diverged", "error")}
    assert summary["failures"]["kwan_yeung"]["total"] == 12 - status.count("ok")
    assert summary["samples_per_s"] > 0 and summary["wall_time_s"] > 0
    assert set(summary["quantiles"]["kwan_yeung"]) == set(METRIC_NAMES)


@pytest.mark.parametrize("batch_size", [1, 5])
def test_same_csv_across_batch_sizes(reference, tmp_path, batch_size):
    _study(tmp_path, batch_size=batch_size)
    _same_files(reference[0], tmp_path)


def test_same_csv_with_process_pool(reference, tmp_path):
    _study(tmp_path, backend="processes", workers=2, batch_size=5)
    _same_files(reference[0], tmp_path)


def test_same_csv_on_dask_cluster(reference, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        _study(tmp_path, backend="dask", scheduler=cluster.scheduler_address, batch_size=4)
    _same_files(reference[0], tmp_path)


def test_one_sample_rerun_alone_equals_its_row(reference):
    lines = (reference[0] / "samples.csv").read_text().splitlines(keepends=True)
    status = [line.split(",")[3] for line in lines[1:]]
    picks = {s: status.index(s) for s in ("ok", "diverged", "error")}
    for i in picks.values():
        assert sample_rows(SPEC, i) == lines[1 + i]


def test_raising_batch_is_retried_per_sample(reference, tmp_path, monkeypatch):
    """A batch whose simulation raises: only the samples that raise alone become errors."""
    real = worker.simulate_ensemble

    def flaky(config, plants, **kw):
        if any(p.k > 5.0 for p in plants):
            raise RuntimeError("injected failure\nsecond line")
        return real(config, plants, **kw)

    monkeypatch.setattr(worker, "simulate_ensemble", flaky)
    _study(tmp_path, batch_size=6)
    ref = list(csv.DictReader(io.StringIO((reference[0] / "samples.csv").read_text())))
    got = list(csv.DictReader(io.StringIO((tmp_path / "samples.csv").read_text())))
    assert len(got) == 12
    for r, g in zip(ref, got):
        if r["status"] != "error" and float(r["k"]) > 5.0:
            assert g["status"] == "error" and g["reason"] == "RuntimeError: injected failure second line"
        else:
            assert g == r


def test_resume_after_interrupt(reference, tmp_path, monkeypatch):
    """Ctrl-C while the third batch runs: whole rows on disk; --resume completes the study.

    The Ctrl-C is the KeyboardInterrupt Python's SIGINT handler raises in the main thread,
    raised here where the third batch ends. (A real os.kill(SIGINT) made this test flaky in
    the full suite, ~3 runs in 8 on a loaded machine, never alone: the delivery of the
    signal is the interpreter's, tested below for the one handler of ours.)
    """
    real = backends.run_batch

    def interrupted(spec, a, b, *threads):
        res = real(spec, a, b, *threads)
        if a >= 6:
            raise KeyboardInterrupt
        return res

    monkeypatch.setattr(backends, "run_batch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _study(tmp_path, batch_size=3)
    monkeypatch.setattr(backends, "run_batch", real)
    text = (tmp_path / "samples.csv").read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 1 + 6
    assert not (tmp_path / "summary.json").exists()
    with open(tmp_path / "samples.csv", "a") as fh:  # a row torn by a hard kill
        fh.write("6,kwan_yeung,123,ok,,0.9")
    with pytest.raises(ConfigError, match="resume"):
        _study(tmp_path)
    summary = _study(tmp_path, resume=True, batch_size=5)
    _same_files(reference[0], tmp_path)
    assert summary["timing"]["resumed_from"] == 6 and summary["timing"]["samples_this_run"] == 6
    with pytest.raises(ConfigError, match="different specification"):
        run_study(SPEC.replace(seed=6), tmp_path, resume=True, progress=False, plot=False)


def test_sigint_while_writing_is_held_until_the_rows_are_written():
    """_deferred_sigint: a real SIGINT inside the block sets a flag (no exception there) and
    the KeyboardInterrupt comes right after it; the previous handler is restored."""
    before = signal.getsignal(signal.SIGINT)
    wrote = []
    with pytest.raises(KeyboardInterrupt):
        with files._deferred_sigint():
            signal.raise_signal(signal.SIGINT)      # delivered synchronously to this thread
            wrote.append("row")                     # still runs: the signal is held
    assert wrote == ["row"]
    assert signal.getsignal(signal.SIGINT) is before


def test_ensemble_matches_tight_single_runs():
    """Fixed-step RK3 (h = 2e-3) over a batch against error-controlled runs at accuracy 1e-8.

    Both log on the same 0.01 s grid, so the metrics differ by integration
    error only (measured: 1e-8..5e-7 relative for the e1 metrics, 4e-6 for
    max|u|, 3e-4..9e-4 for the total variation of u, whose sum over 700
    differences of a fast-varying u amplifies step-level differences; 1e-3 s
    for the reaching time, interpolated from the log by the ensemble and
    located by a witness function in the single run). Accuracy 1e-9 changes
    the references by < 1e-9 in these metrics. k is drawn low so that both
    samples reach the boundary layer before t_final = 7 s.
    """
    spec = StudySpec(samples=2, seed=11, distributions={"k": Uniform(2.5, 3.5)},
                     base=KwanYeungConfig(simulation=SimulationOptions(t_final=7.0)))
    plants = [PlantParameters(**spec.sample_parameters(i)) for i in range(2)]
    ens = simulate_ensemble(spec.base, plants)
    rtol = {"max_abs_e1": 1e-6, "max_abs_e1_last_second": 5e-6, "rms_e1": 1e-6,
            "max_abs_u": 5e-5, "tv_u": 5e-3}
    for i, p in enumerate(plants):
        r = simulate(KwanYeungConfig(plant=p, simulation=SimulationOptions(t_final=7.0,
                                                                            accuracy=1e-8)))
        s, e1, u = r.summary(), r["e1"], r["u"]
        ref = {"max_abs_e1": s["max_abs_e1"]["whole"],
               "max_abs_e1_last_second": s["max_abs_e1"]["last_second"],
               "rms_e1": float(np.sqrt(np.mean(e1 * e1))), "max_abs_u": float(np.max(np.abs(u))),
               "tv_u": float(np.sum(np.abs(np.diff(u))))}
        for m, tol in rtol.items():
            assert ens.metrics[m][i] == pytest.approx(ref[m], rel=tol), m
        assert r.reaching_time is not None
        assert abs(ens.metrics["reaching_time"][i] - r.reaching_time) <= spec.base.simulation.log_period
        assert ens.metrics["V_rise_after_reaching"][i] == pytest.approx(
            s["V"]["max_rise_after_reaching"], abs=1e-9)


def test_sample_parameters_depend_on_seed_and_index_only():
    a = StudySpec(samples=100, seed=3)
    b = StudySpec(samples=7, seed=3, distributions={"J": Fixed(1.0)})
    for i in range(7):
        pa, pb = a.sample_parameters(i), b.sample_parameters(i)
        assert pb["J"] == 1.0
        assert {n: pa[n] for n in ("I", "MgL", "k")} == {n: pb[n] for n in ("I", "MgL", "k")}
    assert StudySpec(samples=7, seed=4).sample_parameters(0) != a.sample_parameters(0)
    box = a.base.box
    draws = [a.sample_parameters(i) for i in range(100)]
    for n in ("I", "J", "MgL", "k"):
        v = [d[n] for d in draws]
        assert getattr(box.lower, n) <= min(v) and max(v) <= getattr(box.upper, n)
    tn = StudySpec(samples=50, seed=0, distributions={"k": TruncatedNormal(5.0, 3.0)})
    ks = [tn.sample_parameters(i)["k"] for i in range(50)]
    assert 2.5 <= min(ks) and max(ks) <= 7.5  # truncated to the box by default


def test_spec_round_trips_and_validates():
    spec = StudySpec(samples=3, seed=1, distributions={"MgL": TruncatedNormal(10, 2)},
                     controllers=("kwan-yeung", "spong"))
    assert spec.controllers == ("kwan_yeung", "spong")
    again = StudySpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec.replace(distributions=again.distributions) and \
        again.to_dict() == spec.to_dict()
    with pytest.raises(ConfigError, match="outside the parameter box"):
        StudySpec(samples=3, distributions={"k": Uniform(1.0, 9.0)})
    with pytest.raises(ConfigError, match="unknown parameter"):
        StudySpec(samples=3, distributions={"m": Fixed(1.0)})
    with pytest.raises(ConfigError, match="samples"):
        StudySpec(samples=0)
    with pytest.raises(ConfigError, match="controller"):
        StudySpec(samples=3, controllers=("pid",))
    with pytest.raises(ConfigError, match="mass"):
        StudySpec(samples=3, distributions={"k": TruncatedNormal(100.0, 1.0)})
    assert parse_distribution("normal:5:1") == TruncatedNormal(5.0, 1.0)
    assert parse_distribution("7.5") == Fixed(7.5)
    with pytest.raises(ConfigError, match="distribution"):
        parse_distribution("gamma:1")


def test_cli_both_controllers_with_figures(tmp_path, capsys):
    """Kwan-Yeung and Spong on the same samples (Spong sample by sample), figures written."""
    out = tmp_path / "mc"
    rc = cli_main(["montecarlo", "--samples", "4", "--seed", "2", "--t-final", "2",
                   "--controller", "both", "--backend", "serial", "--batch-size", "3",
                   "--param", "J=fixed:1.0", "--no-progress", "--out", str(out)])
    assert rc == 0
    data = load_samples(out)
    assert list(data["controller"]) == ["kwan_yeung", "spong"] * 4
    assert np.array_equal(data["seed"][0::2], data["seed"][1::2])  # same samples
    assert np.array_equal(data["k"][0::2], data["k"][1::2]) and np.all(data["J"] == 1.0)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["fraction_diverged"]) == {"kwan_yeung", "spong"}
    for name in ("e1_envelope.png", "metric_histograms.png", "metric_vs_parameter.png",
                 "controllers.png", "envelope.csv"):
        assert (out / name).stat().st_size > 0
    timing = summary["timing"]        # the start-up on its own line, not in the samples/s
    assert set(timing["startup_parts_s"]) == {"kwan_yeung", "spong"}
    assert timing["startup_s"] == pytest.approx(sum(timing["startup_parts_s"].values()), abs=2e-3)
    assert timing["samples_per_s"] == pytest.approx(4 / timing["sampling_s"], rel=1e-2)
    text = capsys.readouterr().out
    assert "start-up: building the diagrams ..." in text
    assert f"4 samples in {timing['sampling_s']:.1f} s" in text
    assert f"samples/s after {timing['startup_s']:.1f} s start-up" in text
    assert cli_main(["montecarlo", "--samples", "4", "--out", str(out), "--no-progress"]) == 2


def test_cli_out_defaults_under_results(tmp_path):
    """Without --out a study goes to ./results/montecarlo; a study file's out overrides that
    default and the command line's --out overrides the file."""
    from flexjoint_drake.cli import build_parser
    from flexjoint_drake.study.cli import DEFAULT_OUT, resolved_options
    parse = build_parser().parse_args
    assert DEFAULT_OUT == "results/montecarlo"
    assert resolved_options(parse(["montecarlo"]))[0]["out"] == DEFAULT_OUT
    study = tmp_path / "study.toml"
    study.write_text('[study]\nout = "from_file"\n')
    assert resolved_options(parse(["montecarlo", "--study", str(study)]))[0]["out"] == "from_file"
    assert resolved_options(parse(["montecarlo", "--study", str(study),
                                   "--out", "cli"]))[0]["out"] == "cli"


def _study_data(out, spec):
    """{controller: {column: array}} of a study's samples, as summarize_study reads them."""
    data = load_samples(out)
    return {c: {k: v[data["controller"] == c] for k, v in data.items()} for c in spec.controllers}


def _left_out(fig) -> str:
    return "\n".join(t.get_text() for t in fig.texts if t.get_gid() == "left_out")


def test_study_figures_drop_what_has_nothing_to_draw_and_say_so():
    """A metric identically 0 (V's rise, when V never rises) gets no histogram (one bar on
    [0, 1e-12]) and no scatter row; without diverged samples the divergence-time row
    ("no diverged samples" in every panel) is gone too; a line at the bottom says so."""
    from flexjoint_drake.study import plots
    rng = np.random.default_rng(0)
    n = 20
    columns = {m: rng.uniform(1.0, 2.0, n) for m in METRIC_NAMES}
    columns.update({p: rng.uniform(0.5, 1.5, n) for p in ("I", "J", "MgL", "k")},
                   V_rise_after_reaching=np.zeros(n), divergence_time=np.full(n, np.nan),
                   status=np.array(["ok"] * n))
    spec = StudySpec(samples=n)
    per = {"kwan_yeung": columns}
    summary = {"counts": {"kwan_yeung": {"ok": n, "diverged": 0, "error": 0}},
               "drivers": {"kwan_yeung": {m: {p: 0.1 for p in spec.varied}
                                          for m in list(METRIC_NAMES) + ["divergence_time"]}}}
    rise = plots.METRIC_LABELS["V_rise_after_reaching"]
    fig = plots._plot_histograms(None, spec, per, None, summary)
    titles = [ax.get_title() for ax in fig.axes if ax.axison]
    assert rise not in titles and len(titles) == len(METRIC_NAMES)  # 6 metrics + status
    assert f"{rise}: 0 for all {n} ok samples" in _left_out(fig)
    fig = plots._plot_scatter(None, spec, per, None, summary)
    assert len(fig.axes) == (len(METRIC_NAMES) - 1) * len(spec.varied)  # rise, divergence out
    assert "divergence time [s]: no diverged samples" in _left_out(fig)
    ylabels = [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel()]
    assert rise not in ylabels and not any("divergence" in y for y in ylabels)
    for ax in fig.axes:
        # 9 pt titles and labels, 8 pt ticks: read at the figure's 100 dpi (was 7 pt)
        assert ax.title.get_fontsize() >= 9 and ax.yaxis.label.get_fontsize() >= 9
        assert all(t.get_fontsize() >= 8 for t in ax.get_xticklabels())
    assert [ax.get_xlabel() for ax in fig.axes[-4:]] == [
        "link inertia I [kg m^2]", "motor inertia J [kg m^2]", "gravity moment MgL [N m]",
        "joint stiffness k [N m/rad]"]


def test_study_figure_titles_fit_their_figures(reference):
    """The envelope's title (one controller: a 6.5-inch figure) is wrapped, not cut off."""
    from flexjoint_drake.study import plots
    out, summary = reference
    envelopes = {c: plots.envelope(out, SPEC, c) for c in SPEC.controllers}
    per = _study_data(out, SPEC)
    for draw in (plots._plot_envelope, plots._plot_histograms, plots._plot_scatter):
        fig = draw(out, SPEC, per, envelopes, summary)
        fig.canvas.draw()
        box = fig._suptitle.get_window_extent()
        assert 0.0 <= box.x0 and box.x1 <= fig.bbox.width, draw.__name__
        for ax in fig.axes:  # and it does not run into the panels' titles
            assert ax.title.get_window_extent().y1 <= box.y0 + 1.0, draw.__name__  # 1 px: rounding


def test_reused_ensemble_diagram_is_bitwise_fresh():
    """A worker reuses one diagram per batch size; a fresh context must carry the new plants
    (also for on_surface, whose initial q2, q2' depend on the true parameters)."""
    from flexjoint_drake import InitialState
    from flexjoint_drake.ensemble import build_ensemble_system
    cfg = KwanYeungConfig(initial=InitialState(q1dot=1.0, on_surface=True),
                          simulation=SimulationOptions(t_final=1.0))
    spec = StudySpec(samples=6, seed=9)
    first = [PlantParameters(**spec.sample_parameters(i)) for i in range(3)]
    second = [PlantParameters(**spec.sample_parameters(i)) for i in range(3, 6)]
    system = build_ensemble_system(cfg, first)
    simulate_ensemble(cfg, first, system=system)
    reused = simulate_ensemble(cfg, second, system=system)
    fresh = simulate_ensemble(cfg, second)
    assert np.array_equal(reused.e1, fresh.e1)
    for m in METRIC_NAMES:
        assert np.array_equal(reused.metrics[m], fresh.metrics[m], equal_nan=True)
    with pytest.raises(ValueError, match="built for 3 samples"):
        simulate_ensemble(cfg, second[:2], system=system)


def _ensemble_arrays(res):
    return dict(t=res.t, e1=res.e1, divergence_time=res.divergence_time,
                **{m: res.metrics[m] for m in METRIC_NAMES})


@pytest.mark.parametrize("case", ["divergences", "one_sample", "odd_grid"])
def test_numpy_stepper_equals_simulator_bitwise(case):
    """The numpy RK3 loop against Drake's Simulator (fixed-step RK3), the reference.

    Tolerance: none, bitwise. The loop repeats the Simulator's floating-point
    operations in the same order (RK3 tableau summed as PlusEqScaled sums, the
    same step sizes and log times, the guard called at the same times), so any
    difference at all means it has drifted from Drake. Cases: samples that
    diverge and are frozen mid-run (the reference study's spec, valid I only);
    a single sample (no freeze: the run stops); a log period that is not a
    multiple of the step and a t_final that is not a multiple of the log period
    (shortened and stretched steps, no log at t_final).
    """
    if case == "odd_grid":
        spec = StudySpec(samples=5, seed=3, base=KwanYeungConfig(
            simulation=SimulationOptions(t_final=0.537, log_period=0.007)))
        h, plants = 3e-3, [PlantParameters(**spec.sample_parameters(i)) for i in range(5)]
    else:
        spec = SPEC.replace(distributions={"I": Uniform(0.05, 1.1)})
        plants = [PlantParameters(**spec.sample_parameters(i)) for i in range(12)]
        h, plants = None, plants[:1] if case == "one_sample" else plants
    runs = {s: simulate_ensemble(spec.base, plants, fixed_step=h, stepper=s)
            for s in ("simulator", "numpy")}
    ref, fast = (_ensemble_arrays(runs[s]) for s in ("simulator", "numpy"))
    for name in ref:
        assert np.array_equal(ref[name], fast[name], equal_nan=True), name
    assert runs["numpy"].divergence_reason == runs["simulator"].divergence_reason
    assert runs["numpy"].steps == runs["simulator"].steps
    assert runs["numpy"].extra["stepper"] == "numpy"
    if case == "divergences":  # the case exercises freezing: some, not all, samples diverge
        assert 0 < runs["numpy"].diverged.sum() < len(plants)


def test_study_csv_same_with_simulator_stepper(reference, tmp_path, monkeypatch):
    """samples.csv does not depend on the stepper: the Simulator path writes the same bytes."""
    from flexjoint_drake import ensemble
    monkeypatch.setattr(worker, "default_stepper",
                        lambda integrator, stepper=None: ensemble.default_stepper(integrator,
                                                                                  "simulator"))
    _study(tmp_path, batch_size=5)
    _same_files(reference[0], tmp_path)


def test_stepper_choice_is_checked():
    from flexjoint_drake.ensemble import build_ensemble_system, default_stepper
    assert default_stepper("runge_kutta3") == "numpy"
    assert default_stepper("runge_kutta2") == "simulator"
    with pytest.raises(ValueError, match="RK3 only"):
        default_stepper("runge_kutta5", "numpy")
    with pytest.raises(ValueError, match="stepper must be"):
        default_stepper("runge_kutta3", "scipy")
    cfg = KwanYeungConfig(simulation=SimulationOptions(t_final=0.1))
    plants = [PlantParameters(), PlantParameters(k=6.0)]
    sinkless = build_ensemble_system(cfg, plants)  # numpy stepper: no log sinks
    assert not sinkless.logs
    with pytest.raises(ValueError, match="no log sinks"):
        simulate_ensemble(cfg, plants, system=sinkless, stepper="simulator")


def test_auto_batch_is_balanced_over_workers(monkeypatch):
    monkeypatch.setattr(run, "MAX_AUTO_BATCH", 100)
    assert run._auto_batch(1000, 2) == 100
    assert run._auto_batch(450, 2) == 75       # 6 batches: 3 per worker, none short
    assert run._auto_batch(150, 2) == 75
    assert run._auto_batch(7, 4) == 2
    assert run._auto_batch(1, 2) == 1


def test_spong_numpy_stepper_equals_simulator_bitwise():
    """Spong ensembles on the numpy RK3 loop against Drake's Simulator: bitwise (as for
    Kwan-Yeung above; any difference means the loop drifted from Drake). At the paper's
    k = 7.5 Spong diverges, so the samples exercise the per-sample freeze too."""
    from flexjoint_drake.spong import SpongConfig, simulate_spong_ensemble
    cfg = SpongConfig(simulation=SimulationOptions(t_final=4.0))
    spec = SPEC.replace(distributions={"k": Uniform(2.5, 12.0)})
    plants = [PlantParameters(**spec.sample_parameters(i)) for i in range(8)]
    runs = {s: simulate_spong_ensemble(cfg, plants, stepper=s) for s in ("simulator", "numpy")}
    ref, fast = (_ensemble_arrays(runs[s]) for s in ("simulator", "numpy"))
    for name in ref:
        assert np.array_equal(ref[name], fast[name], equal_nan=True), name
    assert runs["numpy"].divergence_reason == runs["simulator"].divergence_reason
    assert runs["numpy"].steps == runs["simulator"].steps
    assert runs["numpy"].diverged.any()


def test_cli_says_what_to_try_when_every_sample_diverged(tmp_path, monkeypatch, capsys):
    """A study whose every sample diverged ends with advice on the fixed step (the usual
    cause with a stiffer or lighter arm than the examples), naming the step it used."""
    from flexjoint_drake.study import cli as study_cli

    def all_diverged(spec, out, **kw):
        c = spec.controllers[0]
        q = {m: {"q50": None, "q95": None} for m in METRIC_NAMES}
        return {"study": {"fixed_step": 0.002}, "counts": {c: {"ok": 0, "diverged": 3, "error": 0}},
                "quantiles": {c: q}, "reaching_condition": {},
                "timing": {"samples_this_run": 3, "sampling_s": 0.1, "samples_per_s": 30.0,
                           "startup_s": 0.1, "workers": 1, "batch_size": 3}, "files": []}

    monkeypatch.setattr(study_cli, "run_study", all_diverged)
    assert cli_main(["montecarlo", "--samples", "3", "--out", str(tmp_path / "s"),
                     "--no-plot", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "every sample diverged" in out and "fixed step 0.002 s" in out
    assert "--fixed-step" in out
