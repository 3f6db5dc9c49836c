"""A new user's first hour (issue 16): input errors end in one line, exit 2, no traceback.

Two checks over every command: an output folder that cannot be written fails before any
simulation, fast; and a table of bad inputs across the commands, each refused with exit
status 2 and a ``flexjoint-drake: error:`` line, never a Python traceback.
"""

from __future__ import annotations

import re
import time

import pytest

from flexjoint_drake.cli import main


def _run(argv):
    """The exit status of the command line ``argv``: argparse's errors raise SystemExit,
    the library's are returned."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


COMMANDS = {
    "reproduce": ["reproduce"],
    "simulate": ["simulate"],
    "simulate two-link": ["simulate", "--model", "two-link"],
    "montecarlo": ["montecarlo", "--samples", "10"],
    "montecarlo two-link": ["montecarlo", "--model", "two-link", "--samples", "10"],
    "two-link-example": ["two-link-example"],
    "stability-map": ["stability-map"],
}


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unwritable_out_fails_first_in_one_line(command, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    for out in ("/proc/x", str(afile)):
        t0 = time.perf_counter()
        assert _run(COMMANDS[command] + ["--out", out]) == 2
        elapsed = time.perf_counter() - t0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"flexjoint-drake: error: cannot write --out {out}")
        # the 3 s: the check comes before building or simulating anything
        assert elapsed < 3.0, elapsed


BAD_INPUTS = [
    # (command line, words the one-line message must contain)
    (["simulate", "--stiffness", "0"], ["> 0"]),
    (["simulate", "--stiffness", "100"], ["--box-k0"]),
    (["simulate", "--boundary-layer", "-0.1"], ["> 0"]),
    (["simulate", "--dead-zone", "wide"], ["--dead-zone"]),
    (["simulate", "--t-final", "nan"], ["finite"]),
    (["simulate", "--stifness", "5"], ["did you mean --stiffness?"]),
    (["simulate", "--model", "nosuch"], ["--model must be one-link, two-link or"]),
    (["simulate", "--model", "/no/such/arm.urdf"], ["arm.urdf"]),
    (["simulate", "--model", "two-link", "--q1-0", "0.1"], ["--q1-0"]),
    (["simulate", "--model", "two-link", "--t-final", "nan"], ["--t-final must be finite"]),
    (["simulate", "--model", "two-link", "--log-period", "-1"], ["--log-period must be finite"]),
    (["simulate", "--model", "two-link", "--uncertainty", "mass=abc"], ["mass"]),
    (["simulate", "--model", "two-link", "--uncertainty", "mass=0.05", "--true-arm", "vertx"],
     ["--true-arm takes"]),
    (["simulate", "--model", "two-link", "--uncertainty", "mass=0.05", "--true-arm", "random:x"],
     ["random:I"]),
    (["simulate", "--model", "two-link", "--true-arm", "random"], ["--true-arm needs --uncertainty"]),
    (["simulate", "--uncertainty", "mass=0.1"], ["--uncertainty does not apply"]),
    (["montecarlo", "--samples", "0"], ["samples must be an integer >= 1"]),
    (["montecarlo", "--param", "I=bogus"], ["cannot read distribution 'bogus'"]),
    (["montecarlo", "--param", "Q=uniform"], ["Q"]),
    (["montecarlo", "--case", "2"], ["--case does not apply"]),
    (["montecarlo", "--model", "two-link", "--param", "I=uniform"], ["--param does not apply"]),
    (["montecarlo", "--uncertainty", "mass=0.05"], ["--uncertainty does not apply"]),
    (["montecarlo", "--study", "/no/such/study.toml"], ["--study"]),
    (["montecarlo", "--sampels", "5"], ["did you mean --samples?"]),
    (["montecarlo", "--stifness", "5"], ["--stiffness is an option of `simulate`"]),
    (["reproduce", "--bogus"], ["unrecognized arguments"]),
    (["two-link-example", "--cases", "4"], ["--cases"]),
    (["stability-map", "--t-final", "nan"], ["t_final must be finite"]),
    (["frobnicate"], ["invalid choice"]),
]


def test_the_table_has_at_least_25_bad_inputs_across_commands():
    assert len(BAD_INPUTS) >= 25
    assert {argv[0] for argv, _ in BAD_INPUTS} >= {"simulate", "montecarlo", "reproduce",
                                                     "two-link-example", "stability-map"}


@pytest.mark.parametrize("argv, words", BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_no_traceback(argv, words, tmp_path, capsys):
    out = [] if argv[0] == "frobnicate" else ["--out", str(tmp_path / "out")]
    assert _run(argv + out) == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "Traceback" not in captured.out
    # the program's (or a sub-command's, from argparse) one error line
    assert re.search(r"^flexjoint-drake( [a-z-]+)?: error: ", captured.err, re.M), captured.err
    for w in words:
        assert w in captured.err, captured.err
