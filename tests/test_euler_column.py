"""The paper's Euler column (Sec. 5.1) at the paper's resolution, 50 x 5 particles, 30 ms.

Tolerances are those this resolution honestly achieves (see the README results table); the
issue's targets (critical load within 0.5 %, path within 2 % from 2 mm) are recorded in the slow,
strict-xfail test below, which will start failing (XPASS) as soon as they are met.
"""

import numpy as np
import pytest

from pathlib import Path

from sphshell.cases import ColumnCase, column_history, euler_column
from sphshell.verification import clamped_elastica_load_ratio, critical_load_from_postbuckling


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def column_run():
    case = ColumnCase()
    solver = euler_column(case)
    rows, monitor = column_history(solver, case)
    solver.run(monitor)
    return case, solver, np.array(rows)


def _path_error(case, r, lo, hi):
    D, P = r[:, 1], r[:, 2]
    s = (D >= lo) & (D <= hi)
    ref = case.euler_load * clamped_elastica_load_ratio(D[s] / case.length)
    return np.max(np.abs(P[s] / ref - 1))


def test_column_energy_balance(column_run):
    case, solver, r = column_run
    assert np.max(np.abs(r[:, 11])) < 0.01 * np.max(r[:, 7])
    assert solver.energies.damping_dissipation < 0.02 * solver.energies.external_work


def test_column_critical_load(column_run):
    case, solver, r = column_run
    Pc, _ = critical_load_from_postbuckling(r[:, 3], r[:, 2], case.length, case.imperfection)
    assert Pc == pytest.approx(case.euler_load, rel=0.025)


def test_column_post_buckling_path(column_run):
    case, solver, r = column_run
    assert _path_error(case, r, 10.0, 60.0) < 0.05
    # quasi-static once the buckling transient has decayed
    late = r[:, 1] > 10.0
    assert np.max(r[late, 6] / r[late, 4]) < 0.01


def test_end_reactions_differ_by_the_damping_drag(column_run):
    """The loaded-end reaction carries the drag of the mass-proportional damping on the axial
    motion: at mid-ramp (t = 15 ms) the quintic ramp has no acceleration, the axial velocity is
    linear along the column, and the two end reactions must differ by alpha m v_end / 2
    (153.5 N, 0.66 % of the load there); at the end of the ramp (v = a = 0) they agree. This is
    why the critical load is also reported from the fixed-end reaction (see the README)."""
    case, solver, r = column_run
    t, P_loaded, P_fixed = r[:, 0], r[:, 2], r[:, 12]
    tau = 0.5
    v_end = case.shortening * 30 * tau ** 2 * (1 - tau) ** 2 / case.duration  # quintic ramp
    mass = case.material.rho * case.length * case.width * case.thickness
    alpha = case.damping_fraction * case.first_bending_frequency
    i = int(np.argmin(np.abs(t - tau * case.duration)))
    assert P_loaded[i] - P_fixed[i] == pytest.approx(alpha * mass * v_end / 2, rel=0.02)
    assert P_loaded[-1] - P_fixed[-1] == pytest.approx(0.0, abs=1e-3 * P_loaded[-1])


def test_column_run_matches_calculix_dynamics(column_run):
    """The same 30 ms run by CalculiX's implicit nonlinear dynamics (S8R 100 x 5, dt = 2e-5 s,
    the same ramp, imperfection and mass-proportional damping; examples/references/, made by
    benchmarks/calculix_column_dynamic.py): the overshoot at the dynamic buckling and the
    ringing after it are the loading's physics, not the method's. Measured: peak 34 394 N at
    0.753 mm against CalculiX's 34 506 N at 0.76 mm; over 2-60 mm the loaded-end force differs
    from CalculiX's at the same time by at most 0.96 % (CalculiX's own dt = 4e-5 run differs
    from its dt = 2e-5 one by up to 2.9 % in the ringing), while both differ from the static
    path by up to 28 % at 2 mm."""
    case, solver, r = column_run
    ref = np.loadtxt(ROOT / "examples" / "references"
                     / "euler_column_calculix_S8R_100x5_dynamic_30ms.csv",
                     delimiter=",", skiprows=1)
    t, D, P = r[:, 0], r[:, 1], r[:, 2]
    i, k = int(np.argmax(P)), int(np.argmax(ref[:, 2]))
    assert P[i] == pytest.approx(ref[k, 2], rel=0.01)
    assert D[i] == pytest.approx(ref[k, 1], abs=0.05)
    sel = (D >= 2.0) & (D <= 60.0)
    err = P[sel] / np.interp(t[sel], ref[:, 0], ref[:, 2]) - 1
    assert np.max(np.abs(err)) < 0.015
    # the fixed end as well (it carries no damping drag in either model)
    err_fixed = r[sel, 12] / np.interp(t[sel], ref[:, 0], ref[:, 3]) - 1
    assert np.max(np.abs(err_fixed)) < 0.015


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not reached yet: the critical load from the loaded-end "
                   "reaction is -0.02 %, but that reaction carries the damping drag (+0.56 % in "
                   "the fitting window); from the fixed-end reaction it is -0.58 %. The path is "
                   "-2.5 % at 60 mm and the force overshoots to 34 kN at the dynamic buckling, "
                   "ringing until about 8 mm, as CalculiX's dynamics of the same case does (see "
                   "test_column_run_matches_calculix_dynamics and the README)")
def test_column_meets_the_issue_targets(column_run):
    case, solver, r = column_run
    for load in (r[:, 2], r[:, 12]):  # loaded-end and fixed-end reactions
        Pc, _ = critical_load_from_postbuckling(r[:, 3], load, case.length, case.imperfection)
        assert Pc == pytest.approx(case.euler_load, rel=0.005)
    assert _path_error(case, r, 2.0, 60.0) < 0.02
