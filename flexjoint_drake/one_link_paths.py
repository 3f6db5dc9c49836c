"""The paper's one-link example on both paths, compared: ``python -m flexjoint_drake.one_link_paths``.

The one-link closed forms (``simulate(KwanYeungConfig())``) against the generic n-link
laws on the same run (:func:`~flexjoint_drake.nlink.one_link.one_link_nlink_config`: the
pendulum URDF, n = 1, p = 2), for each choice of the n-link bound F. The numbers of
tests/test_one_link_as_nlink.py and of the README's "The paper's example as n = 1".
"""

from __future__ import annotations

import warnings

import numpy as np

from .closed_loop import simulate
from .config import KwanYeungConfig
from .nlink.one_link import PAPER_ORDER, one_link_nlink_config

__all__ = ["compare"]


def compare(config: KwanYeungConfig = KwanYeungConfig(), f_bounds=("vertices", "certified", "linear"),
            backend=None) -> list[dict]:
    """The one-link run of ``config`` against its n-link translation for each ``f_bound``:
    one row per path with steps, reaching time [s], the largest differences from the
    one-link run of e1 [rad], u [N m], sigma [rad/s], theta_hat (the paper's order) and V,
    and max |e1| over the last second [rad] (the numbers of tests/test_one_link_as_nlink.py).
    ``backend``: the n-link laws' route (None: the default)."""
    def flat(x):
        return np.asarray(x, float).reshape(len(x), -1)[:, 0]

    def last_second(r):
        return float(np.max(np.abs(flat(r["e1"])[r.t >= r.t[-1] - 1.0])))

    ref = simulate(config)
    th_ref = np.column_stack([ref["theta_hat_1"], ref["theta_hat_2"]])
    rows = [dict(path="one-link", steps=ref.steps, reaching_time=ref.reaching_time,
                 last_second_e1=last_second(ref))]
    for f_bound in f_bounds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)        # the uncertified bounds' warning
            r = simulate(one_link_nlink_config(config, f_bound=f_bound), backend=backend)
        row = dict(path=f"n-link {f_bound}", steps=r.steps, reaching_time=r.reaching_time,
                   last_second_e1=last_second(r))
        same_t = len(r.t) == len(ref.t) and np.allclose(r.t, ref.t)
        for name in ("e1", "u", "sigma", "V"):
            x = flat(r[name]) if same_t else np.interp(ref.t, r.t, flat(r[name]))
            row[f"max_d{name}"] = float(np.max(np.abs(x - flat(ref[name]))))
        th = np.asarray(r["theta_hat"])[:, :2][:, PAPER_ORDER]
        if same_t:
            row["max_dtheta_hat"] = float(np.max(np.abs(th - th_ref)))
        rows.append(row)
    return rows


def main() -> None:
    """``python -m flexjoint_drake.one_link_paths``: :func:`compare` on the paper's run, printed."""
    for row in compare():
        print("  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in row.items()))


if __name__ == "__main__":
    main()
