"""The garbage collector's freeze (flexjoint_drake._process): only in a process that runs one
command, never in a notebook or in a test that calls the command line as a function."""

import gc
import subprocess
import sys
import textwrap

from flexjoint_drake import _process
from flexjoint_drake.cli import main


def test_freeze_acts_only_in_a_claimed_process(monkeypatch):
    monkeypatch.setattr(_process, "_owned", False)
    before = gc.get_freeze_count()
    assert _process.freeze_long_lived() is False
    assert gc.get_freeze_count() == before          # nothing frozen in this test process
    monkeypatch.setattr(_process, "_owned", True)
    try:
        assert _process.freeze_long_lived() is True
        assert gc.get_freeze_count() > before
    finally:
        gc.unfreeze()                               # give this process its objects back


def test_main_with_arguments_does_not_claim_the_process(tmp_path, monkeypatch):
    monkeypatch.setattr(_process, "_owned", False)
    before = gc.get_freeze_count()
    assert main(["montecarlo", "--samples", "2", "--t-final", "0.5", "--out",
                 str(tmp_path / "s"), "--no-plot", "--no-progress"]) == 0
    assert not _process._owned
    assert gc.get_freeze_count() == before


def test_the_console_command_freezes_after_imports_and_after_start_up(tmp_path):
    """`python -m flexjoint_drake` (main() without arguments) claims its process: it freezes
    the objects of its imports before the command runs, and a study freezes its diagram
    after the start-up, before sampling."""
    script = textwrap.dedent(f"""
        import gc, sys
        events = []
        real_freeze = gc.freeze
        def freeze():
            real_freeze()
            events.append(("freeze", gc.get_freeze_count()))
        gc.freeze = freeze
        import flexjoint_drake.study.cli as scli
        real_run = scli.run_study
        def run_study(*a, **k):
            events.append(("sampling", gc.get_freeze_count()))
            return real_run(*a, **k)
        scli.run_study = run_study
        from flexjoint_drake import cli
        sys.argv = ["flexjoint-drake", "montecarlo", "--samples", "2", "--t-final", "0.5",
                    "--out", {str(tmp_path / "s")!r}, "--no-plot", "--no-progress"]
        rc = cli.main()
        print("RESULT", rc, *(f"{{k}}:{{n}}" for k, n in events))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    rc, *events = out.stdout.split("RESULT")[1].split()
    assert rc == "0"
    kinds = [e.split(":")[0] for e in events]
    counts = [int(e.split(":")[1]) for e in events]
    assert kinds == ["freeze", "freeze", "sampling"]
    # the package's imports alone track ~10^5 objects; 10^4 is not reached without them
    assert counts[0] > 10_000
    assert counts[1] > counts[0]              # the start-up's diagram and laws added
    assert counts[2] == counts[1]
