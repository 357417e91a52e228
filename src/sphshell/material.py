"""Constitutive law: isotropic linear elasticity in plane stress, integrated analytically through
the thickness to the stress resultants N, M, T of Eq. (19), with the transverse-shear correction
factor k = 5/6 (Reissner-Mindlin). Local orthonormal components in the frame {t1, t2, n}.

Strains enter as the membrane strain eps (2x2), the bending strain (change of curvature) kappa
(2x2) and the transverse shear strain gamma (2,), all Green-Lagrange measures of Eq. (18); the
resultants are work-conjugate to them (second Piola-Kirchhoff type), so that the strain energy
per unit reference area is  w = 1/2 (N:eps + M:kappa + T.gamma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numba import njit


@dataclass(frozen=True)
class ElasticMaterial:
    """Isotropic linear elastic material. Units consistent (e.g. MPa, t/mm^3)."""

    E: float
    nu: float
    rho: float
    shear_factor: float = 5.0 / 6.0

    def __post_init__(self):
        if not self.E > 0:
            raise ValueError(f"Young's modulus must be > 0, got {self.E}")
        if not -1.0 < self.nu < 0.5:
            raise ValueError(f"Poisson's ratio must lie in (-1, 0.5), got {self.nu}")
        if not self.rho > 0:
            raise ValueError(f"density must be > 0, got {self.rho}")

    @property
    def G(self) -> float:
        return self.E / (2.0 * (1.0 + self.nu))

    def membrane_wave_speed(self) -> float:
        """Plane-stress longitudinal wave speed sqrt(E / (rho (1 - nu^2)))."""
        return math.sqrt(self.E / (self.rho * (1.0 - self.nu ** 2)))

    def shear_wave_speed(self) -> float:
        """Transverse-shear wave speed sqrt(k G / rho)."""
        return math.sqrt(self.shear_factor * self.G / self.rho)


@njit(cache=True)
def membrane_stiffness(E, nu, t):
    """C_m = E t / (1 - nu^2): plane-stress membrane rigidity."""
    return E * t / (1.0 - nu * nu)


@njit(cache=True)
def shear_to_membrane_rigidity(kshear, nu):
    """kappa G t / C_m = kappa (1 - nu) / 2: transverse-shear over membrane rigidity."""
    return kshear * (1.0 - nu) / 2.0


@njit(cache=True)
def bending_stiffness(E, nu, t):
    """D = E t^3 / (12 (1 - nu^2)): plate bending rigidity."""
    return E * t ** 3 / (12.0 * (1.0 - nu * nu))


@njit(cache=True)
def plane_stress_resultant(stiffness, nu, e11, e22, e12):
    """Resultant of a symmetric 2x2 strain: S = C [(1 - nu) e + nu tr(e) I] (Eq. 19).

    e12 is the tensor (not engineering) shear component. Returns (S11, S22, S12).
    """
    tr = e11 + e22
    return (stiffness * ((1.0 - nu) * e11 + nu * tr),
            stiffness * ((1.0 - nu) * e22 + nu * tr),
            stiffness * (1.0 - nu) * e12)


@njit(cache=True)
def transverse_shear_resultant(E, nu, t, shear_factor, g1, g2):
    """T = k G t gamma (Eq. 19, Reissner-Mindlin with shear correction k)."""
    c = shear_factor * E / (2.0 * (1.0 + nu)) * t
    return c * g1, c * g2
