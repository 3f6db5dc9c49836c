"""The Backend object (flexjoint_drake/backend.py): validation, its default from the
environment, and diagrams built with different back ends in one process."""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake import Backend
from flexjoint_drake import backend as backend_module

ENV = ("FLEXJOINT_DRAKE_REGRESSOR", "FLEXJOINT_DRAKE_COMPILE", "FLEXJOINT_DRAKE_JIT")


@pytest.fixture
def clean_env(monkeypatch):
    for name in ENV:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def _missing(*modules):
    real = backend_module._importable
    return lambda name: False if name in modules else real(name)


def test_validation_names_the_field_and_the_choices(monkeypatch):
    with pytest.raises(ValueError, match=r"Backend.laws must be one of \('compiled', 'casadi-vm', "
                                         r"'numpy'\), got 'fortran'"):
        Backend("fortran")
    with pytest.raises(TypeError, match="Backend.kernels must be True or False"):
        Backend("numpy", kernels="yes")
    with pytest.raises(ValueError, match="Backend.compiler is for laws='compiled'"):
        Backend("numpy", compiler="/usr/bin/cc")
    monkeypatch.setattr(backend_module, "_importable", _missing("casadi", "numba"))
    for laws in ("compiled", "casadi-vm"):
        with pytest.raises(ImportError, match=f"Backend\\(laws='{laws}'\\) needs casadi"):
            Backend(laws)
    with pytest.raises(ImportError, match=r"Backend\(kernels=True\) needs numba"):
        Backend("numpy", kernels=True)
    assert Backend("numpy") == Backend("numpy", kernels=False)     # needs neither


def test_compiled_needs_a_compiler(monkeypatch):
    pytest.importorskip("casadi")
    monkeypatch.setattr(backend_module, "find_compiler", lambda: None)
    with pytest.raises(ValueError, match="needs a C compiler"):
        Backend("compiled")
    assert Backend("compiled", compiler="/opt/cc").compiler == "/opt/cc"   # given: kept


def test_default_is_the_fastest_available(clean_env):
    b = Backend.default()
    casadi, numba = backend_module._importable("casadi"), backend_module._importable("numba")
    cc = backend_module.find_compiler()
    assert b.laws == ("numpy" if not casadi else "compiled" if cc else "casadi-vm")
    assert b.kernels == numba
    assert Backend.fastest() == b
    clean_env.setattr(backend_module, "_importable", _missing("casadi", "numba"))
    assert Backend.default() == Backend("numpy", kernels=False)


def test_default_honours_each_environment_variable(clean_env):
    pytest.importorskip("casadi")
    pytest.importorskip("numba")
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "numpy")
    assert Backend.default().laws == "numpy"
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "casadi")
    assert Backend.default().casadi
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "fortran")
    with pytest.raises(ValueError, match="FLEXJOINT_DRAKE_REGRESSOR must be one of"):
        Backend.default()
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "auto")
    clean_env.setenv("FLEXJOINT_DRAKE_COMPILE", "never")
    assert Backend.default().laws == "casadi-vm"
    clean_env.setenv("FLEXJOINT_DRAKE_COMPILE", "sometimes")
    with pytest.raises(ValueError, match="FLEXJOINT_DRAKE_COMPILE must be one of"):
        Backend.default()
    clean_env.delenv("FLEXJOINT_DRAKE_COMPILE")
    clean_env.setenv("FLEXJOINT_DRAKE_JIT", "0")
    assert not Backend.default().kernels
    clean_env.setenv("FLEXJOINT_DRAKE_JIT", "1")
    assert Backend.default().kernels
    # casadi asked for but missing
    clean_env.setattr(backend_module, "_importable", _missing("casadi"))
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "casadi")
    with pytest.raises(ImportError, match="FLEXJOINT_DRAKE_REGRESSOR=casadi"):
        Backend.default()
    clean_env.setenv("FLEXJOINT_DRAKE_REGRESSOR", "auto")
    assert Backend.default().laws == "numpy"


def test_describe():
    assert str(Backend("numpy")) == "numpy laws, no kernels"
    pytest.importorskip("casadi")
    assert Backend("compiled", compiler="/usr/bin/gcc").describe().startswith("compiled CasADi laws (gcc)")
    if backend_module._importable("numba"):
        assert str(Backend("casadi-vm", kernels=True)) == "CasADi virtual-machine laws, numba kernels"


def test_builders_refuse_other_objects():
    from flexjoint_drake import build_kwan_yeung_diagram
    with pytest.raises(TypeError, match="backend must be a Backend"):
        build_kwan_yeung_diagram(backend="numpy")


def test_two_diagrams_with_different_backends_in_one_process(monkeypatch):
    """A numpy-built and a compiled-built 2-link diagram, alive together, each run their own
    route: the same time derivatives and outputs to rounding (1e-11 of the scale: QR against
    LU on D of cond <~ 1e2, the sums in another order), and the numpy one never calls a
    CasADi function, before or after the compiled one has run."""
    from conftest import casadi_backend

    from flexjoint_drake import compile_cache
    from flexjoint_drake.nlink import NLinkBox, build_nlink_diagram
    from flexjoint_drake.rigid import FlexibleArm, MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf
    casadi = casadi_backend()
    nom = PlanarTwoLinkParameters()
    nominal = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom)), J=[1.0, 1.0], K=20.0)
    true = FlexibleArm(MultibodyArm.from_string(planar_two_link_urdf(nom.replace(m1=1.02))),
                       J=[1.03, 1.03], K=21.0)
    box = NLinkBox.around(nominal.rigid.theta(), nominal.J, 20.0, theta_rel=0.03, J_rel=0.05,
                          k_rel=0.03)
    systems = {b.laws: build_nlink_diagram(true, nominal, box=box, backend=b)
               for b in (Backend("numpy"), casadi)}
    assert systems["numpy"].plant.backend == Backend("numpy")
    calls = []
    for name in ("__call__", "into"):
        real = getattr(compile_cache._Compiled, name)
        monkeypatch.setattr(compile_cache._Compiled, name,
                            lambda self, *a, _real=real: calls.append(1) or _real(self, *a))

    def evaluate(system):
        ctx = system.create_context(q1=[0.2, -0.1], q1dot=[0.3, 0.1])
        ctx.SetTime(0.4)
        out = [system.diagram.EvalTimeDerivatives(ctx).CopyToVector()]
        for sub in (system.plant, system.estimator, system.reference, system.monitor):
            c = sub.GetMyContextFromRoot(ctx)
            out += [sub.get_output_port(i).Eval(c) for i in range(sub.num_output_ports())]
        return out

    ref = evaluate(systems["numpy"])
    assert not calls
    got = evaluate(systems[casadi.laws])
    assert calls
    calls.clear()
    assert all(np.array_equal(a, b) for a, b in zip(ref, evaluate(systems["numpy"])))
    assert not calls
    for a, b in zip(ref, got):
        assert np.abs(a - b).max() <= 1e-11 * max(1.0, np.abs(a).max())
