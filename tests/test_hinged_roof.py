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
