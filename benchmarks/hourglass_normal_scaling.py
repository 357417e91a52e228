"""What-if study: the linear answer of a static case if the hourglass penalty's component along
the normal were scaled by a factor beta (the part across the surface of the mismatch e_ab).

The compiled penalty is isotropic: Pi_hg = sum over ordered pairs of k_ab |e_ab|^2 / 2, with
e_ab = (x_b - x_a) - 1/2 (F_a + F_b)(X_b - X_a). This script asks what the penalty
k_ab (|e|^2 - (1 - beta)(e . N_ab)^2) / 2 would give, N_ab = (N_a + N_b) / 2. At the
reference state that changes only the tangent, by -(1 - beta) B^T diag(k (N N^T)) B, where B
is the linearised map from the degrees of freedom to e (built here pair by pair and checked
against the tangent's own hourglass part, K(c) - K(0), to round-off). The script solves
K u = f on the free degrees of freedom with the case's loads and prescribed motions (lambda = 1
of the case, linear) and prints one history-like quantity per beta.

It was a study before the solver had the bending-scaled penalty (``hourglass_normal =
"bending"``, N_ab replaced by the directors (d_a + d_b)/2); ``--beta bending`` now reproduces
that option's linear answer (tests/test_benchmark_smoke.py), and the study always starts from
the isotropic penalty, whatever the case file says. Measured (README, "Pinched hemisphere"): with quadratic gradients and beta =
0 the pinched hemisphere at 25 x 128 gives 1.0007 of CalculiX (isotropic penalty: 0.949), the
Scordelis-Lo roof at 21 x 25 0.9815 (0.948); with first-order gradients the rolled strip's end
moment goes from 1.054 to 1.005, but the roof gets more flexible (1.093 -> 1.208).

    python benchmarks/hourglass_normal_scaling.py CASE.toml --probe SET:COMPONENT [--scale S]
        [--reaction] [--beta 1 0.1 0.01 0]

--probe names a set and a component (ux uy uz r1 r2, or 0-4) whose mean over the set is
printed (times --scale); with --reaction the generalised reaction (K u) summed over the set is
printed instead (e.g. the end moment of a prescribed rotation: --probe tip:r2 --reaction).
Python loops: a few seconds for 1 000 particles, a few minutes for 3 000.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.explicit import Mechanics, hourglass_pair_stiffness
from sphshell.runner import _hourglass
from sphshell.static import StaticSettings, StaticSolver
from sphshell.tangent import tangent_and_forces

DOF = {"ux": 0, "uy": 1, "uz": 2, "r1": 3, "r2": 4}


def hourglass_mismatch_map(model, axes) -> sp.csr_matrix:
    """(3 npairs, 5 n): the linearised e_ab of every ordered pair (CSR order) at the reference
    state, in the generalised displacements (3 translations, 2 rotations about ``axes``)."""
    nb = model.neighbours
    ptr, idx, G = nb.ptr, nb.idx, model.grad_weights
    X, N, Binv = model.positions, model.normals, model.basis_ref_inverse
    turn = np.stack([np.cross(axes[:, 0], N), np.cross(axes[:, 1], N)], axis=1)  # dd per r_k
    rows, cols, vals = [], [], []
    for a in range(model.n):
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            dX = X[b] - X[a]
            c, r = Binv[a] @ dX, Binv[b] @ dX  # pair coordinates in the bases of a and of b
            w = {b: 1.0}
            w[a] = w.get(a, 0.0) - 1.0
            for part, coord in ((a, c), (b, r)):  # -1/2 (c1 da1 + c2 da2), grad of Eq. (4)
                for s in range(ptr[part], ptr[part + 1]):
                    g = -0.5 * float(coord[:2] @ G[s])
                    w[idx[s]] = w.get(idx[s], 0.0) + g
                    w[part] = w.get(part, 0.0) - g
            for i in range(3):
                for q, v in w.items():
                    if v != 0.0:
                        rows.append(3 * p + i), cols.append(5 * q + i), vals.append(v)
                for k in range(2):  # -1/2 (c3 dd_a + r3 dd_b)
                    rows += [3 * p + i, 3 * p + i]
                    cols += [5 * a + 3 + k, 5 * b + 3 + k]
                    vals += [-0.5 * c[2] * turn[a, k, i], -0.5 * r[2] * turn[b, k, i]]
    return sp.csr_matrix((vals, (rows, cols)), shape=(3 * len(idx), 5 * model.n))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("case", type=Path)
    ap.add_argument("--probe", required=True, help="SET:COMPONENT")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--reaction", action="store_true")
    ap.add_argument("--beta", nargs="+", default=["1", "0.1", "0.01", "0"],
                    help="factors, or 'bending': beta_ab = min(1, t_ab^2 / (12 r_ab^2))")
    a = ap.parse_args(argv)
    case = load_case(a.case)
    case.discretisation.hourglass_normal = "membrane"  # the study starts from the isotropic one
    built = build_case(case, a.case)
    model, c_hg = built.model, _hourglass(built.case)
    solver = StaticSolver(model, built.conditions, StaticSettings(hourglass=c_hg))
    K = solver.K.tocsr()
    B = hourglass_mismatch_map(model, solver._axes)
    k = np.repeat(c_hg * hourglass_pair_stiffness(model), 3)
    K0 = tangent_and_forces(Mechanics(model, model.mass, model.rotary_inertia, 0.0, 0.0),
                            model.positions, model.normals, solver._axes)[0]
    check = abs(K - K0 - B.T @ sp.diags(k) @ B).max() / max(abs(K - K0).max(), 1e-300)
    nb = model.neighbours
    first = np.repeat(np.arange(model.n), np.diff(nb.ptr))
    Nab = 0.5 * (model.normals[first] + model.normals[nb.idx])
    NN = sp.block_diag([np.outer(v, v) for v in Nab], format="csr")
    Kn = B.T @ (sp.diags(k) @ NN) @ B
    set_name, comp = a.probe.split(":")
    members, j = built.sets[set_name], DOF.get(comp, None)
    j = int(comp) if j is None else j
    free, held = solver.free, solver.constrained
    print(f"{a.case}: hourglass part of the tangent reproduced to {check:.1e}")
    tab = 0.5 * (model.thickness[first] + model.thickness[nb.idx])
    rr = ((model.positions[nb.idx] - model.positions[first]) ** 2).sum(axis=1)
    bending = np.minimum(1.0, tab * tab / (12.0 * rr))  # D / (C_m t r^2): bending over membrane
    for beta in a.beta:
        if beta == "bending":
            Kb = (K - B.T @ (sp.diags(k * np.repeat(1.0 - bending, 3)) @ NN) @ B).tocsr()
        else:
            Kb = (K - (1.0 - float(beta)) * Kn).tocsr()
        u = np.zeros(5 * model.n)
        u[held] = solver.u_hat[held]
        u[free] = spla.spsolve(Kb[free][:, free].tocsc(),
                               solver.f_hat[free] - Kb[free][:, held] @ u[held])
        q = (Kb @ u if a.reaction else u).reshape(-1, 5)[members, j]
        value = (q.sum() if a.reaction else q.mean()) * a.scale
        print(f"beta = {beta}: {a.probe} = {value:.6g}")


if __name__ == "__main__":
    main()
