"""Analytic and semi-analytic reference solutions used to verify the SPH shell solver.

Every value is computed from its formula (no tables of reference numbers). Units are consistent
and chosen by the caller (the examples use mm, N, MPa).

Contents
--------
- Columns: Euler load of a clamped-clamped column, Engesser and Haringx shear corrections,
  the clamped-clamped elastica (load and mid-span deflection versus end shortening), and its
  extensible, shear-deformable (Reissner beam) counterpart, by quadrature.
- Semicircular clamped arch under a crown point load: symmetric equilibrium path and limit
  point of the geometrically exact (Reissner) planar beam, solved by shooting.
- Timoshenko cantilever tip deflection, a cantilever rolled up by an end rotation (uniform
  curvature, any angle), the large-deflection elastica of a cantilever under a tip load of
  fixed direction (by shooting), plate buckling stress and coefficients (uniaxial compression;
  pure shear by a double sine series).
- Detection of a critical load on a load / end-shortening curve (bilinear intersection).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq
from scipy.special import ellipe, ellipk, ellipkm1

__all__ = [
    "euler_critical_load_clamped",
    "timoshenko_critical_load",
    "haringx_critical_load",
    "clamped_elastica_load_ratio",
    "clamped_elastica_midspan_deflection",
    "clamped_column_path",
    "semicircular_arch_path",
    "semicircular_arch_limit_load",
    "cantilever_tip_deflection",
    "cantilever_end_rotation",
    "cantilever_tip_load_elastica",
    "plate_buckling_stress",
    "plate_buckling_coefficient",
    "plate_shear_buckling_coefficient",
    "critical_load_bilinear",
]


# ----------------------------------------------------------------------------------------------
# Columns
# ----------------------------------------------------------------------------------------------


def euler_critical_load_clamped(E, I, L):
    """Euler buckling load of a column clamped at both ends.

    Parameters
    ----------
    E, I, L : float or array_like
        Young's modulus, second moment of area, length.

    Returns
    -------
    float or ndarray
        ``4 pi^2 E I / L^2``.
    """
    # Timoshenko & Gere, Theory of Elastic Stability, Ch. 2 (clamped ends: effective length L/2)
    return 4.0 * np.pi**2 * E * I / L**2


def timoshenko_critical_load(P_euler, kGA):
    """Critical load with the Engesser shear correction.

    Parameters
    ----------
    P_euler : float or array_like
        Euler load of the shear-rigid column (same end conditions).
    kGA : float or array_like
        Shear stiffness (shear correction factor times G A); ``np.inf`` gives ``P_euler``.

    Returns
    -------
    float or ndarray
        ``P_e / (1 + P_e / kGA)``.
    """
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 2.17 (Engesser, shear on the normal)
    return P_euler / (1.0 + P_euler / kGA)


def haringx_critical_load(P_euler, kGA):
    """Critical load with the Haringx shear correction.

    Parameters
    ----------
    P_euler : float or array_like
        Euler load of the shear-rigid column.
    kGA : float or array_like
        Shear stiffness; ``np.inf`` gives ``P_euler``.

    Returns
    -------
    float or ndarray
        The root of ``P (1 + P / kGA) = P_e``, i.e. ``kGA (sqrt(1 + 4 P_e / kGA) - 1) / 2``.
        Always between the Engesser load and ``P_e``.
    """
    P_euler = np.asarray(P_euler, dtype=float)
    r = P_euler / np.asarray(kGA, dtype=float)
    # Haringx (1948), Philips Res. Rep. 3; Bazant & Cedolin, Stability of Structures, Sec. 1.7
    # written as P_e * 2 / (1 + sqrt(1 + 4 r)) to stay exact when kGA -> inf (r -> 0)
    out = 2.0 * P_euler / (1.0 + np.sqrt(1.0 + 4.0 * r))
    return out[()] if out.ndim == 0 else out


def _elastica_shortening_ratio(m, p):
    """``Delta / L = 2 (1 - E(k)/K(k))`` of the elastica, with ``m = k^2`` and ``p = 1 - m``."""
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 2.7 (end shortening of the elastica)
    # ellipkm1(p) = K(1 - p) keeps K accurate when m -> 1 (p is passed exactly)
    return 2.0 * (1.0 - ellipe(m) / ellipkm1(p))


def _clamped_elastica_parameter(delta_over_L):
    """Parameter ``m = k^2`` of the clamped elastica with end shortening ``delta_over_L``.

    Vectorised bisection (monotone, always bracketed): on ``m in [0, 1/2]`` for small shortening
    and on ``log(1 - m)`` for large shortening (``m`` close to 1, where ``1 - m`` must be kept
    exactly). Returns ``(m, 1 - m)``.
    """
    d = np.atleast_1d(np.asarray(delta_over_L, dtype=float))
    if np.any(d < 0.0) or np.any(d >= 2.0) or not np.all(np.isfinite(d)):
        raise ValueError("delta_over_L must lie in [0, 2) (2 is the limit k -> 1)")
    m = np.zeros_like(d)
    p = np.ones_like(d)
    d_half = _elastica_shortening_ratio(0.5, 0.5)
    small = (d > 0.0) & (d <= d_half)
    large = d > d_half
    if np.any(small):
        lo = np.zeros(small.sum())
        hi = np.full(small.sum(), 0.5)
        ds = d[small]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            up = _elastica_shortening_ratio(mid, 1.0 - mid) < ds
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        m[small] = 0.5 * (lo + hi)
        p[small] = 1.0 - m[small]
    if np.any(large):
        # 1 - m = exp(t); t = log(1e-300) covers d up to about 1.995
        lo = np.full(large.sum(), np.log(1e-300))
        hi = np.full(large.sum(), np.log(0.5))
        dl = d[large]
        if np.any(_elastica_shortening_ratio(1.0 - np.exp(lo), np.exp(lo)) < dl):
            raise ValueError("delta_over_L too close to 2 to be resolved in double precision")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            pm = np.exp(mid)
            up = _elastica_shortening_ratio(1.0 - pm, pm) > dl  # d decreases as t increases
            lo = np.where(up, mid, lo)
            hi = np.where(up, hi, mid)
        p[large] = np.exp(0.5 * (lo + hi))
        m[large] = 1.0 - p[large]
    return m, p


def _shape_like(x, values):
    return values[0] if np.ndim(x) == 0 else values.reshape(np.shape(x))


def clamped_elastica_load_ratio(delta_over_L):
    """Load ratio ``P / P_cr`` of the clamped-clamped elastica versus end shortening.

    Inextensible, shear-rigid column; ``P_cr = 4 pi^2 EI / L^2``.

    Parameters
    ----------
    delta_over_L : float or array_like
        End shortening over length, in ``[0, 2)``.

    Returns
    -------
    float or ndarray
        ``(2 K(k) / pi)^2`` with ``k`` solving ``Delta / L = 2 (1 - E(k) / K(k))``; 1 at zero
        shortening, ``1 + Delta/(2L) + 9/32 (Delta/L)^2 + ...`` for small shortening.

    Notes
    -----
    The clamped column of length L is one full wave of the elastica (four quarter waves of arc
    length K/alpha, alpha^2 = P/EI), so P = 16 K^2 EI / L^2. ``scipy.special.ellipk`` and
    ``ellipe`` take the parameter ``m = k^2``.
    """
    m, p = _clamped_elastica_parameter(delta_over_L)
    K = np.where(m > 0.5, ellipkm1(p), ellipk(m))
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 2.7: P = 4 K^2 EI / l^2 per half wave
    ratio = (2.0 * K / np.pi) ** 2
    return _shape_like(delta_over_L, ratio)


def clamped_elastica_midspan_deflection(delta_over_L):
    """Mid-span lateral deflection over length ``w / L`` of the clamped-clamped elastica.

    Parameters
    ----------
    delta_over_L : float or array_like
        End shortening over length, in ``[0, 2)``.

    Returns
    -------
    float or ndarray
        ``k / K(k)`` (``~ 2 sqrt(Delta/L) / pi`` for small shortening).

    Notes
    -----
    With sin(theta/2) = k sn(alpha s), the lateral coordinate is y = -(2k/alpha) cn(alpha s)
    + const. The clamped ends (theta = 0) are troughs at alpha s = 0 and 4K, mid-span is the
    crest at alpha s = 2K, so w = 4 k / alpha = k L / K with L = 4 K / alpha. Checked in the
    tests against a direct integration of the elastica ODE.
    """
    m, p = _clamped_elastica_parameter(delta_over_L)
    K = np.where(m > 0.5, ellipkm1(p), ellipk(m))
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 2.7 (deflection 2k/alpha per half wave)
    w = np.sqrt(m) / K
    return _shape_like(delta_over_L, w)


@functools.lru_cache(maxsize=4)
def _quarter_wave_nodes(n):
    """Gauss-Legendre nodes and weights on [0, pi/2]."""
    xg, wg = np.polynomial.legendre.leggauss(n)
    return 0.25 * np.pi * (xg + 1.0), 0.25 * np.pi * wg


def _reissner_quarter_wave(P, theta_q, EI, c, EA_inv, kGA_inv, n=64):
    """Arc length, axial and lateral projections of one quarter wave of the Reissner column.

    From an inflection point (M = 0, rotation theta_q) to a crest (theta = 0): the rotation
    obeys EI theta'' = -P sin(theta) (1 + c P cos(theta)), c = 1/kGA - 1/EA, whose first
    integral is EI theta'^2 / 2 = f(theta) - f(theta_q), f = P cos + c P^2 cos^2 / 2. With
    theta = theta_q sin(phi) the integrals over phi in [0, pi/2] are regular (Gauss-Legendre).
    Returns (s, x, z): undeformed length, and the x- and z-extent of the deformed quarter wave.
    """
    phi, wq = _quarter_wave_nodes(n)
    th = theta_q * np.sin(phi)
    # f(th) - f(theta_q) = (cos th - cos theta_q) (P + c P^2 (cos th + cos theta_q) / 2), with
    # cos th - cos theta_q = 2 sin((theta_q + th)/2) sin((theta_q - th)/2) and
    # theta_q - th = 2 theta_q sin^2(pi/4 - phi/2): no cancellation near phi = pi/2
    half_gap = theta_q * np.sin(0.25 * np.pi - 0.5 * phi) ** 2
    dcos = 2.0 * np.sin(0.5 * (theta_q + th)) * np.sin(half_gap)
    g = dcos * (P + 0.5 * c * P * P * (np.cos(th) + np.cos(theta_q)))
    # d theta / ds = sqrt(2 g / EI); d theta = theta_q cos(phi) d phi; the ratio
    # cos(phi) / sqrt(sin(half_gap)) stays finite at phi = pi/2
    ds = theta_q * np.cos(phi) / np.sqrt(2.0 * g / EI)
    eps = -P * np.cos(th) * EA_inv  # axial strain N / EA, N = -P cos(theta)
    gam = P * np.sin(th) * kGA_inv  # shear strain Q / kGA, Q = P sin(theta)
    # Reissner (1972) kinematics: r' = (1 + eps) t + gamma n, t = (cos, sin), n = (-sin, cos)
    x = (1.0 + eps) * np.cos(th) - gam * np.sin(th)
    z = (1.0 + eps) * np.sin(th) + gam * np.cos(th)
    return float(wq @ ds), float(wq @ (x * ds)), float(wq @ (z * ds))


def clamped_column_path(L, EI, EA=None, kGA=None, shortening=None, theta_max=None, n=41):
    """Post-buckling path of the clamped-clamped column as a geometrically exact (Reissner)
    planar beam: extensible (EA) and shear-deformable (kGA), the extension of the elastica that
    a shell model of the column should converge to (the inextensible, shear-rigid elastica
    lies above it: :func:`clamped_elastica_load_ratio`).

    Parameters
    ----------
    L, EI : float
        Length and bending stiffness.
    EA, kGA : float, optional
        Axial and shear stiffness; ``None`` means inextensible / shear rigid (then the path is
        the classical elastica).
    shortening : array_like, optional
        End shortenings (beyond the bifurcation) at which to return the path. Default: ``n``
        points of the rotation at the inflection points up to ``theta_max`` (default 2 rad).

    Returns
    -------
    dict of ndarrays: ``shortening``, ``load`` (axial compression P), ``deflection`` (mid-span
    lateral deflection), ``theta`` (the rotation at the inflection points, L/4 from each end).

    Notes
    -----
    The symmetric buckled column is four identical quarter waves (clamp to inflection and
    inflection to mid-span, mirrored): the axial force is P everywhere and the moment vanishes
    at the inflection points, so a quarter wave is fixed by P and its rotation theta_q there.
    For each theta_q, P is the root of quarter length = L/4 (Brent); the end shortening is
    L - 4 x_q and the mid-span deflection 2 z_q. Linearised, the load at theta_q -> 0 solves
    P (1 + P (1/kGA - 1/EA)) = 4 pi^2 EI / L^2: Haringx's shear correction (the shear strain
    is measured on the rotated cross-section, as in a Reissner-Mindlin shell), raised slightly
    by the extension. Reissner, ZAMP 23 (1972) 795; Bazant & Cedolin, Stability of Structures,
    Sec. 1.7 (Haringx).
    """
    EA_inv = 0.0 if EA is None else 1.0 / EA
    kGA_inv = 0.0 if kGA is None else 1.0 / kGA
    c = kGA_inv - EA_inv
    Pe = 4.0 * np.pi ** 2 * EI / L ** 2

    def load_at(theta_q):
        def excess(P):
            return _reissner_quarter_wave(P, theta_q, EI, c, EA_inv, kGA_inv)[0] - 0.25 * L
        lo, hi = 0.5 * Pe, 2.0 * Pe
        while excess(hi) > 0.0:  # the quarter wave shortens as P grows
            hi *= 2.0
        return brentq(excess, lo, hi, xtol=1e-13 * Pe, rtol=1e-14)

    def state(theta_q):
        P = load_at(theta_q)
        _, xq, zq = _reissner_quarter_wave(P, theta_q, EI, c, EA_inv, kGA_inv)
        return P, L - 4.0 * xq, 2.0 * zq

    if shortening is None:
        thetas = np.linspace(0.0, 2.0 if theta_max is None else theta_max, n + 1)[1:]
    else:
        D = np.atleast_1d(np.asarray(shortening, float))
        lo_t = 1e-6
        D_lo = state(lo_t)[1]
        if np.any(D <= D_lo):
            raise ValueError(f"shortening must exceed the bifurcation's {D_lo:.6g}")
        thetas = []
        for d in D:
            for hi_t in (0.5, 1.0, 2.0, 3.0):  # rotations at the inflection points (< pi)
                if state(hi_t)[1] >= d:
                    break
            else:
                raise ValueError(f"shortening {d} beyond the range of the solver")
            thetas.append(brentq(lambda q: state(q)[1] - d, lo_t, hi_t, xtol=1e-14))
        thetas = np.array(thetas)
    out = np.array([state(q) for q in thetas])
    return {"shortening": out[:, 1], "load": out[:, 0], "deflection": out[:, 2],
            "theta": np.asarray(thetas)}


# ----------------------------------------------------------------------------------------------
# Semicircular clamped arch under a crown point load (Reissner planar beam, shooting)
# ----------------------------------------------------------------------------------------------


def _arch_rhs(z, h, p, a, b):
    """Dimensionless Reissner equations of the half arch and their variational equations.

    State ``z`` (16, ...): ``x, y, phi, m`` then the derivatives of these four with respect to
    the unknowns ``(p, h, m0)`` stored row-major as ``dz[i] / du[j]`` at ``4 + 3 i + j``.
    """
    x, y, phi, m = z[0], z[1], z[2], z[3]
    S = z[4:].reshape((4, 3) + np.shape(x))
    nx, ny = -h, -0.5 * p  # internal force (by the crown side on the support side), constant
    c, s = np.cos(phi), np.sin(phi)
    N = nx * c + ny * s  # axial force (tension positive)
    Q = -nx * s + ny * c  # transverse shear force
    # Reissner (1972), ZAMP 23, 795: x' = (1 + eps) cos(phi) - gamma sin(phi), eps = N/EA, ...
    xp = (1.0 + a * N) * c - b * Q * s
    yp = (1.0 + a * N) * s + b * Q * c
    php = m - 1.0  # M = EI (phi' - phi0'), phi0' = -1/R  (dimensionless m = M R / EI)
    mp = -(xp * ny - yp * nx)  # moment balance m' + r' x n = 0
    # partial derivatives with respect to phi and the force components
    xp_phi = (a - b) * Q * c - (1.0 + (a - b) * N) * s
    yp_phi = (a - b) * Q * s + (1.0 + (a - b) * N) * c
    xp_nx, yp_nx = a * c * c + b * s * s, (a - b) * s * c
    xp_ny, yp_ny = (a - b) * s * c, a * s * s + b * c * c
    mp_phi = -(xp_phi * ny - yp_phi * nx)
    mp_nx = -(xp_nx * ny - yp_nx * nx - yp)
    mp_ny = -(xp_ny * ny + xp - yp_ny * nx)
    # d(nx, ny)/d(p, h, m0) = (0, -1, 0), (-1/2, 0, 0)
    zero = 0.0 * x
    dnx = (zero, zero - 1.0, zero)
    dny = (zero - 0.5, zero, zero)
    dS = np.empty_like(S)
    for j in range(3):
        dphi, dm = S[2, j], S[3, j]
        dS[0, j] = xp_phi * dphi + xp_nx * dnx[j] + xp_ny * dny[j]
        dS[1, j] = yp_phi * dphi + yp_nx * dnx[j] + yp_ny * dny[j]
        dS[2, j] = dm
        dS[3, j] = mp_phi * dphi + mp_nx * dnx[j] + mp_ny * dny[j]
    head = np.stack([xp, yp, php, mp])
    return np.concatenate([head, dS.reshape((12,) + np.shape(x))])


def _arch_shoot(u, v, a, b, n_steps, rtol):
    """Integrate from the crown to the support; return residual (3,) and Jacobian (3, 3)."""
    p, h, m0 = u
    z0 = np.zeros(16)
    z0[1] = 1.0 - v  # crown: x = 0, y = 1 - v, phi = 0, m = m0
    z0[3] = m0
    z0[4 + 3 * 3 + 2] = 1.0  # d m / d m0 = 1
    s0, s1 = 0.5 * np.pi, 0.0
    if n_steps is None:
        sol = solve_ivp(lambda s, z: _arch_rhs(z, h, p, a, b), (s0, s1), z0,
                        method="DOP853", rtol=rtol, atol=rtol * 1e-2)
        if not sol.success:
            raise RuntimeError(f"arch integration failed: {sol.message}")
        z = sol.y[:, -1]
    else:
        # classical fourth-order Runge-Kutta with n_steps equal steps (convergence studies)
        ds = (s1 - s0) / int(n_steps)
        z = z0
        for _ in range(int(n_steps)):
            k1 = _arch_rhs(z, h, p, a, b)
            k2 = _arch_rhs(z + 0.5 * ds * k1, h, p, a, b)
            k3 = _arch_rhs(z + 0.5 * ds * k2, h, p, a, b)
            k4 = _arch_rhs(z + ds * k3, h, p, a, b)
            z = z + ds / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    # support (clamped): x = -1, y = 0, phi = pi/2
    res = np.array([z[0] + 1.0, z[1], z[2] - 0.5 * np.pi])
    jac = z[4:].reshape(4, 3)[:3]
    return res, jac


def _arch_solve(u0, v, a, b, n_steps, rtol, tol=1e-11, maxiter=30):
    """Newton iteration on the shooting residual; returns the unknowns and the Jacobian."""
    u = np.array(u0, dtype=float)
    res, jac = _arch_shoot(u, v, a, b, n_steps, rtol)
    for _ in range(maxiter):
        du = np.linalg.solve(jac, -res)
        # backtracking on the residual norm (the predictor is usually close enough for t = 1)
        t, r0 = 1.0, np.linalg.norm(res)
        while True:
            res_t, jac_t = _arch_shoot(u + t * du, v, a, b, n_steps, rtol)
            if np.linalg.norm(res_t) < r0 or t < 1e-3:
                break
            t *= 0.5
        u, res, jac = u + t * du, res_t, jac_t
        if np.linalg.norm(t * du) <= tol * (1.0 + np.linalg.norm(u)) and np.linalg.norm(res) < 1e-9:
            return u, jac
    raise RuntimeError(f"arch shooting did not converge at crown displacement {v} R")


def _arch_parameters(R, EI, EA, kGA):
    a = 0.0 if EA is None else EI / (EA * R**2)  # extensibility EI/(EA R^2)
    b = 0.0 if kGA is None else EI / (kGA * R**2)  # shear flexibility EI/(kGA R^2)
    return a, b


def _arch_dp_dv(jac):
    # residual depends on v only through y(0) = 1 - v + ..., so dr/dv = (0, -1, 0)
    return np.linalg.solve(jac, np.array([0.0, 1.0, 0.0]))


def semicircular_arch_path(R, EI, EA=None, kGA=None, n=81, v_max=None, n_steps=None,
                           rtol=1e-11, return_all=False):
    """Symmetric equilibrium path of a clamped semicircular arch under a crown point load.

    Planar geometrically exact (Reissner) beam. The mid-surface is a half circle of radius R,
    both ends are clamped at the ends of the diameter, the load P at the crown points towards
    the centre. The path is traced in displacement control (crown displacement prescribed), so
    it passes the limit point.

    Parameters
    ----------
    R : float
        Mid-surface radius.
    EI : float
        Bending stiffness.
    EA, kGA : float, optional
        Axial and shear stiffness; ``None`` means inextensible / shear rigid.
    n : int
        Number of points on the path, equally spaced in crown displacement from 0 to ``v_max``.
    v_max : float, optional
        Largest crown displacement; default ``0.8 R`` (the inextensible limit point is near
        ``0.48 R``).
    n_steps : int, optional
        ``None``: adaptive DOP853 (``solve_ivp``, tolerance ``rtol``); an integer: classical
        RK4 with that many equal steps on the half arch (for convergence studies).
    rtol : float
        Relative tolerance of the adaptive integration.
    return_all : bool
        Also return the crown thrust H and the crown moment M0.

    Returns
    -------
    crown_displacement, load : ndarray
        Crown displacement (towards the centre) and load P; with ``return_all`` also ``H, M0``.

    Notes
    -----
    By symmetry only the half arch 0 <= s <= pi R / 2 is modelled (s from the support). With
    the reference shape x0 = -R cos(s/R), y0 = R sin(s/R) and tangent angle phi (phi0 = pi/2 -
    s/R), the Reissner equations are ::

        x' = (1 + eps) cos(phi) - gamma sin(phi),   y' = (1 + eps) sin(phi) + gamma cos(phi),
        phi' = M / EI - 1 / R,                      M' = -(x' n_y - y' n_x),
        eps = N / EA,  gamma = Q / kGA,  N = n . t,  Q = n . n_perp,

    where the internal force n = (-H, -P/2) is constant (no distributed load): half of the
    crown load and the horizontal thrust H from the other half.
    Unknowns: P, H and the crown moment M0. Boundary conditions: at the crown x = 0, phi = 0,
    y = R - v (prescribed crown displacement v), M = M0 (start of the integration); at the
    clamped support x = -R, y = 0, phi = pi/2 (the three shooting equations, solved by Newton
    with the Jacobian from the variational equations).
    """
    a, b = _arch_parameters(R, EI, EA, kGA)
    vs = np.linspace(0.0, 0.8 if v_max is None else v_max / R, int(n))
    u, u_prev, v_prev = np.zeros(3), None, None
    out = np.zeros((len(vs), 3))
    for i, v in enumerate(vs):
        if i == 0:
            guess = np.zeros(3)
        elif u_prev is None:
            guess = u + (v - vs[i - 1]) * _arch_dp_dv(jac)
        else:  # secant predictor
            guess = u + (u - u_prev) * (v - vs[i - 1]) / (vs[i - 1] - v_prev)
        u_new, jac = _arch_solve(guess, v, a, b, n_steps, rtol)
        if i > 0:
            u_prev, v_prev = u, vs[i - 1]
        u = u_new
        out[i] = u
    scale = EI / R**2  # p = P R^2 / EI, h = H R^2 / EI, m0 = M0 R / EI
    disp, load = vs * R, out[:, 0] * scale
    if return_all:
        return disp, load, out[:, 1] * scale, out[:, 2] * EI / R
    return disp, load


def semicircular_arch_limit_load(R, EI, EA=None, kGA=None, n_steps=None, rtol=1e-11):
    """Limit point of the symmetric path of the clamped semicircular arch (crown point load).

    Same model, unknowns and boundary conditions as :func:`semicircular_arch_path`.

    Parameters
    ----------
    R, EI : float
        Radius and bending stiffness.
    EA, kGA : float, optional
        Axial and shear stiffness; ``None`` means inextensible / shear rigid.
    n_steps, rtol : optional
        Integration control, see :func:`semicircular_arch_path`.

    Returns
    -------
    P_limit, crown_displacement_at_limit : float

    Notes
    -----
    The path is marched in steps of 0.02 R until dP/dv changes sign; the limit point dP/dv = 0 is
    then located by Brent's method, with dP/dv from the implicit function theorem on the
    shooting equations. Only the symmetric path is followed: an asymmetric bifurcation, if it
    comes first, is not detected.
    """
    a, b = _arch_parameters(R, EI, EA, kGA)
    dv = 0.02
    u, jac = np.zeros(3), _arch_shoot(np.zeros(3), 0.0, a, b, n_steps, rtol)[1]
    v, slope = 0.0, _arch_dp_dv(jac)
    cache = {}

    def slope_at(vq, guess):
        uq, jq = _arch_solve(guess, vq, a, b, n_steps, rtol)
        cache[vq] = uq
        return _arch_dp_dv(jq)

    while True:
        v_new = v + dv
        if v_new > 1.0:
            raise RuntimeError("no limit point found for crown displacements up to R")
        slope_new = slope_at(v_new, u + dv * slope)
        u_new = cache[v_new]
        if slope_new[0] <= 0.0:
            break
        u, v, slope = u_new, v_new, slope_new
    u_lo = u.copy()
    v_lim = brentq(lambda vq: slope_at(vq, u_lo + (vq - v) * slope)[0], v, v_new,
                   xtol=1e-13, rtol=4 * np.finfo(float).eps)
    u_lim = cache.get(v_lim)
    if u_lim is None:
        u_lim = _arch_solve(u_lo + (v_lim - v) * slope, v_lim, a, b, n_steps, rtol)[0]
    return u_lim[0] * EI / R**2, v_lim * R


# ----------------------------------------------------------------------------------------------
# Beams and plates
# ----------------------------------------------------------------------------------------------


def cantilever_tip_deflection(P, L, E, I, kGA=None):
    """Tip deflection of a cantilever under a tip load (Timoshenko beam, small deflection).

    Parameters
    ----------
    P, L, E, I : float or array_like
        Tip load, length, Young's modulus, second moment of area.
    kGA : float, optional
        Shear stiffness; ``None`` gives the Euler-Bernoulli value.

    Returns
    -------
    float or ndarray
        ``P L^3 / (3 E I) + P L / kGA``.
    """
    # Timoshenko & Gere, Mechanics of Materials (cantilever bending + shear deflection P L / kGA)
    w = P * L**3 / (3.0 * E * I)
    return w if kGA is None else w + P * L / kGA


def cantilever_end_rotation(theta, L, EI):
    """Tip displacement and end moment of a cantilever whose free end is turned by theta
    (radians, any size) about the axis normal to its plane of bending, nothing else loading it.

    With the tip otherwise free the moment is uniform, so the curvature is theta / L everywhere
    and the inextensible axis is a circular arc through the clamp, tangent to the undeformed
    axis there: at theta = 2 pi it closes into a full circle and the tip is back at the clamp.
    For a plate strip with nu = 0 the beam and plate bending stiffnesses coincide
    (EI = E b t^3 / 12), which is how the shell solver's version of the problem is set up.

    Returns (u_axial, u_transverse, M): the tip displacement along the undeformed axis and
    across it (towards the side the end turns to), and the end moment EI theta / L.
    """
    # Euler-Bernoulli pure bending, Timoshenko & Gere: kappa = M / EI, arc of radius L / theta
    theta = np.asarray(theta, float)
    small = np.abs(theta) < 1e-6
    t = np.where(small, 1.0, theta)
    sin_ratio = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(t) / t)
    cos_ratio = np.where(small, theta / 2.0 - theta ** 3 / 24.0, (1.0 - np.cos(t)) / t)
    u_axial = L * (sin_ratio - 1.0)  # x = (L / theta) sin(theta) - L
    u_transverse = L * cos_ratio  # z = (L / theta) (1 - cos(theta))
    if theta.ndim == 0:
        return float(u_axial), float(u_transverse), float(EI * theta / L)
    return u_axial, u_transverse, EI * theta / L


def _tip_load_shoot(kappa0, alpha):
    """theta, theta', x, z at s = 1 of theta'' = -alpha cos(theta) from theta(0) = 0,
    theta'(0) = kappa0 (arc length and coordinates in units of L)."""
    def rhs(_, y):
        return (y[1], -alpha * np.cos(y[0]), np.cos(y[0]), np.sin(y[0]))

    sol = solve_ivp(rhs, (0.0, 1.0), (0.0, kappa0, 0.0, 0.0), method="DOP853",
                    rtol=1e-12, atol=1e-14)
    return sol.y[:, -1]


def cantilever_tip_load_elastica(P, L, EI):
    """Large deflection of a cantilever under a tip load P of fixed direction, normal to the
    undeformed axis: the inextensible, shear-rigid elastica (Bisshopp & Drucker 1945).

    With alpha = P L^2 / EI and theta the slope of the axis along the arc length s (in units of
    L), moment balance gives theta'' = -alpha cos(theta), with theta(0) = 0 at the clamp and
    theta'(1) = 0 at the free tip (no end moment). It is solved by shooting on the root
    curvature theta'(0) in [0, alpha] (theta'(0) = alpha x_tip / L <= alpha).

    Returns (u_axial, w, theta_tip): the tip displacement along the undeformed axis (negative:
    the tip moves towards the clamp), along the load, and the slope at the tip (radians).
    """
    # Bisshopp & Drucker, Q. Appl. Math. 3 (1945) 272: EI theta'' = -P cos(theta)
    alpha = P * L * L / EI
    if alpha == 0.0:
        return 0.0, 0.0, 0.0
    k0 = brentq(lambda k: _tip_load_shoot(k, alpha)[1], 0.0, alpha, xtol=1e-14, rtol=1e-14)
    theta, _, x, z = _tip_load_shoot(k0, alpha)
    return float(L * (x - 1.0)), float(L * z), float(theta)


def plate_buckling_stress(k, E, nu, t, b):
    """Critical stress of a simply supported plate under uniaxial compression.

    Parameters
    ----------
    k : float or array_like
        Buckling coefficient (4 for a long plate, ``(m b/a + a/(m b))^2`` in general).
    E, nu : float
        Young's modulus and Poisson's ratio.
    t, b : float
        Thickness and loaded width.

    Returns
    -------
    float or ndarray
        ``k pi^2 D / (b^2 t)`` with ``D = E t^3 / (12 (1 - nu^2))``.
    """
    D = E * t**3 / (12.0 * (1.0 - nu**2))  # flexural rigidity of the plate
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 9.2 (sigma_cr = k pi^2 D / (b^2 t))
    return k * np.pi**2 * D / (b**2 * t)


def plate_buckling_coefficient(aspect, half_waves=None):
    """Buckling coefficient k of a simply supported plate a x b under uniaxial compression
    along a (aspect = a / b): min over m of (m b / a + a / (m b))^2, or that of the mode with
    ``half_waves`` = m half-waves along a (one across)."""
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 9.2, Eq. (9-8)
    if half_waves is not None:
        m = float(half_waves)
        return (m / aspect + aspect / m) ** 2
    m_best = max(1, int(np.floor(aspect)))
    return min((m / aspect + aspect / m) ** 2 for m in (m_best, m_best + 1))


def _sine_series_coupling(m, p):
    """int_0^pi cos(m u) sin(p u) du."""
    return 0.0 if (m + p) % 2 == 0 else 2.0 * p / (p * p - m * m)


def plate_shear_buckling_coefficient(aspect, terms=20):
    """Buckling coefficient k_s = tau_cr b^2 t / (pi^2 D) of a simply supported plate a x b
    (aspect = a / b >= 1) under pure shear, by the Ritz method with the double sine series
    w = sum a_mn sin(m pi x / a) sin(n pi y / b), m, n <= terms.

    The second variation int D (lap w)^2 + 2 N_xy w_x w_y = 0 gives A c = -N_xy B c with A
    diagonal (the bending energy of each term) and B coupling the terms with m + p and n + q
    odd; the critical N_xy is 1 / the largest eigenvalue of A^-1 B (they come in +/- pairs: the
    sign of the shear does not matter). 20 terms give 9.3246 for the square plate, 24 give
    9.3245 (the often-quoted 9.34 is Timoshenko's shorter series).
    """
    # Timoshenko & Gere, Theory of Elastic Stability, Sec. 9.7 (energy method, double series)
    a, b = float(aspect), 1.0
    modes = [(m, n) for m in range(1, terms + 1) for n in range(1, terms + 1)]
    A = np.array([(a * b / 4.0) * np.pi ** 4 * (m * m / (a * a) + n * n / (b * b)) ** 2
                  for m, n in modes])
    B = np.zeros((len(modes), len(modes)))
    for i, (m, n) in enumerate(modes):
        for j, (p, q) in enumerate(modes):
            if (m + p) % 2 and (n + q) % 2:
                B[i, j] = (m * q * _sine_series_coupling(m, p) * _sine_series_coupling(q, n)
                           + n * p * _sine_series_coupling(p, m) * _sine_series_coupling(n, q))
    inv_sqrt = 1.0 / np.sqrt(A)  # symmetric form A^-1/2 B A^-1/2 (D = 1)
    mu = np.linalg.eigvalsh(inv_sqrt[:, None] * B * inv_sqrt[None, :])
    return float(b * b / (np.pi ** 2 * mu.max()))


# ----------------------------------------------------------------------------------------------
# Critical load from a load / end-shortening curve
# ----------------------------------------------------------------------------------------------


def critical_load_bilinear(displacement, load, post_range=None, pre_fraction=0.5,
                           post_factors=(3.0, 6.0)):
    """Critical load from the intersection of pre- and post-buckling straight lines.

    Parameters
    ----------
    displacement, load : array_like
        Load / end-shortening curve, ordered along the loading, starting near the origin.
    post_range : (float, float), optional
        Displacement window ``[a, b]`` of the early post-buckling branch. Default:
        ``post_factors`` times the knee displacement ``Delta_knee = P_max / k_0``, where
        ``k_0`` is the pre-buckling slope (the displacement at which the pre-buckling line
        reaches the maximum load), i.e. ``[3, 6] Delta_knee``.
    pre_fraction : float
        The pre-buckling line passes through the origin and is fitted (least squares) on the
        first points of the curve, up to the first one whose load reaches
        ``pre_fraction * P_max``.
    post_factors : (float, float)
        Multiples of ``Delta_knee`` for the default window.

    Returns
    -------
    P_c, Delta_c : float
        Load and displacement at the intersection of the two lines.

    Notes
    -----
    With an imperfection the knee is rounded and the load only approaches P_cr slowly
    (P ~ P_cr (1 - w0/w) for a mode-affine imperfection w0), so the estimate is biased low, the
    more so the larger the imperfection and the closer the window is to the knee. On the
    synthetic clamped column of the tests (slenderness 173) the bias with the default window
    is below 0.1 % without imperfection and a few per cent for w0 = L/1000; a window farther
    out reduces it as long as the post-buckling branch stays nearly straight.
    """
    d = np.asarray(displacement, dtype=float)
    P = np.asarray(load, dtype=float)
    P_max = np.max(P)
    above = np.nonzero(P >= pre_fraction * P_max)[0]
    n_pre = above[0] if above.size else len(P)
    dp, Pp = d[:n_pre], P[:n_pre]
    keep = dp != 0.0
    if np.count_nonzero(keep) < 1:
        raise ValueError("no pre-buckling points below pre_fraction * P_max")
    k0 = np.dot(dp[keep], Pp[keep]) / np.dot(dp[keep], dp[keep])  # least squares, P = k0 d
    if post_range is None:
        d_knee = P_max / k0
        post_range = (post_factors[0] * d_knee, post_factors[1] * d_knee)
    sel = (d >= post_range[0]) & (d <= post_range[1])
    if np.count_nonzero(sel) < 2:
        raise ValueError(f"fewer than 2 points in the post-buckling window {post_range}")
    k1, c1 = np.polyfit(d[sel], P[sel], 1)  # P = k1 d + c1
    delta_c = c1 / (k0 - k1)
    return float(k0 * delta_c), float(delta_c)


def clamped_elastica_load_ratio_from_deflection(w_over_L):
    """P/Pcr of the clamped-clamped elastica as a function of its mid-span deflection w/L.

    Parametrised by the modulus k: P/Pcr = (2K(k)/pi)^2 and w/L = k/K(k) (Timoshenko & Gere,
    Sec. 2.7), inverted by interpolation on a fine k grid, on the rising part of w(k).
    """
    k = np.linspace(0.0, 0.99, 20001)
    K = ellipk(k * k)
    w = k / K
    rising = slice(0, int(np.argmax(w)) + 1)  # w/L peaks (about 0.3) before k = 1
    k, K, w = k[rising], K[rising], w[rising]
    if np.any(np.asarray(w_over_L) > w[-1]):
        raise ValueError(f"w/L beyond the clamped elastica's maximum {w[-1]:.4f}")
    return np.interp(np.asarray(w_over_L, float), w, (2.0 * K / np.pi) ** 2)


def critical_load_from_postbuckling(deflection, load, L, w0=0.0, window=(0.05, 0.25)):
    """Critical (bifurcation) load of a clamped column from its post-buckling branch.

    Definition used by sphshell for explicit runs: the single factor Pc that best fits
    (least squares) load = Pc * g(w/L) * (1 - w0/w) on the branch window[0] L <= w <= window[1] L,
    where w is the mid-span lateral deflection, g the clamped elastica's load ratio as a
    function of w/L (above) and (1 - w0/w) the first-order amplification of an initial
    imperfection of amplitude w0 in the buckling mode (Timoshenko & Gere, Sec. 1.11). The
    quasi-static post-buckling branch is used because the pre-buckling branch of a dynamic
    displacement-driven run overshoots Pc (the lateral deflection lags the load). Returns
    (Pc, number of points used).
    """
    w = np.asarray(deflection, float)
    P = np.asarray(load, float)
    sel = (w >= window[0] * L) & (w <= window[1] * L)
    if sel.sum() < 3:
        raise ValueError("too few post-buckling points in the fitting window")
    g = clamped_elastica_load_ratio_from_deflection(w[sel] / L) * (1.0 - w0 / w[sel])
    return float(np.sum(P[sel] * g) / np.sum(g * g)), int(sel.sum())
