"""A cantilever strip under a transverse tip load of fixed direction (examples/
cantilever_end_shear.toml; Sze, Liu & Lo 2004, benchmark 1) against the inextensible elastica
of :func:`sphshell.verification.cantilever_tip_load_elastica`: large deflection (the tip turns
by 64 degrees at the full load) under load control, by the static solver.

Measured (L = 10, b = 1, t = 0.1, nu = 0, P = 4: elastica w = 6.6996, u = -3.2894), quadratic
gradients; the largest distance of the tip from the elastica's over the 20 increments, as a
fraction of L:

    21 x 3: 1.05 %    41 x 5: 0.50 %    81 x 9: 0.028 %
    first-order gradients, 41 x 5: 1.30 % (the hourglass penalty's bending stiffening)

The energy balance error, -1.0e-3 of the external work at every resolution, is the trapezoid
rule of the external work over 20 load increments of a curved load-deflection path.
"""

from pathlib import Path

import numpy as np
import pytest

from sphshell.verification import cantilever_tip_load_elastica

ROOT = Path(__file__).resolve().parents[1]
CASE = ROOT / "examples" / "cantilever_end_shear.toml"
L, EI, P = 10.0, 1.2e6 * 1.0 * 0.1 ** 3 / 12.0, 4.0


def _tip_errors(h):
    """Distance of the tip from the elastica's at each converged increment, over L."""
    out = []
    for lam, ux, uz in zip(h["time"][1:], h["tip_x"][1:], h["tip_z"][1:]):
        u, w, _ = cantilever_tip_load_elastica(lam * P, L, EI)
        out.append(np.hypot(ux - u, uz - w) / L)
    return np.array(out)


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    from sphshell.build import build_case
    from sphshell.case import load_case
    from sphshell.runner import run_analysis
    out = {}
    for label, nx, ny in (("41x5", 41, 5), ("21x3", 21, 3)):
        folder = tmp_path_factory.mktemp(label)
        path = folder / "case.toml"
        path.write_text(CASE.read_text().replace("nx = 41", f"nx = {nx}")
                        .replace("ny = 5", f"ny = {ny}"))
        summary = run_analysis(build_case(load_case(path), path), folder / "out", progress=False)
        h = np.genfromtxt(folder / "out" / "history.csv", delimiter=",", names=True)
        out[label] = summary, h
    return out


def test_tip_follows_the_elastica(paths):
    summary, h = paths["41x5"]
    assert summary["status"] == "completed" and summary["lpf_reached"] == pytest.approx(1.0)
    assert len(h) == 21 and h["load"][-1] == pytest.approx(P, rel=1e-6)
    u, w, theta = cantilever_tip_load_elastica(P, L, EI)
    assert theta > 1.1  # a large rotation: 64 degrees at the tip
    # measured: 0.50 % of L at most along the path; at P: w -0.50 %, u -1.14 %
    assert np.max(_tip_errors(h)) < 0.006
    assert h["tip_z"][-1] == pytest.approx(w, rel=0.006)
    assert h["tip_x"][-1] == pytest.approx(u, rel=0.013)
    assert np.max(np.abs(h["tip_y"])) < 1e-6 * L  # stays in its plane
    e = summary["energies"]  # measured -1.0e-3 (the trapezoid rule of the work)
    assert abs(e["balance_error"]) < 2e-3 * e["external_work"]


def test_error_falls_with_refinement(paths):
    coarse, fine = (np.max(_tip_errors(paths[k][1])) for k in ("21x3", "41x5"))
    assert coarse < 0.012 and fine < 0.55 * coarse  # measured 1.05 % -> 0.50 %


@pytest.mark.slow
def test_fine_model_is_within_a_tenth_of_a_percent(run_variant):
    summary, h = run_variant(CASE, (("nx = 41", "nx = 81"), ("ny = 5", "ny = 9")), "fine")
    assert summary["status"] == "completed"
    assert np.max(_tip_errors(h)) < 0.001  # measured 0.028 % of L
