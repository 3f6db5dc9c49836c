"""The package's layering holds: no import cycle and no module importing from a layer above it.

The contract is import-linter's, in pyproject.toml ([tool.importlinter]); function-level
imports count. The second test shows that the same checker fails on a cycle, so the first
cannot pass by accident (an empty graph, a contract that checks nothing).
"""

from pathlib import Path

import pytest

importlinter_cli = pytest.importorskip("importlinter.cli")

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_of_the_package_are_kept(capsys):
    status = importlinter_cli.lint_imports(config_filename=str(ROOT / "pyproject.toml"),
                                           no_cache=True)
    out = capsys.readouterr().out
    assert status == 0, out
    assert "Contracts: 2 kept, 0 broken." in out


def test_the_checker_finds_a_cycle(tmp_path, monkeypatch, capsys):
    pkg = tmp_path / "cyclic_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from . import b\n")   # a function-level import
    (pkg / "b.py").write_text("from . import a\n")
    (tmp_path / "setup.cfg").write_text(
        "[importlinter]\nroot_package = cyclic_pkg\n\n"
        "[importlinter:contract:1]\nname = acyclic\ntype = acyclic_siblings\n"
        "ancestors = cyclic_pkg\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    status = importlinter_cli.lint_imports(config_filename=str(tmp_path / "setup.cfg"),
                                           no_cache=True)
    assert status != 0 and "BROKEN" in capsys.readouterr().out
