"""Linear buckling (sphshell.buckling) with the exact tangent.

(a) The clamped Euler column of sphshell.cases (flat, 50 x 5): the dense finite-difference
    check examples/column_linear_buckling.py gives 21526.3 N (hourglass 0.05; -0.29 % against
    4 pi^2 EI/L^2; 21310.7 N, -1.29 %, with the Eq. 4-5 weights, before the integration
    correction of sphshell.model).
(b) A simply supported square plate under uniaxial compression (a = b = 100, t = 1) against
    sigma_cr = 4 pi^2 D / (b^2 t) (Timoshenko & Gere). Simply supported: u_z = 0 on every edge,
    rotations free. The issue's target is 1 %; measured errors (first factor, default model:
    gradient order 1 with the integration correction, h = 1.3 spacing, hourglass 0.05):
        21 x 21: -2.61 %  31 x 31: -3.73 %  41 x 41: -3.29 %
    (second factor: k = 6.05 vs 6.25 at 31 x 31). Without the integration correction (the
    Eq. 4-5 weights): -1.05, -3.25, -2.99 % (51 x 51: -2.59 %). The correction makes the
    pre-buckling stress exactly uniform (displacement and force control now agree), but not
    the bending, whose softness is a different defect. The discrete plate
    is too soft in bending by about as much: the static centre deflection of the same plate
    under uniform pressure is +4.1 % (31), +3.8 % (41), +2.8 % (61) off Kirchhoff; the
    kernel-truncated boundary particles (first-order gradients within 3 spacings of the
    edges) are the main cause: with the quadratic-consistent gradient (gradient_order=2)
    the buckling error is +0.58 % (21), -0.01 % (31) (without the integration correction
    +0.34 %, -0.78 %, and -0.84 % at 41). The result also depends
    on the hourglass coefficient (31 x 31, order 1: -5.7 % at 0.01, +0.4 % at 0.1), so a
    tuned coefficient is not evidence of accuracy; the tests use the default.
"""

from pathlib import Path

import numpy as np
import pytest

from sphshell.boundary import (Force, PrescribedDisplacement, PrescribedRotation, Support,
                               compile_boundary)
from sphshell.buckling import BucklingError, constraint_axes, linear_buckling, reference_state
from sphshell.cases import STEEL, ColumnCase, euler_column
from sphshell.explicit import Mechanics
from sphshell.geometry import rectangular_plate
from sphshell.model import model_from_geometry
from sphshell.verification import (euler_critical_load_clamped, plate_buckling_coefficient,
                                   plate_buckling_stress, plate_shear_buckling_coefficient)

EXAMPLE_LOADS = (21526.3, 43432.0, 47229.4)  # examples/column_linear_buckling.py, defaults


@pytest.fixture(scope="module")
def column():
    return euler_column(ColumnCase(imperfection=0.0))


def _column_conditions(sets, shortening=-0.01, x0=("clamped",), x1=("uy", "uz", "r1", "r2")):
    return [Support(sets["x0"], x0), Support(sets["x1"], x1),
            PrescribedDisplacement(sets["x1"], {"ux": shortening})]


def test_column_matches_dense_fd_example(column):
    sv = column
    x1 = sv.model.sets["x1"]
    r = linear_buckling(sv.mech, sv.boundary, k=3)  # the case's -60 mm shortening as reference
    P = -r.loads(x1)[:, 0]  # compression positive
    assert P[0] == pytest.approx(EXAMPLE_LOADS[0], rel=1e-4)
    assert P[1:] == pytest.approx(EXAMPLE_LOADS[1:], rel=1e-4)
    assert P[0] / euler_critical_load_clamped(STEEL.E, 10 * 5 ** 3 / 12, 200.0) - 1 == \
        pytest.approx(-0.0029, abs=5e-4)
    # first mode: symmetric out-of-plane bow, clamped ends
    w = r.displacements[0, :, 2]
    X = sv.model.positions
    assert np.max(np.abs(w)) == pytest.approx(1.0)
    assert np.allclose(w[x1], 0.0) and np.allclose(r.displacements[0][x1], 0.0)
    assert np.abs(w[np.argmin(np.abs(X[:, 0] - 100.0))]) == pytest.approx(1.0, rel=1e-3)
    assert np.max(np.abs(r.displacements[0][:, :2])) < 1e-6
    # reference state: uniform shortening, reaction only on the constrained ends
    assert np.allclose(r.reference_displacement[x1, 0], -60.0)
    inner = np.setdiff1d(np.arange(sv.model.n), np.concatenate([x1, sv.model.sets["x0"]]))
    assert np.max(np.abs(r.reaction_force[inner])) < 1e-8 * np.max(np.abs(r.reaction_force))
    assert r.reaction(x1)[0] == pytest.approx(-r.reaction(sv.model.sets["x0"])[0], rel=1e-9)


def test_column_secant_reproduces_example_definition(column):
    """The example's K1 = K_T(u) - K0 at 0.01 mm shortening: the same number to 1e-6."""
    sv = column
    sets = sv.model.sets
    r = linear_buckling(sv.mech, _column_conditions(sets), k=1, method="secant")
    assert -r.loads(sets["x1"])[0, 0] == pytest.approx(EXAMPLE_LOADS[0], rel=1e-5)


def test_rotation_constraints_about_axes(column):
    """Rotations fixed about given axes (rot_mode 1). On the flat column t1 = x, t2 = y:
    r1 + ry (both in-plane axes) is a clamp; ry is r2; rz (drilling) is inert; fixing only r1
    (twist) leaves the ends pinned in bending (a quarter of the clamped load)."""
    sv = column
    sets = sv.model.sets
    m = sv.model
    P = {}
    for name, dofs, nfix in (("clamped", ("r1", "r2"), 2), ("r1+ry", ("r1", "ry"), 2),
                             ("r2", ("r2",), 1), ("ry", ("ry",), 1), ("ry+rz", ("ry", "rz"), 1),
                             ("r1", ("r1",), 1)):
        conds = _column_conditions(sets, x0=("ux", "uy", "uz") + dofs,
                                   x1=("uy", "uz") + dofs)
        bc = compile_boundary(m, conds)
        axes, fixed = constraint_axes(m, bc)
        assert np.all(fixed[sets["x0"]].sum(axis=1) == nfix)
        r = linear_buckling(sv.mech, bc, k=2)
        P[name] = -r.loads(sets["x1"])[:, 0]
    assert P["r1+ry"] == pytest.approx(P["clamped"], rel=1e-8)
    assert P["ry"] == pytest.approx(P["r2"], rel=1e-8)
    assert P["ry+rz"] == pytest.approx(P["ry"], rel=1e-8)
    assert P["r2"][0] == pytest.approx(P["clamped"][0], rel=2e-3)  # free twist: -0.09 %
    assert P["r1"][0] == pytest.approx(P["clamped"][0] / 4, rel=0.03)  # pinned: +1.4 %


def _plate(N, gradient_order=1):
    g = rectangular_plate(100.0, 100.0, N, N)
    m = model_from_geometry(g, 1.0, STEEL, gradient_order=gradient_order)
    return m, g.sets


def _plate_sigma(N, gradient_order=1, control="displacement"):
    """First buckling stress of the simply supported square plate, and the first mode."""
    m, s = _plate(N, gradient_order)
    edges = np.unique(np.concatenate([s["x0"], s["x1"], s["y0"], s["y1"]]))
    mid0, mid1 = s["x0"][N // 2], s["x1"][N // 2]
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    if control == "displacement":  # loaded edges straight, unloaded edges free in-plane
        conds = [Support(edges, ("uz",)), Support(s["x0"], ("ux",)), Support([mid0], ("uy",)),
                 PrescribedDisplacement(s["x1"], {"ux": -0.01})]
        r = linear_buckling(mech, conds, k=2)
        P = -r.reaction(s["x1"])[0]
    else:  # uniform edge load, minimal in-plane supports (3 dofs)
        P = 100.0
        conds = [Support(edges, ("uz",)), Support([mid0], ("ux", "uy")), Support([mid1], ("uy",)),
                 Force(s["x1"], (-P, 0.0, 0.0), distributed=True),
                 Force(s["x0"], (P, 0.0, 0.0), distributed=True)]
        r = linear_buckling(mech, conds, k=2)
    return r.factors * P / (100.0 * 1.0), r, m, edges


SIGMA_CR = plate_buckling_stress(4.0, STEEL.E, STEEL.nu, 1.0, 100.0)


@pytest.mark.parametrize("N, measured", [(21, -0.0261), (31, -0.0373)])
def test_plate_buckling_default_model(N, measured):
    sig, r, m, edges = _plate_sigma(N)
    err = sig[0] / SIGMA_CR - 1
    # what the default model reaches (the 1 % target is not met, see the module docstring)
    assert err == pytest.approx(measured, abs=1e-3)
    assert abs(err) < 0.04
    # mode (1, 1): one half-wave each way, out of plane only
    w = r.displacements[0, :, 2]
    inner = np.setdiff1d(np.arange(m.n), edges)
    assert np.all(w[inner] > 0) and np.allclose(w[edges], 0.0)
    assert np.max(np.abs(r.displacements[0][:, :2])) < 1e-8
    # second factor: mode (2, 1), k = 6.25
    assert sig[1] / SIGMA_CR * 4.0 == pytest.approx(6.25, rel=0.1)


def test_plate_buckling_force_control():
    sig, r, m, edges = _plate_sigma(21, control="force")
    # the same as under displacement control: the pre-buckling stress is uniform either way
    assert sig[0] / SIGMA_CR - 1 == pytest.approx(-0.0261, abs=1e-3)
    # the same reference load given as an array instead of Force conditions
    g = rectangular_plate(100.0, 100.0, 21, 21).sets
    conds = [Support(edges, ("uz",)), Support([g["x0"][10]], ("ux", "uy")),
             Support([g["x1"][10]], ("uy",))]
    f = np.zeros((m.n, 3))
    for side, sign in (("x1", -1.0), ("x0", 1.0)):
        p = g[side]
        f[p, 0] += sign * 100.0 * m.areas[p] / m.areas[p].sum()
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    r2 = linear_buckling(mech, conds, k=2, reference_load=lambda model: f)
    assert r2.factors == pytest.approx(r.factors, rel=1e-9)


def test_plate_buckling_quadratic_gradients_within_one_percent():
    sig, *_ = _plate_sigma(31, gradient_order=2)
    err = sig[0] / SIGMA_CR - 1
    assert abs(err) < 0.01  # measured -0.01 %


@pytest.mark.xfail(strict=True, reason="default model (gradient order 1) is -3.73 % at 31 x 31 "
                   "and -3.29 % at 41 x 41: boundary particles soften the plate in bending")
def test_plate_buckling_default_model_meets_target():
    sig, *_ = _plate_sigma(31)
    assert abs(sig[0] / SIGMA_CR - 1) < 0.01


def test_prescribed_rotation_reference_state(column):
    m = column.model
    sets = m.sets
    bc = compile_boundary(m, [Support(sets["x0"], ("clamped",)),
                              PrescribedRotation(sets["x1"], (0.0, 2e-3, 1e-3))])
    axes, fixed = constraint_axes(m, bc)
    constrained, value, force = reference_state(m, bc, axes)
    assert np.all(fixed[sets["x1"]]) and not np.any(fixed[m.n // 2])
    # theta_k = vector . e_k with e_1 = t1 = x, e_2 = t2 = y; the drilling part (z) is dropped
    assert np.allclose(value[sets["x1"], 3:], [0.0, 2e-3])
    assert not np.any(force)


def test_shift_above_first_factor_is_reported(column):
    sv = column
    r = linear_buckling(sv.mech, sv.boundary, k=1)
    with pytest.raises(BucklingError, match="below the shift"):
        linear_buckling(sv.mech, sv.boundary, k=1, sigma=1.5 * r.factors[0])
    r2 = linear_buckling(sv.mech, sv.boundary, k=1, sigma=0.5 * r.factors[0])
    assert r2.factors[0] == pytest.approx(r.factors[0], rel=1e-10)


def test_unsupported_plate_is_reported():
    m, s = _plate(11)
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    with pytest.raises(BucklingError):
        linear_buckling(mech, [PrescribedDisplacement(s["x1"], {"ux": -0.01})], k=1)


# ---------------------------------------------------------------------------------------------
# plates the method was not tuned for: a rectangular plate, clamped edges, pure shear
# (quadratic-consistent gradients, force control: uniform edge tractions, minimal in-plane
# supports)


def _plate_coefficients(kind, nx, ny, a, b=100.0, gradient_order=2, k=3):
    """Lowest buckling coefficients k = sigma_cr b^2 t / (pi^2 D) of a plate a x b (t = 1) under
    uniaxial compression along x ("ss": w = 0 on the edges; "clamped": and its rotations) or
    pure shear ("shear": uniform tau on all edges, w = 0 on them), and the result."""
    g = rectangular_plate(a, b, nx, ny)
    s = g.sets
    m = model_from_geometry(g, 1.0, STEEL, gradient_order=gradient_order)
    edges = np.unique(np.concatenate([s["x0"], s["x1"], s["y0"], s["y1"]]))
    mech = Mechanics(m, m.mass, m.rotary_inertia, 0.05, 0.0)
    if kind == "shear":  # tau = 1 on every edge: total edge forces tau * length * t
        corner, next_corner = (np.intersect1d(s[e], s["y0"]) for e in ("x0", "x1"))
        conds = [Support(edges, ("uz",)), Support(corner, ("ux", "uy")),
                 Support(next_corner, ("uy",)),
                 Force(s["x1"], (0.0, b, 0.0), distributed=True),
                 Force(s["x0"], (0.0, -b, 0.0), distributed=True),
                 Force(s["y1"], (a, 0.0, 0.0), distributed=True),
                 Force(s["y0"], (-a, 0.0, 0.0), distributed=True)]
        stress = 1.0
    else:  # sigma = 1 on x0 and x1
        dofs = ("uz",) if kind == "ss" else ("uz", "r1", "r2")
        conds = [Support(edges, dofs), Support([s["x0"][ny // 2]], ("ux", "uy")),
                 Support([s["x1"][ny // 2]], ("uy",)),
                 Force(s["x1"], (-b, 0.0, 0.0), distributed=True),
                 Force(s["x0"], (b, 0.0, 0.0), distributed=True)]
        stress = 1.0
    r = linear_buckling(mech, conds, k=k)
    return r.factors * stress / plate_buckling_stress(1.0, STEEL.E, STEEL.nu, 1.0, b), r, m, s


def test_rectangular_plate_buckles_in_two_half_waves():
    """a / b = 1.5, simply supported: the lowest mode has two half-waves along the load
    (k = (2/1.5 + 1.5/2)^2 = 4.3403), the next one (k = 4.6944). Measured at 46 x 31:
    4.3482 (+0.18 %) and 4.6836 (-0.23 %); 61 x 41: 4.3370 (-0.08 %) / 4.6819 (-0.27 %)."""
    kk, r, m, s = _plate_coefficients("ss", 46, 31, 150.0)
    assert kk[0] == pytest.approx(plate_buckling_coefficient(1.5, 2), rel=0.005)
    assert kk[1] == pytest.approx(plate_buckling_coefficient(1.5, 1), rel=0.005)
    centre = np.flatnonzero(np.isclose(m.positions[:, 1], 50.0))
    line = r.displacements[0][centre[np.argsort(m.positions[centre, 0])], 2]
    inner = line[1:-1]
    assert np.count_nonzero(np.diff(np.sign(inner[np.abs(inner) > 1e-3 * np.abs(inner).max()]))) == 1


def _calculix_plate(problem, element="S8R", mesh="80x80"):
    """k1 of a plate problem from examples/references/plate_buckling_calculix.csv."""
    path = Path(__file__).resolve().parents[1] / "examples" / "references" / \
        "plate_buckling_calculix.csv"
    for line in path.read_text().splitlines()[1:]:
        row = line.split(",")
        if not line.startswith("#") and row[:3] == [problem, element, mesh]:
            return float(row[3])
    raise KeyError(problem)


def test_plate_under_pure_shear():
    """Simply supported square plate under uniform shear. References: the double sine series
    (Kirchhoff, k_s = 9.3245) and CalculiX S8R 80 x 80 with the same soft support (w = 0 only,
    9.2459, converged to 5 digits; with the rotation about the edge normal fixed as well:
    9.3046). Measured: 9.3869 / 9.3021 / 9.2787 at 21 / 31 / 41, i.e. +1.52 / +0.61 / +0.36 %
    of CalculiX."""
    kk, *_ = _plate_coefficients("shear", 31, 31, 100.0)
    assert kk[0] == pytest.approx(plate_shear_buckling_coefficient(1.0, 24), rel=0.005)
    assert kk[0] == pytest.approx(_calculix_plate("ss_shear"), rel=0.01)


def test_clamped_plate_against_calculix():
    """Square plate with all edges clamped under uniaxial compression: k = 10.07 (Levy 1942,
    Kirchhoff); CalculiX S8R converges slowly on uniform meshes (10.298 / 10.160 / 10.105 /
    10.078 at 10^2 ... 80^2 elements) and gives 10.0525 on an 80^2 mesh graded towards the edges
    (10.051 +- 0.002 extrapolated). Measured: 10.077 / 9.955 / 9.967 at 21 / 31 / 41 particles a
    side, +0.25 / -0.97 / -0.85 % of the graded S8R: about 1 % soft."""
    kk, *_ = _plate_coefficients("clamped", 31, 31, 100.0)
    assert kk[0] == pytest.approx(_calculix_plate("clamped_compression", mesh="80x80 graded 0.95"),
                                  rel=0.012)
    assert kk[0] == pytest.approx(10.07, rel=0.015)
