"""Checks of the reference solutions in sphshell.verification against independent facts."""

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.optimize import brentq

from sphshell.verification import (
    cantilever_tip_deflection,
    cantilever_tip_load_elastica,
    clamped_elastica_load_ratio,
    clamped_elastica_midspan_deflection,
    critical_load_bilinear,
    euler_critical_load_clamped,
    haringx_critical_load,
    plate_buckling_coefficient,
    plate_buckling_stress,
    plate_shear_buckling_coefficient,
    semicircular_arch_limit_load,
    semicircular_arch_path,
    timoshenko_critical_load,
)

# rectangular section used by the arch benchmark (mm, N, MPa)
E, NU, H_SEC, K_SHEAR, R_ARCH = 210000.0, 0.3, 5.0, 5.0 / 6.0, 100.0


def section(b, h=H_SEC):
    I, A = b * h**3 / 12.0, b * h
    G = E / (2.0 * (1.0 + NU))
    return E * I, E * A, K_SHEAR * G * A


# ---------------------------------------------------------------------------------------------
# columns
# ---------------------------------------------------------------------------------------------


def test_euler_clamped_is_pinned_load_of_half_length():
    E_, I, L = 2.0e5, 1.0e3, 500.0
    assert euler_critical_load_clamped(E_, I, L) == pytest.approx(np.pi**2 * E_ * I / (L / 2) ** 2)


def test_shear_corrections_limits():
    Pe = 1000.0
    assert timoshenko_critical_load(Pe, np.inf) == pytest.approx(Pe)
    assert haringx_critical_load(Pe, np.inf) == pytest.approx(Pe)
    assert timoshenko_critical_load(Pe, Pe) == pytest.approx(Pe / 2)
    # very soft in shear: Engesser -> kGA, Haringx -> sqrt(Pe kGA)
    kGA = 1e-6 * Pe
    assert timoshenko_critical_load(Pe, kGA) == pytest.approx(kGA, rel=1e-5)
    assert haringx_critical_load(Pe, kGA) == pytest.approx(np.sqrt(Pe * kGA), rel=1e-2)
    # stiff in shear: both ~ Pe (1 - Pe/kGA)
    kGA = 1e4 * Pe
    for f in (timoshenko_critical_load, haringx_critical_load):
        assert f(Pe, kGA) == pytest.approx(Pe * (1 - 1e-4), rel=1e-7)
    kGA = np.logspace(-2, 2, 9) * Pe
    Pt, Ph = timoshenko_critical_load(Pe, kGA), haringx_critical_load(Pe, kGA)
    assert np.all(Pt < Ph) and np.all(Ph < Pe)
    assert np.allclose(Ph * (1 + Ph / kGA), Pe)


def test_clamped_elastica_reference_value():
    # Delta/L = 0.3 -> P/Pcr = 1.1807
    assert round(float(clamped_elastica_load_ratio(0.3)), 4) == 1.1807
    assert clamped_elastica_load_ratio(0.0) == 1.0


def test_clamped_elastica_small_shortening_expansion():
    d = np.array([1e-4, 1e-3, 1e-2])
    ratio = clamped_elastica_load_ratio(d)
    assert ratio.shape == d.shape
    # P/Pcr = 1 + d/2 + 9/32 d^2 + O(d^3)  (series of K and E, Abramowitz & Stegun 17.3)
    assert np.allclose(ratio, 1 + d / 2, rtol=0, atol=0.3 * d**2)
    assert np.allclose((ratio - 1 - d / 2) / d**2, 9 / 32, atol=0.02)
    w = clamped_elastica_midspan_deflection(d)
    assert np.allclose(w, 2 * np.sqrt(d) / np.pi, rtol=d)


def test_clamped_elastica_monotone_and_large_shortening():
    d = np.linspace(0, 1.99, 400)
    ratio = clamped_elastica_load_ratio(d)
    assert np.all(np.diff(ratio) > 0)
    assert np.all(np.isfinite(ratio))
    with pytest.raises(ValueError):
        clamped_elastica_load_ratio(2.0)


@pytest.mark.parametrize("d", [0.05, 0.3, 1.0])
def test_clamped_elastica_against_ode(d):
    """Integrate EI theta'' + P sin(theta) = 0 with theta(0) = 0, shoot theta'(0) so that the
    column closes one full wave (theta back to 0 after its negative lobe) at s = L = 1."""
    alpha = 2 * np.pi * np.sqrt(clamped_elastica_load_ratio(d))  # P = ratio 4 pi^2 EI/L^2

    def rhs(s, z):
        th, dth, x, y = z
        return [dth, -alpha**2 * np.sin(th), np.cos(th), np.sin(th)]

    def wave_end(s, z):
        return z[0]

    wave_end.direction = 1.0  # theta crossing 0 upwards closes the wave

    def wavelength(c):
        sol = solve_ivp(rhs, (0, 10.0), [0, c, 0, 0], events=wave_end, method="DOP853",
                        rtol=1e-11, atol=1e-12)
        t = sol.t_events[0]
        return t[t > 1e-9][0]  # the start point s = 0 is reported as an event too

    c = brentq(lambda c: wavelength(c) - 1.0, 1e-3 * alpha, 2 * alpha * (1 - 1e-9), xtol=1e-13)
    sol = solve_ivp(rhs, (0, 1.0), [0, c, 0, 0], dense_output=True, method="DOP853",
                    rtol=1e-11, atol=1e-12)
    x_end, y_end = sol.y[2, -1], sol.y[3, -1]
    assert y_end == pytest.approx(0.0, abs=1e-8)
    assert 1 - x_end == pytest.approx(d, rel=1e-7)  # end shortening
    w = sol.sol(0.5)[3]  # mid-span lateral deflection
    assert abs(w) == pytest.approx(clamped_elastica_midspan_deflection(d), rel=1e-7)


# the column as an extensible, shear-deformable (Reissner) beam
COL = dict(L=200.0, EI=210000.0 * 10 * 5 ** 3 / 12)
COL_EA, COL_KGA = 210000.0 * 50, 5 / 6 * 210000.0 / 2.6 * 50


def test_reissner_column_inextensible_limit_is_the_elastica():
    from sphshell.verification import clamped_column_path
    D = np.array([2.0, 10.0, 60.0, 150.0])
    r = clamped_column_path(**COL, shortening=D)
    Pe = euler_critical_load_clamped(210000.0, 10 * 5 ** 3 / 12, 200.0)
    assert r["load"] == pytest.approx(Pe * clamped_elastica_load_ratio(D / 200.0), rel=1e-10)
    assert r["deflection"] == pytest.approx(200.0 * clamped_elastica_midspan_deflection(D / 200.0),
                                            rel=1e-10)
    assert r["shortening"] == pytest.approx(D, rel=1e-12)


def test_reissner_column_bifurcation_load_and_shortening():
    """At vanishing amplitude: Haringx's load without extension; with it, the root of
    P (1 + P (1/kGA - 1/EA)) = P_e, reached after the uniform shortening P L / EA."""
    from sphshell.verification import clamped_column_path
    Pe = 4 * np.pi ** 2 * COL["EI"] / COL["L"] ** 2
    r = clamped_column_path(**COL, kGA=COL_KGA, theta_max=1e-5, n=1)
    assert r["load"][0] == pytest.approx(haringx_critical_load(Pe, COL_KGA), rel=1e-8)
    r = clamped_column_path(**COL, EA=COL_EA, kGA=COL_KGA, theta_max=1e-5, n=1)
    c = 1 / COL_KGA - 1 / COL_EA
    Pc = 2 * Pe / (1 + np.sqrt(1 + 4 * c * Pe))
    assert r["load"][0] == pytest.approx(Pc, rel=1e-8)
    assert r["shortening"][0] == pytest.approx(Pc * COL["L"] / COL_EA, rel=1e-6)
    assert Pc / Pe - 1 == pytest.approx(-0.0043, abs=1e-4)  # the paper's column


@pytest.mark.parametrize("d", [5.0, 60.0])
def test_reissner_column_against_direct_shooting(d):
    """Integrate Reissner's equations from the clamp, x' = (1+eps) cos - gamma sin,
    z' = (1+eps) sin + gamma cos, theta' = M / EI, M' = -P z' (eps = -P cos / EA, gamma =
    P sin / kGA), with the load of clamped_column_path; shoot the clamp moment so that the
    rotation returns to zero at mid-span; compare shortening and deflection."""
    from sphshell.verification import clamped_column_path
    L, EI = COL["L"], COL["EI"]
    r = clamped_column_path(**COL, EA=COL_EA, kGA=COL_KGA, shortening=[d])
    P = r["load"][0]

    def rhs(s, y):
        x, z, th, M = y
        eps, gam = -P * np.cos(th) / COL_EA, P * np.sin(th) / COL_KGA
        dz = (1 + eps) * np.sin(th) + gam * np.cos(th)
        return [(1 + eps) * np.cos(th) - gam * np.sin(th), dz, M / EI, -P * dz]

    def mid_rotation(M0):
        sol = solve_ivp(rhs, (0, L / 2), [0, 0, 0, M0], method="DOP853", rtol=1e-12, atol=1e-12)
        return sol.y[2, -1]

    # the clamp moment of the quarter-wave solution: M0 = sqrt(2 EI (f(0) - f(theta_q)))
    q = r["theta"][0]
    c = 1 / COL_KGA - 1 / COL_EA
    f = lambda t: P * np.cos(t) + 0.5 * c * P * P * np.cos(t) ** 2  # noqa: E731
    M0 = np.sqrt(2 * EI * (f(0) - f(q)))
    M0 = brentq(mid_rotation, 0.9 * M0, 1.1 * M0, xtol=1e-12 * M0)
    sol = solve_ivp(rhs, (0, L / 2), [0, 0, 0, M0], method="DOP853", rtol=1e-12, atol=1e-12)
    assert L - 2 * sol.y[0, -1] == pytest.approx(d, rel=1e-7)
    assert sol.y[1, -1] == pytest.approx(r["deflection"][0], rel=1e-7)


# ---------------------------------------------------------------------------------------------
# semicircular arch
# ---------------------------------------------------------------------------------------------


def linear_arch_stiffness(a, b):
    """Crown stiffness K R^3 / EI of the clamped semicircular arch by Castigliano (linear theory,
    complementary energy with bending, axial and shear terms; a = EI/(EA R^2), b = EI/(kGA R^2)).
    Half arch, angle psi from the crown: M = M0 + H R (1 - cos) - P R sin / 2,
    N = -H cos - P sin / 2, Q = H sin - P cos / 2."""
    # generalised forces (M0, H, P) -> (M, N, Q) coefficients
    def coef(psi):
        c, s = np.cos(psi), np.sin(psi)
        return np.array([[1, 1 - c, -s / 2], [0, -c, -s / 2], [0, s, -c / 2]])

    flex = np.diag([1.0, a, b])
    G = np.array([[quad(lambda t: (coef(t).T @ flex @ coef(t))[i, j], 0, np.pi / 2)[0]
                   for j in range(3)] for i in range(3)])
    # stationarity in (M0, H) at P = 1, then delta = dU/dP (full arch = 2 halves, U = 1/2 F.G.F)
    x = np.linalg.solve(G[:2, :2], -G[:2, 2])
    delta = 2 * (G[2, :2] @ x + G[2, 2])
    return 1.0 / delta


@pytest.mark.parametrize("ab", [(0.0, 0.0), (0.01, 0.03)])
def test_arch_initial_stiffness_matches_castigliano(ab):
    a, b = ab
    R, EI = 2.0, 3.0
    EA = None if a == 0 else EI / (a * R**2)
    kGA = None if b == 0 else EI / (b * R**2)
    v, P = semicircular_arch_path(R, EI, EA, kGA, n=3, v_max=1e-6 * R)
    k_path = P[1] / v[1]
    assert k_path == pytest.approx(linear_arch_stiffness(a, b) * EI / R**3, rel=1e-5)


@pytest.fixture(scope="module")
def inextensible_limit():
    return semicircular_arch_limit_load(1.0, 1.0)


def test_arch_inextensible_limit_load(inextensible_limit):
    p, v = inextensible_limit
    assert p == pytest.approx(10.46, rel=5e-3)  # P R^2 / EI of the inextensible elastica
    assert 0.4 < v < 0.55
    # scaling: P R^2/EI and v/R do not depend on R, EI
    P2, v2 = semicircular_arch_limit_load(100.0, 4.375e7)
    assert P2 * 100.0**2 / 4.375e7 == pytest.approx(p, rel=1e-8)
    assert v2 / 100.0 == pytest.approx(v, rel=1e-6)


def test_arch_converges_with_integration_steps(inextensible_limit):
    p_ref, _ = inextensible_limit
    p = np.array([semicircular_arch_limit_load(1.0, 1.0, n_steps=n)[0] for n in (12, 24, 48)])
    err = np.abs(p - p_ref)
    assert np.all(np.diff(err) < 0)
    order = np.log2(err[:-1] / err[1:])
    assert np.all(order > 3.5)  # classical RK4
    assert err[-1] < 1e-4 * p_ref


def test_arch_path_passes_limit_point(inextensible_limit):
    p_lim, v_lim = inextensible_limit
    v, P = semicircular_arch_path(1.0, 1.0, n=21)
    assert v[0] == 0 and abs(P[0]) < 1e-10
    i = np.argmax(P)
    assert 0 < i < len(P) - 1  # rising, then falling
    assert np.all(np.diff(P[: i + 1]) > 0) and np.all(np.diff(P[i:]) < 0)
    assert P[i] <= p_lim + 1e-10 and P[i] == pytest.approx(p_lim, rel=2e-3)
    assert abs(v[i] - v_lim) <= v[1]


def test_arch_extensible_below_inextensible(inextensible_limit):
    EI, EA, kGA = section(20.0)
    P, v = semicircular_arch_limit_load(R_ARCH, EI, EA, kGA)
    P_inext = inextensible_limit[0] * EI / R_ARCH**2
    assert P < P_inext
    assert P * R_ARCH**2 / EI == pytest.approx(10.35, rel=5e-3)
    assert P == pytest.approx(45.3e3, rel=5e-3)
    assert 45.0 < v < 50.0
    # each flexibility alone lowers the limit load too
    assert semicircular_arch_limit_load(R_ARCH, EI, EA=EA)[0] < P_inext
    assert semicircular_arch_limit_load(R_ARCH, EI, kGA=kGA)[0] < P_inext


# ---------------------------------------------------------------------------------------------
# beams, plates
# ---------------------------------------------------------------------------------------------


def test_cantilever_tip_deflection():
    P, L, E_, I = 10.0, 200.0, 2.1e5, 1.0e3
    w_eb = P * L**3 / (3 * E_ * I)
    assert cantilever_tip_deflection(P, L, E_, I) == pytest.approx(w_eb)
    assert cantilever_tip_deflection(P, L, E_, I, kGA=np.inf) == pytest.approx(w_eb)
    kGA = 5e5
    assert cantilever_tip_deflection(P, L, E_, I, kGA) - w_eb == pytest.approx(P * L / kGA)


@pytest.mark.parametrize("alpha", [0.5, 1.0, 4.0, 10.0])
def test_cantilever_tip_load_elastica_against_its_first_integral(alpha):
    """The shooting solution against the quadrature of the elastica's first integral:
    theta'^2 / 2 = alpha (sin theta_tip - sin theta) (theta'(1) = 0) gives the length
    1 = int dtheta / theta', the tip height z = int sin(theta) dtheta / theta', and, with the
    root moment alpha x_tip = theta'(0), x_tip = sqrt(2 sin(theta_tip) / alpha)."""
    L, EI = 2.0, 3.0
    u, w, t0 = cantilever_tip_load_elastica(alpha * EI / L**2, L, EI)

    def integral(f):  # int_0^t0 f(theta) / sqrt(2 alpha (sin t0 - sin theta)) dtheta
        def smooth(th):  # the 1 / sqrt(t0 - theta) singularity is the quadrature's weight
            return f(th) * np.sqrt((t0 - th) / (np.sin(t0) - np.sin(th))) if th < t0 else (
                f(th) / np.sqrt(np.cos(t0)))
        return quad(smooth, 0.0, t0, weight="alg", wvar=(0.0, -0.5), epsabs=1e-13,
                    epsrel=1e-13)[0] / np.sqrt(2.0 * alpha)

    assert integral(lambda th: 1.0) == pytest.approx(1.0, rel=1e-9)
    assert w / L == pytest.approx(integral(np.sin), rel=1e-9)
    assert 1.0 + u / L == pytest.approx(np.sqrt(2.0 * np.sin(t0) / alpha), rel=1e-9)


def test_cantilever_tip_load_elastica_limits():
    """Small loads: the linear tip deflection P L^3 / 3 EI and slope P L^2 / 2 EI, and the
    shortening of that cubic shape, -1/2 int w'^2 = -alpha^2 L / 15; and Bisshopp & Drucker's
    value w / L = 0.3017 at alpha = 1."""
    L, EI = 1.0, 1.0
    u, w, t0 = cantilever_tip_load_elastica(1e-3, L, EI)
    assert w == pytest.approx(1e-3 / 3.0, rel=1e-5)
    assert t0 == pytest.approx(1e-3 / 2.0, rel=1e-5)
    assert u == pytest.approx(-1e-6 * L / 15.0, rel=1e-3)
    assert cantilever_tip_load_elastica(1.0, L, EI)[1] == pytest.approx(0.3017, abs=1e-4)


def test_plate_buckling_stress():
    E_, nu, t, b = 2.1e5, 0.3, 2.0, 200.0
    s4 = plate_buckling_stress(4.0, E_, nu, t, b)
    assert s4 == pytest.approx(4 * np.pi**2 * E_ / (12 * (1 - nu**2)) * (t / b) ** 2)
    # a wide plate strip (k = (b/a)^2 with m=1, a << b) buckles as a plate-column of length a
    a = 20.0
    k_strip = (1 * b / a + a / (1 * b)) ** 2
    assert plate_buckling_stress((b / a) ** 2, E_, nu, t, b) == pytest.approx(
        np.pi**2 * E_ * t**2 / (12 * (1 - nu**2) * a**2))
    assert plate_buckling_stress(k_strip, E_, nu, t, b) > plate_buckling_stress((b / a) ** 2, E_, nu, t, b)


# ---------------------------------------------------------------------------------------------
# critical load from a load / end-shortening curve
# ---------------------------------------------------------------------------------------------


def synthetic_column_curve(xi0=0.0):
    """Load / end shortening of a clamped column: linear axial branch plus the elastica.

    Elastica branch parametrised by w/L = xi with P/Pcr = p(xi), Delta_b/L = d(xi); an
    imperfection xi0 is added as P = Pcr p(xi) (1 - xi0/xi), Delta_b = L (d(xi) - d(xi0)) (the
    small-deflection amplification xi = xi0/(1 - P/Pcr), on the elastica's stable branch)."""
    L, b, h = 500.0, 20.0, 10.0
    I, A = b * h**3 / 12, b * h
    Pcr = euler_critical_load_clamped(E, I, L)
    d = np.linspace(0, 0.03, 3001)
    xi = clamped_elastica_midspan_deflection(d)
    p = clamped_elastica_load_ratio(d)
    if xi0 == 0.0:
        P_post = Pcr * p
        shorten = P_post * L / (E * A) + d * L
        P_pre = np.linspace(0, Pcr, 200, endpoint=False)
        return np.r_[P_pre * L / (E * A), shorten], np.r_[P_pre, P_post], Pcr, Pcr * L / (E * A)
    d0 = brentq(lambda t: clamped_elastica_midspan_deflection(t) - xi0, 0.0, 0.03, xtol=1e-16)
    # fine near the origin: d ~ d0 / (1 - P/Pcr)^2 on the pre-buckling part
    d = np.unique(np.r_[d0 / (1 - np.linspace(0, 0.98, 300)) ** 2, d[d > d0]])
    xi = clamped_elastica_midspan_deflection(d)
    P = Pcr * clamped_elastica_load_ratio(d) * (1 - xi0 / xi)
    shorten = P * L / (E * A) + (d - d0) * L
    return shorten, P, Pcr, Pcr * L / (E * A)


def test_critical_load_bilinear_perfect_column():
    disp, load, Pcr, dcr = synthetic_column_curve()
    P_c, d_c = critical_load_bilinear(disp, load)
    assert P_c == pytest.approx(Pcr, rel=1e-3)
    assert d_c == pytest.approx(dcr, rel=1e-3)


def test_critical_load_bilinear_imperfect_column():
    disp, load, Pcr, dcr = synthetic_column_curve(xi0=3e-4)  # imperfection L/3333
    P_c, d_c = critical_load_bilinear(disp, load)
    assert P_c == pytest.approx(Pcr, rel=2e-2)
    assert d_c == pytest.approx(dcr, rel=2e-2)
    # the (low) bias shrinks with the imperfection and with a window farther from the knee
    err = [Pcr - critical_load_bilinear(*synthetic_column_curve(x)[:2])[0] for x in (1e-3, 3e-4, 1e-4)]
    assert err[0] > err[1] > err[2] > 0 and err[0] < 0.05 * Pcr
    P_far, _ = critical_load_bilinear(disp, load, post_range=(5 * dcr, 10 * dcr))
    assert P_c < P_far < Pcr
    with pytest.raises(ValueError):
        critical_load_bilinear(disp, load, post_range=(1e6, 2e6))


def test_plate_buckling_coefficient_uniaxial():
    assert plate_buckling_coefficient(1.0) == pytest.approx(4.0)
    # at a / b = sqrt(2) the modes of one and two half-waves have the same load, k = 4.5
    r2 = np.sqrt(2.0)
    assert plate_buckling_coefficient(r2, 1) == pytest.approx(4.5)
    assert plate_buckling_coefficient(r2, 2) == pytest.approx(4.5)
    assert plate_buckling_coefficient(1.5) == pytest.approx(plate_buckling_coefficient(1.5, 2))
    assert plate_buckling_coefficient(1.5) == pytest.approx(4.3403, abs=1e-4)
    assert plate_buckling_coefficient(7.3) >= 4.0 and plate_buckling_coefficient(7.3) < 4.01


def test_plate_shear_buckling_coefficient():
    """The double sine series converges (square plate: 9.3245) and reproduces the classical
    values 9.34 (square) and 6.55 (a / b = 2) of Timoshenko & Gere / Stein & Neff to their
    quoted digits."""
    k16, k24 = (plate_shear_buckling_coefficient(1.0, n) for n in (16, 24))
    assert abs(k16 / k24 - 1) < 3e-5
    assert k24 == pytest.approx(9.34, abs=0.02)
    assert plate_shear_buckling_coefficient(2.0, 24) == pytest.approx(6.55, abs=0.01)
