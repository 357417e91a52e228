"""The hinged cylindrical roof under a central point load (examples/hinged_roof.toml; Sabir &
Lock 1972, Sze, Liu & Lo 2004): a shallow panel (rise 12.7 mm = its thickness) that snaps
through; the static arc length follows the load past its limit point and up the stiffening
branch to the reference load.

It is also the problem that showed why the default hourglass penalty across the surface of
quadratic gradients is "director", not "bending": under a point load on a shallow shell the
bending-scaled penalty leaves the loaded particle a spike (linear, 21 x 21, 3 kN: centre
35.7 mm, nearest particles 1.0 mm, the next ring 9.0 mm), where the director penalty gives a
smooth dimple (11.8 / 8.0 / 6.7 mm; the isotropic one 9.6 / 8.1 / 6.8 mm).
"""

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.runner import _hourglass
from sphshell.static import StaticSettings, StaticSolver

ROOT = Path(__file__).resolve().parents[1]
ROOF = ROOT / "examples" / "hinged_roof.toml"


def _linear_dimple(normal):
    """Linear deflections (mm, inward) under the 3 kN point load: the loaded particle, and the
    means over its nearest ring (one spacing) and the ring after (sqrt 2 spacings)."""
    case = load_case(ROOF)
    case.discretisation.hourglass_normal = normal
    built = build_case(case, ROOF)
    m = built.model
    sv = StaticSolver(m, built.conditions, StaticSettings(hourglass=_hourglass(built.case)))
    K, free = sv.K.tocsr(), sv.free
    u = np.zeros(5 * m.n)
    u[free] = spla.spsolve(K[free][:, free].tocsc(), sv.f_hat[free])
    w = -u.reshape(-1, 5)[:, 0]
    c = int(built.sets["centre"][0])
    r = np.linalg.norm(m.positions - m.positions[c], axis=1) / (508.0 / 20)
    return w[c], w[np.abs(r - 1.0) < 0.1].mean(), w[np.abs(r - np.sqrt(2)) < 0.1].mean()


@pytest.mark.parametrize("normal, spike", [("auto", 1.47), ("membrane", 1.19), ("bending", 35.7)])
def test_point_load_dimple_is_smooth_except_with_the_bending_scaled_penalty(normal, spike):
    centre, ring1, ring2 = _linear_dimple(normal)
    assert centre / ring1 == pytest.approx(spike, rel=0.01)  # measured
    if normal != "bending":
        assert centre > ring1 > ring2  # a dimple, falling off monotonically
    else:
        assert ring1 < ring2  # the checkerboard spike


CALCULIX = ROOT / "examples" / "references" / "hinged_roof_calculix.csv"
CALCULIX_LIMIT = 2216.1  # N, S8R 64 x 64 (32 x 32: 2217.1; extrapolated 2215.6), at 10.86 mm


def _snap_through(run_variant, n):
    summary, h = run_variant(ROOF, [("n_arc = 21", f"n_arc = {n}"),
                                    ("n_axial = 21", f"n_axial = {n}")], f"roof_{n}")
    assert summary["status"] == "completed" and summary["lpf_reached"] == pytest.approx(1.0)
    kinds = [c["kind"] for c in summary["critical_points"]]
    assert kinds == ["limit"]  # a limit point, not taken for a bifurcation
    return summary, h


def test_static_arc_length_snaps_through(run_variant):
    """21 x 21 (spacing 2 t): the path rises to the limit load, falls (lambda decreasing, the
    centre still going in) to a minimum and rises again to the reference load; measured limit
    2135.6 N (-3.6 % of CalculiX) at 13.7 mm (CalculiX: 10.86 mm; the centre's own deflection
    carries the particle's dimple under the point load), sampled minimum 532.7 N (CalculiX
    509 N; 540.5 N with the increments of plain modified Newton, which fell 0.6 mm from it;
    the Anderson-accelerated increments put two within 0.3 mm of it, 532.7 and 532.8 N)."""
    summary, h = _snap_through(run_variant, 21)
    P, w = h["load"], h["centre_deflection"]
    limit = summary["limit_load"]["value"]
    assert limit / CALCULIX_LIMIT - 1 == pytest.approx(-0.0363, abs=0.003)
    peak = int(np.argmax(P[:len(P) // 2]))
    low = peak + int(np.argmin(P[peak:]))
    assert P[low] < 0.3 * P[peak] and P[-1] == pytest.approx(3000.0)
    assert np.all(np.diff(w[peak:low + 1]) > 0)  # no snap-back in the centre deflection
    ref = np.loadtxt(CALCULIX, delimiter=",", skiprows=1)
    minimum = ref[ref[:, 0] > 12.0, 1].min()  # CalculiX: 509.0 N (at 19.5 mm)
    assert P[low] / minimum - 1 == pytest.approx(0.0466, abs=0.005)  # measured (31 x 31: +0.7 %)
    e = summary["energies"]
    assert abs(e["balance_error"]) < 5e-3 * e["external_work"]  # trapezoid between increments


@pytest.mark.slow
def test_limit_load_converges_to_calculix(run_variant):
    """31 x 31: limit 2223.6 N, +0.34 % of CalculiX (41 x 41: 2222.6 N, +0.29 %); the sampled
    minimum past it 506.4 N (-0.51 %; 41 x 41: 507.0 N; 512.7 N with the increments of plain
    modified Newton: a sampled minimum is at or above the path's)."""
    summary, h = _snap_through(run_variant, 31)
    assert summary["limit_load"]["value"] / CALCULIX_LIMIT - 1 == pytest.approx(0.0034, abs=0.001)
    P = h["load"]
    peak = int(np.argmax(P[:len(P) // 2]))
    assert P[peak:].min() / 509.04 - 1 == pytest.approx(-0.0051, abs=0.005)
