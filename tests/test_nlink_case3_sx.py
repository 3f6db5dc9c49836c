"""The Case 3 reference law's regressors on SX (nlink/fused.py, _craig_regressors) against
craig.craig_regressors in numpy: the identities they use (D = D^T, Yqv[k] = Yvq[k],
D' = C + C^T, Y linear in a, T from the blocks without gravity), checked on the planar
2-link arm and on chain7, on CasADi's virtual machine (nothing compiled)."""

from __future__ import annotations

import numpy as np
import pytest

from flexjoint_drake.nlink import craig
from flexjoint_drake.rigid import MultibodyArm, PlanarTwoLinkParameters, planar_two_link_urdf


def _arm(name):
    if name == "two-link":
        return MultibodyArm.from_string(planar_two_link_urdf(PlanarTwoLinkParameters()))
    return MultibodyArm.chain7()


@pytest.mark.parametrize("name", ["two-link", "chain7"])
def test_sx_case3_regressors_equal_the_numpy_route(name):
    """Each entry of the SX dict, and its callables T_times, D1_jet and C_rows, equals the
    numpy bundle's quantity (the einsums of craig._t_times, _d1_hat_jet, _c_rows).

    1e-12 of each quantity's scale: the same values by other sums (T from the gravity-free
    block instead of Y(e_k) - Y(0), T[i, k] from column i's point, C by D' - C^T, products
    Y theta_i instead of contracting Y); measured <= 4e-15 (2-link and chain7).
    """
    ca = pytest.importorskip("casadi")
    from flexjoint_drake import Backend
    from flexjoint_drake.nlink import fused
    from flexjoint_drake.rigid import fast
    reg = _arm(name).regressor_model
    n = reg.n
    mask = craig.active_columns(reg)
    cr = fast.for_regressor(reg, Backend("casadi-vm"))
    s = ca.SX.sym("s", 6 * n)
    th_s = ca.SX.sym("th", int(mask.sum()))
    x_s = ca.SX.sym("x", n)
    args = [fused._elements(s[i * n:(i + 1) * n]) for i in range(6)]
    R = fused._craig_regressors(cr, ca, *args)
    th = craig._scatter(mask, fused._elements(th_s))
    M, Dd = R["D1_jet"](th)
    outs = {key: R[key] for key in ("T", "Y1m", "Y1m_d0", "Yb", "Yc", "Yc_d", "Yc_dd0")}
    outs.update(T_times=R["T_times"](fused._elements(x_s)), M=M, Dd=Dd, C_rows=R["C_rows"](th, Dd))
    names = list(outs)
    f = ca.Function("f", [s, th_s, x_s], [fused._column(ca, np.ravel(outs[k])) for k in names])
    rng = np.random.default_rng(21)
    for _ in range(3):
        a, theta, x = rng.uniform(-1, 1, (6, n)), rng.uniform(0.5, 1.5, int(mask.sum())), rng.uniform(-1, 1, n)
        ref = craig.craig_regressors(reg, *a, backend=Backend("numpy"))
        blocks = craig._scatter(mask, theta)
        want = {key: ref[key] for key in ("T", "Y1m", "Y1m_d0", "Yb", "Yc", "Yc_d", "Yc_dd0")}
        want.update(T_times=craig._t_times(ref, x), C_rows=craig._c_rows(ref, blocks, None))
        want["M"], want["Dd"] = craig._d1_hat_jet(ref, blocks)
        got = f(np.ravel(a), theta, x)
        for key, value in zip(names, got):
            value = np.array(value).reshape(np.shape(want[key]))
            scale = max(1.0, np.abs(want[key]).max())
            assert np.abs(value - want[key]).max() <= 1e-12 * scale, (name, key)
