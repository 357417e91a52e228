"""Linear buckling load of the discrete SPH column model (check of the discretisation).

Dense finite-difference tangent of the internal force (5 DOFs per particle: 3 translations and
2 rotations about t1, t2), K0 at the reference state and K1 at the linear pre-buckling state of a
small end shortening; the buckling factor solves (K0 + lambda (K1 - K0)) phi = 0. Small models
only (the matrix is dense); issue 3/5 brings the exact sparse tangent.

    python examples/column_linear_buckling.py [--nx 50 --ny 5 --gradient-order 1]
"""

import argparse

import numpy as np
import scipy.linalg as sl

from sphshell import kernels
from sphshell.cases import STEEL
from sphshell.explicit import Mechanics, Workspace, internal_forces
from sphshell.geometry import rectangular_plate
from sphshell.model import model_from_geometry
from sphshell.verification import euler_critical_load_clamped, timoshenko_critical_load


def generalized_forces(mech, ws, q, x0, d0):
    m = mech.model
    th = q[:, 3, None] * m.frames[:, 0] + q[:, 4, None] * m.frames[:, 1]
    d = np.array([kernels.rodrigues(*th[i]) @ d0[i] for i in range(m.n)])
    internal_forces(mech, x0 + q[:, :3], d, ws=ws)
    m1 = np.sum(ws.tau * m.frames[:, 0], 1)
    m2 = np.sum(ws.tau * m.frames[:, 1], 1)
    return np.hstack([ws.f_cons, m1[:, None], m2[:, None]])


def tangent(mech, x0, d0, eps=1e-6):
    n = mech.model.n
    ws = Workspace.allocate(n)
    K = np.zeros((5 * n, 5 * n))
    for j in range(5 * n):
        q = np.zeros((n, 5))
        q.flat[j] = eps
        K[:, j] = -(generalized_forces(mech, ws, q, x0, d0)
                    - generalized_forces(mech, ws, -q, x0, d0)).ravel() / (2 * eps)
    return 0.5 * (K + K.T)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nx", type=int, default=50)
    ap.add_argument("--ny", type=int, default=5)
    ap.add_argument("--gradient-order", type=int, default=1)
    ap.add_argument("--hourglass", type=float, default=0.05)
    a = ap.parse_args()
    L, b, h = 200.0, 10.0, 5.0
    g = rectangular_plate(L, b, a.nx, a.ny)
    m = model_from_geometry(g, h, STEEL, gradient_order=a.gradient_order)
    mech = Mechanics(m, m.mass, m.rotary_inertia, a.hourglass, 0.0)
    n = m.n
    free = np.ones((n, 5), bool)
    free[g.sets["x0"]] = free[g.sets["x1"]] = False
    free = free.ravel()
    K0 = tangent(mech, m.positions, m.normals)
    u = np.zeros(5 * n)
    idx = np.arange(5 * n).reshape(n, 5)
    u[idx[g.sets["x1"], 0]] = -0.01
    u[free] = np.linalg.solve(K0[np.ix_(free, free)], -(K0[:, ~free] @ u[~free])[free])
    P_ref = abs((K0 @ u).reshape(n, 5)[g.sets["x1"], 0].sum())
    q = u.reshape(n, 5)
    th = q[:, 3, None] * m.frames[:, 0] + q[:, 4, None] * m.frames[:, 1]
    d1 = np.array([kernels.rodrigues(*th[i]) @ m.normals[i] for i in range(n)])
    Ks = tangent(mech, m.positions + q[:, :3], d1) - K0
    mu = sl.eigh(-Ks[np.ix_(free, free)], K0[np.ix_(free, free)], eigvals_only=True)
    lam = np.sort(1.0 / mu[mu > 1e-12])[:3]
    Pe = euler_critical_load_clamped(STEEL.E, b * h ** 3 / 12, L)
    Pt = timoshenko_critical_load(Pe, STEEL.shear_factor * STEEL.G * b * h)
    print(f"{a.nx} x {a.ny}, gradient order {a.gradient_order}: buckling loads "
          f"{', '.join(f'{p:.1f}' for p in lam * P_ref)} N; first / Euler {lam[0] * P_ref / Pe - 1:+.2%},"
          f" / Timoshenko {lam[0] * P_ref / Pt - 1:+.2%}")


if __name__ == "__main__":
    main()
