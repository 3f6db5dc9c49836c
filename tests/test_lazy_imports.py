"""The one-link example does not load the n-link machinery: `import flexjoint_drake`, the
command line and a one-link study leave Drake's multibody parser and the n-link laws
unimported (they cost ~0.2 s of every start), and the n-link names still resolve on use."""

import subprocess
import sys
import textwrap

import pytest

#: Modules only n-link arms need.
HEAVY = ("pydrake.multibody.parsing", "flexjoint_drake.rigid.multibody",
         "flexjoint_drake.nlink.diagram", "flexjoint_drake.nlink.config")


def _loaded_after(code: str) -> set:
    script = textwrap.dedent(code) + textwrap.dedent(f"""
        import sys
        print("LOADED", *[m for m in {HEAVY!r} if m in sys.modules])
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split("LOADED")[1].split())


def test_package_and_command_line_imports_leave_the_nlink_laws_out():
    assert _loaded_after("import flexjoint_drake, flexjoint_drake.cli, "
                         "flexjoint_drake.study.cli") == set()


def test_a_one_link_run_and_study_leave_the_nlink_laws_out(tmp_path):
    assert _loaded_after(f"""
        from flexjoint_drake import KwanYeungConfig, SimulationOptions, simulate
        simulate(KwanYeungConfig(simulation=SimulationOptions(t_final=0.2)))
        from flexjoint_drake.cli import main
        assert main(["montecarlo", "--samples", "2", "--t-final", "0.2", "--no-plot",
                     "--no-progress", "--out", {str(tmp_path / "s")!r}]) == 0
    """) == set()


def test_nlink_names_resolve_on_first_use():
    """The package's names import their module when first used (this process may have
    imported them already; the subprocess above checks the laziness)."""
    import flexjoint_drake.nlink as nlink
    from flexjoint_drake.closed_loop import CONFIG_TYPES
    from flexjoint_drake.nlink.config import NLinkConfig
    assert nlink.NLinkConfig is NLinkConfig and NLinkConfig in CONFIG_TYPES
    assert set(nlink.__all__) <= set(dir(nlink))
    for name in nlink.__all__:
        assert getattr(nlink, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'NLinkConfg'"):
        nlink.NLinkConfg
