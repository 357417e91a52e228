"""The paper's validation cases as ready-made models (Lin et al. 2013, Sec. 5).

Euler column (Sec. 5.1): L = 200, b = 10, h = 5 mm, E = 210000 MPa, nu = 0.3,
rho = 7.85e-9 t/mm^3, 50 x 5 particles, both ends clamped, end shortening 60 mm over 30 ms.

Choices the paper leaves open, documented here:

* imperfection: the first buckling mode of the clamped column, w0 (1 - cos 2 pi x/L)/2, with
  w0 = L/1000 = 0.2 mm (the usual engineering bow imperfection); normals follow the slope;
* loading: the end shortening follows a smooth step (zero velocity and acceleration at both
  ends) over the 30 ms;
* quasi-static control: mass-proportional damping alpha = 0.25 omega_1, omega_1 the first
  bending frequency of the clamped-clamped beam (4.730^2/L^2 sqrt(EI/(rho A))), i.e. 12.5 %
  of critical damping in that mode; the run reports the dissipated energy so the user can
  judge its effect;
* axial force: the reaction of the moving end, compression positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .boundary import PrescribedDisplacement, Support, smooth_step
from .explicit import ExplicitSettings, ExplicitSolver
from .geometry import rectangular_plate
from .material import ElasticMaterial
from .model import DEFAULT_GRADIENT_ORDER, DEFAULT_H_FACTOR, model_from_geometry

STEEL = ElasticMaterial(E=210000.0, nu=0.3, rho=7.85e-9)


@dataclass
class ColumnCase:
    length: float = 200.0
    width: float = 10.0
    thickness: float = 5.0
    nx: int = 50
    ny: int = 5
    shortening: float = 60.0
    duration: float = 0.03
    imperfection: float = 0.2  # mode-1 amplitude w0 (mm), L/1000
    damping_fraction: float = 0.25  # alpha = fraction * omega_1
    h_factor: float = DEFAULT_H_FACTOR
    gradient_order: int = DEFAULT_GRADIENT_ORDER
    material: ElasticMaterial = STEEL

    @property
    def inertia(self) -> float:
        return self.width * self.thickness ** 3 / 12.0

    @property
    def euler_load(self) -> float:
        return 4.0 * math.pi ** 2 * self.material.E * self.inertia / self.length ** 2

    @property
    def first_bending_frequency(self) -> float:
        """omega_1 of the clamped-clamped Euler-Bernoulli beam (rad/s)."""
        m = self.material
        area = self.width * self.thickness
        return (4.730 / self.length) ** 2 * math.sqrt(m.E * self.inertia / (m.rho * area))


def euler_column(case: ColumnCase = ColumnCase(), **settings):
    """Model, conditions and settings of the clamped Euler column; returns a solver."""
    g = rectangular_plate(case.length, case.width, case.nx, case.ny)
    x = g.positions[:, 0]
    w0 = case.imperfection
    g.positions[:, 2] = 0.5 * w0 * (1.0 - np.cos(2.0 * np.pi * x / case.length))
    slope = 0.5 * w0 * 2.0 * np.pi / case.length * np.sin(2.0 * np.pi * x / case.length)
    normals = np.stack([-slope, np.zeros_like(slope), np.ones_like(slope)], axis=1)
    g.normals[:] = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    model = model_from_geometry(g, case.thickness, case.material, h_factor=case.h_factor,
                                gradient_order=case.gradient_order, source="euler column")
    conditions = [
        Support(g.sets["x0"], ("clamped",)),
        Support(g.sets["x1"], ("uy", "uz", "r1", "r2")),
        PrescribedDisplacement(g.sets["x1"], {"ux": -case.shortening}, smooth_step(case.duration)),
    ]
    opts = dict(duration=case.duration, output_interval=case.duration / 600.0,
                damping=case.damping_fraction * case.first_bending_frequency)
    opts.update(settings)
    return ExplicitSolver(model, conditions, ExplicitSettings(**opts))


def column_history(solver: ExplicitSolver, case: ColumnCase):
    """Monitor recording time, end shortening, axial force (reaction at the loaded end),
    mid-span deflection, energies, and the axial reaction at the fixed end (compression
    positive, like the axial force; the two differ by the inertia and the damping drag of the
    column, Sigma m (a + alpha v))."""
    sets = solver.model.sets
    X = solver.model.positions
    mid = np.flatnonzero(np.isclose(X[:, 0], X[np.argmin(np.abs(X[:, 0] - case.length / 2)), 0]))
    rows = []

    def monitor(sv):
        e = sv.energies
        st = sv.state
        rows.append((st.t, -float(np.mean(st.x[sets["x1"], 0] - X[sets["x1"], 0])),
                     -float(sv.reaction(sets["x1"])[0]), float(np.mean(st.x[mid, 2])),
                     e.internal, e.hourglass, e.kinetic, e.external_work, e.viscous_dissipation,
                     e.damping_dissipation, e.filter_dissipation, e.balance_error,
                     float(sv.reaction(sets["x0"])[0])))

    return rows, monitor


COLUMN_FIELDS = ("time", "end_shortening", "axial_force", "midspan_deflection", "internal",
                 "hourglass", "kinetic", "external_work", "viscous_dissipation",
                 "damping_dissipation", "filter_dissipation", "balance_error", "fixed_end_force")
