"""The Scordelis-Lo roof (examples/scordelis_lo_roof.toml): a thin curved shell under its own
weight against the benchmark value 0.3024 (Belytschko et al. 1985; MacNeal & Harder 1985 give
0.3086) of the free edge's mid-point deflection, in the linear range.

Measured (w / 0.3024; CalculiX S8R converged 0.30192 = 0.9984 of it):
    gradient_order = 2: 0.965 / 0.984 / 0.989 / 0.993 at 21x25 / 31x37 / 41x49 / 61x73
                        (its default "director" hourglass penalty across the surface; with
                        the membrane-scaled one 0.947 / 0.980 / 0.988 / 0.992)
    first order:        1.091 / 1.085 / 1.061 / 1.021 at 21x25 / 31x37 / 41x49 / 81x97
Both converge towards the reference, from below with quadratic weights and from above with the
first-order ones (too flexible by 6 % at 41 x 49: the first-order boundary rows, as for the
plate's buckling load; see the README).
"""

from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]
ROOF = ROOT / "examples" / "scordelis_lo_roof.toml"
REFERENCE = 0.3024


def _deflection(run_variant, n_arc, n_axial, order):
    summary, h = run_variant(ROOF, [("n_arc = 41", f"n_arc = {n_arc}"),
                                    ("n_axial = 49", f"n_axial = {n_axial}"),
                                    ("gradient_order = 2", f"gradient_order = {order}")],
                             f"roof_{n_arc}_{order}")
    assert summary["status"] == "completed"
    return float(h["free_edge_deflection"][-1])


def test_roof_example_within_one_and_a_half_percent(run_variant):
    w = _deflection(run_variant, 41, 49, 2)
    assert w / REFERENCE == pytest.approx(0.989, abs=0.002)  # what the example measures
    assert abs(w / REFERENCE - 1) < 0.015


@pytest.mark.parametrize("order", [1, 2])
def test_roof_converges_towards_the_reference(run_variant, order):
    coarse = _deflection(run_variant, 21, 25, order) / REFERENCE - 1
    fine = _deflection(run_variant, 31, 37, order) / REFERENCE - 1
    # measured: order 2 -3.5 % -> -1.6 %; order 1 +9.1 % -> +8.5 % (+6.1 % at 41 x 49)
    assert abs(fine) < abs(coarse)
    assert (coarse < 0) == (order == 2)
