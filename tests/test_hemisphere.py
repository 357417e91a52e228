"""The pinched hemisphere with an 18 degree hole (examples/pinched_hemisphere.toml), R / t = 250:
the radial displacement under a load against CalculiX S8R converged 0.09372
(examples/references/; Belytschko et al. 1985 give 0.0924, MacNeal & Harder 1985 0.094), in the
linear range.

Measured (u / 0.09372), gradient_order = 2 (its default hourglass_normal "auto" is the
"director" penalty: the chord's mismatch with the mean director across the surface):
    0.644 / 0.903 / 0.967 at 13 x 64 / 19 x 96 / 25 x 128 (spacing about 24 t / 16 t / 12 t)
    with hourglass_normal = "membrane": 0.592 / 0.873 / 0.949 (locking: the penalty's normal
    part stiffens the bending as (spacing / thickness)^2; see the README); "bending":
    0.718 / 0.952 / 1.0005 (but it lets a point load on a flat or shallow shell punch a
    spike, tests/test_hinged_roof.py)
"""

from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
HEMISPHERE = ROOT / "examples" / "pinched_hemisphere.toml"
CALCULIX = 0.09372


def _displacements(run_variant, n_meridian, n_circ, order, normal="auto", load=()):
    summary, h = run_variant(HEMISPHERE, [("n_meridian = 25", f"n_meridian = {n_meridian}"),
                                          ("n_circ = 128", f"n_circ = {n_circ}"),
                                          ("\ngradient_order = 2\n",
                                           f"\ngradient_order = {order}\n"
                                           f"hourglass_normal = \"{normal}\"\n"), *load],
                             f"hemisphere_{n_circ}_{order}_{normal}_{len(load)}")
    assert summary["status"] == "completed"
    assert summary["hourglass_normal"] == ("director" if normal == "auto" and order == 2
                                           else normal)
    return float(h["radial_displacement"][-1]), float(h["inward_displacement"][-1])


def test_coarse_hemisphere_is_symmetric_and_converges(run_variant):
    """13 x 64 and 19 x 96, quadratic weights: the outward and inward displacements under the
    loads agree (the two load pairs are equivalent by symmetry), and refinement moves towards
    the reference (measured 0.644 and 0.903 of it)."""
    coarse = _displacements(run_variant, 13, 64, 2)
    fine = _displacements(run_variant, 19, 96, 2)
    for out, inward in (coarse, fine):
        assert out == pytest.approx(inward, rel=2e-3)
    assert coarse[0] < fine[0] < CALCULIX
    assert coarse[0] / CALCULIX == pytest.approx(0.644, abs=0.005)
    assert fine[0] / CALCULIX == pytest.approx(0.903, abs=0.005)


def test_membrane_scaled_normal_penalty_locks(run_variant):
    """The isotropic penalty (the normal part as stiff as the in-plane one) on the same model:
    stiffer at 13 x 64 (measured 0.592 of the reference against 0.644; "bending" 0.718)."""
    locked = _displacements(run_variant, 13, 64, 2, "membrane")[0]
    assert locked / CALCULIX == pytest.approx(0.592, abs=0.005)


def test_tiny_load_converges_to_the_same_linear_answer(run_variant):
    """At 1/10 000 of the load the residual's roundoff floor (total Lagrangian forces from
    absolute positions: about 2e-9 here) lies above force_tolerance times the load (2e-10):
    Newton accepts the floor instead of iterating for ever (it did), and the answer is the
    linear one (the 1/1000 run's to 3e-6)."""
    base = _displacements(run_variant, 13, 64, 2)[0]
    tiny = _displacements(run_variant, 13, 64, 2, load=[("0.002", "0.0002"),
                                                        ("scale = 1000.0", "scale = 10000.0")])
    assert tiny[0] == pytest.approx(base, rel=1e-5)


@pytest.mark.slow
def test_hemisphere_example_against_calculix(run_variant):
    out, inward = _displacements(run_variant, 25, 128, 2)
    assert out / CALCULIX == pytest.approx(0.967, abs=0.003)  # what the example measures
    assert abs(out / CALCULIX - 1) < 0.04
    # the load pairs are equivalent by symmetry; the discrete model's 90 degree asymmetry is
    # 0.23 % here (0.09 % with the membrane-scaled penalty, 0.04 % at 13 x 64)
    assert out == pytest.approx(inward, rel=3e-3)


# ---------------------------------------------------------------------------------------------
# large deflection (examples/hemisphere_large_deflection.toml): loads 400 at each point, the
# equator's points moving by 40 to 80 % of R; CalculiX S8R quarter 48 x 48 NLGEOM reference
# (examples/references/hemisphere_nonlinear_calculix.csv: 4.0754 / 8.1533 at P = 400)

LARGE = ROOT / "examples" / "hemisphere_large_deflection.toml"


def _calculix_path():
    import numpy as np
    return np.loadtxt(ROOT / "examples" / "references" / "hemisphere_nonlinear_calculix.csv",
                      delimiter=",", comments="#", skiprows=1)


def _large(run_variant, n_meridian, n_circ, increment):
    summary, h = run_variant(LARGE, [("n_meridian = 25", f"n_meridian = {n_meridian}"),
                                     ("n_circ = 128", f"n_circ = {n_circ}"),
                                     ("initial_increment = 0.005",
                                      f"initial_increment = {increment}")],
                             f"hemisphere_large_{n_circ}")
    assert summary["status"] == "completed" and summary["lpf_reached"] == pytest.approx(1.0)
    return summary, h


def test_large_deflection_path_is_followed_to_the_full_load(run_variant):
    """13 x 64 (spacing 24 t), arc length in 8 increments: the path reaches the full load with
    the two load pairs moving apart (outward 2.877, inward 4.605 at P = 400; CalculiX 4.075 /
    8.153: this coarse model is far too stiff, 25 x 128 is within 7 / 12 %, see the slow test),
    the first increment (P = 8) is 2 % softer than the linear model at 13 x 64 (CalculiX: 3.6 %
    softer at P = 10). The hourglass control holds half of the stored energy, which the run
    summary flags (16 % at 25 x 128). (The work of the loads is not checked here: the trapezoid
    rule over 8 increments of this curved path misses 2.1 % of it, 0.75 % over 14.)"""
    import numpy as np
    from sphshell.runner import format_summary
    summary, h = _large(run_variant, 13, 64, 0.02)
    u_out, u_in = h["outward_displacement"][-1], h["inward_displacement"][-1]
    assert u_out == pytest.approx(2.877, rel=0.01) and u_in == pytest.approx(4.605, rel=0.01)
    P = 400.0 * h["time"]
    assert np.all(np.diff(P) > 0) and np.all(np.diff(h["outward_displacement"]) > 0)
    assert np.all(np.diff(h["inward_displacement"]) > 0)
    secant = h["outward_displacement"][1] / P[1] * 2.0
    assert secant / (0.644 * CALCULIX) == pytest.approx(0.98, abs=0.01)
    ref = _calculix_path()
    assert u_out < np.interp(400.0, ref[:, 0], ref[:, 1])  # stiff, as in the linear range
    assert summary["hourglass_share"] == pytest.approx(0.50, abs=0.03)
    assert "warning: the hourglass control holds more than 10 %" in format_summary(summary)


@pytest.mark.slow
def test_large_deflection_against_calculix(run_variant):
    """25 x 128 (the example; about 9 minutes): measured at P = 400 outward 3.780 (-7.3 %) and
    inward 7.160 (-12.2 %) against CalculiX, -3.7 % in the linear range: the stiffness error of
    the coarse thin-shell model grows with the deformation (13 x 64: -29 / -43 %)."""
    import numpy as np
    summary, h = _large(run_variant, 25, 128, 0.005)
    ref = _calculix_path()
    P = 400.0 * h["time"]
    for col, name, tol in ((1, "outward_displacement", 0.08), (2, "inward_displacement", 0.13)):
        ratio = h[name][1:] / np.interp(P[1:], ref[:, 0], ref[:, col])
        assert np.all(ratio < 1.0) and np.all(ratio > 1.0 - tol)
