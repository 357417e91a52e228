"""Explicit dynamics: central differences (explicit Newmark, Sec. 4), critical time step,
quasi-static controls (mass scaling, mass-proportional damping, dynamic relaxation) and the
energy balance.

Time step. The critical step of central differences is 2/omega_max. Two estimates are formed
and both are reported:

* wave speeds over the smallest particle spacing s (Belytschko et al., Nonlinear Finite
  Elements, Sec. 6.3): membrane  s / c_m, c_m = sqrt(E / (rho (1 - nu^2))); transverse shear
  s / c_s, c_s = sqrt(k G / rho); rotations  2 / omega_r with
  omega_r^2 = (12 k G / (rho t^2) + (2 c_m / s)^2) / s_I, s_I the rotary-inertia scale factor
  ("auto" makes omega_r <= 2 c_m / s, as is usual for explicit shells);
* the global estimate 2 / omega_max of the linearised discrete model (free body, lumped
  masses and rotary inertias), omega_max^2 the largest eigenvalue of M^-1/2 K M^-1/2 found by
  Lanczos iteration without a stored basis (:func:`lanczos_top_eigenpair`) with K v from
  central differences of the internal force.

``time_step = "global"`` (the default) uses the safety factor times the global estimate, as
Abaqus/Explicit does once its global estimator has settled (Abaqus Analysis User's Guide,
"Explicit dynamic analysis", stability limit); the wave-speed estimates are conservative for
the smoothed SPH stencils (1.6x below 2/omega_max for the paper's column). Because the
estimate belongs to the reference state, the run re-checks it: every ``RECHECK_STEPS`` steps
two power iterations from the last dominant mode give a lower bound on omega_max of the
current state, and the step is shortened if it no longer lies within the safety factor (a
safety net, not a proof: a new stiffest mode elsewhere is found only slowly; the energy
balance check of :meth:`ExplicitSolver.diagnose` is the backstop).
``time_step = "wave_speed"`` uses the smallest of all estimates times the safety factor.

Damping. Central differences with damping are stable for dt <= (2/omega)(sqrt(1 + xi^2) - xi)
(Belytschko et al., Sec. 6.3). The global estimate takes the smaller of this limit for two
modes (:func:`viscous_limit`): the stiffest one (omega_max) with its own damping rate, and the
most damped one (the largest eigenvalue c_max of the linearised artificial viscosity of Eq. 8,
all pairs, by the same eigensolver) at its Rayleigh frequency with half of c_max, since a
pair is damped only while it approaches; the mass-proportional damping is added to both. For
the paper's column the stiffest mode governs at mu = 1 and 2, the most damped one at mu = 4
(0.66 x 2/omega_max); on a free strip the limit is sharp to 10 % for mu = 1, 2, 4 (tested).
Pairing omega_max with the full c_max instead would bound every mode but is 2x too short.

Dynamic relaxation. A kinetic-damping restart sets v_{n+1/2} = 0, i.e. x_{n+1} = x_n. For a
mode of frequency omega the energy that central differences conserve is
1/2 m v_{n+1/2}^2 + 1/2 k u_n u_{n+1}; over a cycle the second term averages
1/4 k A^2 cos(theta), cos(theta) = 1 - (omega dt)^2 / 2, negative when omega dt > sqrt(2), and
a restart at a random phase multiplies that energy by 1/(1 + cos theta) on average, more than
1 exactly there: the restarts pump energy into the highest modes. With dynamic relaxation the
global limit is therefore divided by sqrt(2) (sqrt(2)/omega_max undamped).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from . import kernels
from .boundary import BoundaryArrays, compile_boundary
from .material import membrane_stiffness
from .model import Model, release_freed_memory
from .neighbours import PARALLEL_FROM

ENERGY_NAMES = ("internal", "hourglass", "kinetic", "external_work", "viscous_dissipation",
                "damping_dissipation", "filter_dissipation", "kinetic_damping_removed",
                "balance_error")


@dataclass
class ExplicitSettings:
    """Controls of an explicit run (all in the model's units)."""

    duration: float
    safety_factor: float = 0.8
    viscosity: float = 1.0  # mu of Eq. (8), paper: 1 <= mu <= 4
    hourglass: float = 0.05  # hourglass penalty coefficient (0 switches it off)
    normal_filter: float = 0.01  # alpha of Eq. (26)
    damping: float = 0.0  # mass-proportional damping coefficient (1/time)
    mass_scaling: float = 1.0  # density factor for mass and rotary inertia
    rotary_inertia_scaling: str | float = "auto"
    dynamic_relaxation: bool = False  # kinetic damping towards a static state
    output_interval: float | None = None  # time between history outputs
    field_interval: float | None = None  # time between field outputs
    threads: int | None = None
    time_step: str = "global"  # "global" (2/omega_max of the model) or "wave_speed"

    def __post_init__(self):
        if not self.duration > 0:
            raise ValueError("duration must be > 0")
        if not self.safety_factor > 0:
            raise ValueError("safety_factor must be > 0")
        if self.time_step not in ("global", "wave_speed"):
            raise ValueError(f"time_step must be 'global' or 'wave_speed', got {self.time_step!r}")


@dataclass
class State:
    """Configuration of the particles at time t (plain arrays)."""

    t: float
    x: np.ndarray  # (n, 3) positions
    v: np.ndarray  # (n, 3) velocities at t - dt/2
    R: np.ndarray  # (n, 3, 3) total rotation of each particle
    d: np.ndarray  # (n, 3) director (pseudo-normal) d = R N
    omega: np.ndarray  # (n, 3) angular velocities at t - dt/2

    @classmethod
    def reference(cls, model: Model) -> "State":
        n = model.n
        return cls(0.0, model.positions.copy(), np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)),
                   model.normals.copy(), np.zeros((n, 3)))

    def copy(self) -> "State":
        return State(self.t, self.x.copy(), self.v.copy(), self.R.copy(), self.d.copy(),
                     self.omega.copy())


@dataclass
class Workspace:
    """Force and scratch arrays of the compiled loop; after each step they describe the state.

    grad_d, strains and resultants are outputs only (the tangent and the outputs read them):
    the explicit solver's workspace has them empty (no rows, allocate(n, outputs=False)) and the
    compiled passes then skip them (176 bytes per particle less in the time loop);
    :meth:`ExplicitSolver.resultants` forms the resultants of the current state on demand and
    :func:`membrane_strains` the membrane strains from grad x.
    """

    grad_x: np.ndarray  # (n, 3, 2) grad x (pass 1, read by pass 2)
    grad_d: np.ndarray  # (n, 3, 2) grad d, or (0, 3, 2)
    P: np.ndarray  # (n, 3, 2) dPi/d(grad x) (passes 1-2, read by pass 3)
    Q: np.ndarray  # (n, 3, 2) dPi/d(grad d)
    S: np.ndarray  # (n, 3) dPi/dd (own part)
    resultants: np.ndarray  # (n, 8) N11 N22 N12 M11 M22 M12 T1 T2 (local frame), or (0, 8)
    strains: np.ndarray  # (n, 8) eps11 eps22 eps12 kap11 kap22 kap12 gam1 gam2 (local), or (0, 8)
    energy: np.ndarray  # (n,) strain energy per particle
    f_visc: np.ndarray  # (n, 3) viscous force
    e_hg: np.ndarray  # (n,) hourglass energy per particle
    f_cons: np.ndarray  # (n, 3) -dPi/dx (elastic + hourglass)
    tau: np.ndarray  # (n, 3) internal moments
    v_new: np.ndarray  # (n, 3) v_{n+1/2}; then the filtered directors (normal filter scratch)
    omega_new: np.ndarray  # (n, 3) omega_{n+1/2}
    work: np.ndarray  # (n,) normal-filter work per particle (these three: see allocate)
    reaction_force: np.ndarray  # (r, 3) support reactions, row reaction_rows[a] of particle a
    reaction_moment: np.ndarray  # (r, 3)
    reaction_rows: np.ndarray  # (n,) int32 row of each particle in the reactions, -1: none
    acc: np.ndarray  # energy accumulators

    @classmethod
    def allocate(cls, n: int, outputs: bool = True, supported=None) -> "Workspace":
        """Zeroed arrays for n particles; outputs=False leaves grad_d, strains and resultants
        empty. ``supported`` (n,) bool: the particles that can have reactions (constrained),
        which alone get rows of reaction_force and reaction_moment (the explicit solver: 48
        bytes per free particle less); None: one row per particle, row a for particle a.

        The step loop's scratch shares the arrays of forces that are dead while it is in use
        (56 bytes per particle less; the results are bit-identical): v_new is f_cons, which the
        velocity update reads, particle by particle, before it writes v_new there, and the
        next force pass overwrites (the filtered directors go there too, once v_new is copied
        to v); omega_new is S, the force pass's own dPi/dd, which in the step only the force
        pass reads (outside it, sphshell.tangent reads the S of a force evaluation);
        work is e_hg, the hourglass energies, which the step does not read and the next force
        pass forms again (the step ends with that pass, so f_cons, S and e_hg describe the
        state after every step). So the step's v_new and omega_new do not outlast it."""
        z = np.zeros
        m = n if outputs else 0
        if supported is None:
            rows = np.arange(n, dtype=np.int32)
        else:
            supported = np.asarray(supported, bool)
            rows = np.where(supported, np.cumsum(supported) - 1, -1).astype(np.int32)
        r = int(rows.max(initial=-1)) + 1
        S, e_hg, f_cons = z((n, 3)), z(n), z((n, 3))
        return cls(z((n, 3, 2)), z((m, 3, 2)), z((n, 3, 2)), z((n, 3, 2)), S, z((m, 8)),
                   z((m, 8)), z(n), z((n, 3)), e_hg, f_cons, z((n, 3)), f_cons, S, e_hg,
                   z((r, 3)), z((r, 3)), rows, z(6))

    def as_tuple(self):
        return (self.grad_x, self.grad_d, self.P, self.Q, self.S, self.resultants, self.strains,
                self.energy, self.f_visc, self.e_hg, self.f_cons, self.tau,
                self.v_new, self.omega_new, self.work,
                self.reaction_force, self.reaction_moment, self.reaction_rows, self.acc)

    def _per_particle(self, rows_values, particles):
        rows = self.reaction_rows if particles is None else \
            self.reaction_rows[np.asarray(particles)]
        out = np.zeros((len(rows), 3))
        has = rows >= 0
        out[has] = rows_values[rows[has]]
        return out

    def reaction_forces(self, particles=None) -> np.ndarray:
        """(k, 3) support reaction forces on the particles (all n by default; 0 where free)."""
        return self._per_particle(self.reaction_force, particles)

    def reaction_moments(self, particles=None) -> np.ndarray:
        """(k, 3) support reaction moments on the particles (all n by default; 0 where free)."""
        return self._per_particle(self.reaction_moment, particles)


def membrane_strains(grad_x: np.ndarray, model: Model) -> np.ndarray:
    """(n, 3) local membrane strains eps11 eps22 eps12 from grad x, for workspaces without
    strains: Eq. (17) E_ab = 1/2 (a_a . a_b - A_a . A_b), then Eq. (18) K^T E K.

    Written component by component (2 x 2 tensors; the divergence check calls it at every
    output): the three-operand einsum took 0.6 ms for 1 807 particles, 8 % of the 13 x 139
    arch's explicit run."""
    a1, a2 = grad_x[:, :, 0], grad_x[:, :, 1]
    m = model.metric_ref
    e11 = 0.5 * (np.einsum("nk,nk->n", a1, a1) - m[:, 0])  # Eq. (17)
    e22 = 0.5 * (np.einsum("nk,nk->n", a2, a2) - m[:, 1])
    e12 = 0.5 * (np.einsum("nk,nk->n", a1, a2) - m[:, 2])
    K = model.to_local
    k11, k12, k21, k22 = K[:, 0, 0], K[:, 0, 1], K[:, 1, 0], K[:, 1, 1]
    out = np.empty((len(grad_x), 3))  # Eq. (18): (K^T E K)_ij = K_ai E_ab K_bj
    out[:, 0] = k11 * k11 * e11 + 2.0 * k11 * k21 * e12 + k21 * k21 * e22
    out[:, 1] = k12 * k12 * e11 + 2.0 * k12 * k22 * e12 + k22 * k22 * e22
    out[:, 2] = k11 * k12 * e11 + (k11 * k22 + k21 * k12) * e12 + k21 * k22 * e22
    return out


RECHECK_STEPS = 5000  # steps between re-checks of the global time-step estimate


def default_threads(n: int) -> int:
    """All cores from neighbours.PARALLEL_FROM particles on, one thread below (measured
    crossover)."""
    return numba.config.NUMBA_NUM_THREADS if n >= PARALLEL_FROM else 1


def hourglass_pair_stiffness(model: Model) -> np.ndarray:
    """(npairs,) k_ab = C_m A_a A_b W_ab / r_ab^2: the membrane rigidity spread over the kernel.

    The time loop forms it pair by pair (in the hourglass pass, :func:`sphshell.kernels.
    hourglass_and_viscosity`); this array, the same numbers, is computed on demand for the
    tangent.
    """
    nb = model.neighbours
    X, A, W = model.positions, model.areas, model.pair_kernel
    cm_per_t = membrane_stiffness(model.material.E, model.material.nu, 1.0)
    out = np.empty(len(nb.idx))
    for pairs, a, b in nb.blocks():  # block by block: temporaries of a block's size
        t = 0.5 * (model.thickness[a] + model.thickness[b])
        dX = X[b] - X[a]
        rr = dX[:, 0] * dX[:, 0] + dX[:, 1] * dX[:, 1] + dX[:, 2] * dX[:, 2]
        out[pairs] = cm_per_t * t * A[a] * A[b] * W[pairs] / rr  # as the time loop forms it
    return out


HOURGLASS_NORMAL_CODE = {"membrane": 0, "bending": 1, "director": 2}


@dataclass
class Mechanics:
    """Everything the compiled force function needs: model arrays and settings.

    No per-pair array beyond the model's: the kernel slopes and the hourglass pair
    stiffnesses are formed in the compiled loops from the reference positions.
    """

    model: Model
    mass: np.ndarray
    inertia: np.ndarray
    hourglass: float
    viscosity: float
    density: float = field(init=False)  # mass density including mass scaling
    sound_speed: float = field(init=False)  # membrane wave speed c of Eq. (8)

    def __post_init__(self):
        m = self.model
        mat = m.material
        self.density = float(np.mean(self.mass / (m.thickness * m.areas)))
        self.sound_speed = math.sqrt(mat.E / (self.density * (1.0 - mat.nu ** 2)))

    @property
    def hourglass_mode(self) -> float:
        """The penalty's normal part (Model.hourglass_normal) as the compiled loops take it:
        0 membrane, 1 bending, 2 director."""
        return float(HOURGLASS_NORMAL_CODE[self.model.hourglass_normal])

    @property
    def khg(self) -> np.ndarray:
        """(npairs,) hourglass pair stiffness (computed on demand, not stored)."""
        return hourglass_pair_stiffness(self.model)

    def force_args(self):
        """The arguments of :func:`sphshell.kernels.internal_forces` after X (up to the
        workspace arrays)."""
        m = self.model
        nb = m.neighbours
        mat = m.material
        return (nb.ptr, nb.idx, nb.rev, nb.chunks, m.grad_weights, m.grad_weight_sums, m.to_local,
                m.metric_ref, m.curvature_ref, m.shear_ref, m.basis_ref_inverse, m.pair_kernel,
                m.h, m.areas, m.thickness, mat.E, mat.nu, mat.shear_factor, self.density,
                self.hourglass, self.hourglass_mode, self.viscosity, self.sound_speed)


def internal_forces(mech: Mechanics, x, d, v=None, ws: Workspace | None = None,
                    threads: int | None = None) -> Workspace:
    """Internal forces and moments of a configuration (x, d); callable on its own.

    Returns the workspace: f_cons = -dPi/dx (elastic + hourglass), f_visc (viscous, needs v),
    tau (moments), energy (strain energy per particle), e_hg, resultants, strains.
    threads: numba threads (default :func:`default_threads`: one for small models, so that a
    small run compiles and runs the serial kernels only); the previous setting is restored.
    """
    n = mech.model.n
    ws = ws or Workspace.allocate(n)
    v = np.zeros((n, 3)) if v is None else v
    saved = numba.get_num_threads()
    numba.set_num_threads(int(threads or default_threads(n)))
    try:
        kernels.internal_forces(*force_call_arguments(mech, x, v, d, ws))
    finally:
        numba.set_num_threads(saved)
    return ws


def force_call_arguments(mech: Mechanics, x, v, d, ws: Workspace) -> tuple:
    """The arguments of :func:`sphshell.kernels.internal_forces` for the configuration
    (x, v, d) and the workspace that receives the forces (also what sphshell.jit compiles)."""
    m = mech.model
    return (np.ascontiguousarray(x, float), np.ascontiguousarray(v, float),
            np.ascontiguousarray(d, float), m.positions, m.normals, *mech.force_args(),
            ws.grad_x, ws.grad_d, ws.P, ws.Q, ws.S, ws.resultants, ws.strains, ws.energy,
            ws.f_visc, ws.e_hg, ws.f_cons, ws.tau)


def resultants_of(model: Model, x, d) -> np.ndarray:
    """(n, 8) stress resultants N11 N22 N12 M11 M22 M12 T1 T2 (local frames) of the
    configuration (x, d): pass 1 of the internal forces with no force outputs, on numba's
    current thread count."""
    m = model
    mat, nb = m.material, m.neighbours
    res = np.empty((m.n, 8))
    none2, none1 = np.empty((0, 3, 2)), np.empty((0, 3))
    kernels.strains_and_resultants(
        x, d, nb.ptr, nb.idx, m.grad_weights, m.to_local, m.metric_ref, m.curvature_ref,
        m.shear_ref, m.areas, m.thickness, mat.E, mat.nu, mat.shear_factor, none2, none2, none2,
        none2, none1, res, np.empty((0, 8)), np.empty(0))
    return res


def step_arguments(mech: Mechanics, boundary, state: State, ws: Workspace,
                   settings: ExplicitSettings, dt: float, nsteps: int) -> tuple:
    """The arguments of the step loop (:func:`sphshell.kernels.advance_entry`: those of
    :func:`sphshell.kernels._advance_py` after its force pass): ``nsteps`` steps of ``dt``
    from the state, with the boundary conditions (:func:`sphshell.boundary.compile_boundary`)
    and the workspace that receives the forces (also what sphshell.jit compiles)."""
    s, m, st = settings, mech.model, state
    nb, mat = m.neighbours, m.material
    return (
        int(nsteps), float(dt), st.t, m.positions, m.normals, nb.ptr, nb.idx, nb.rev,
        nb.chunks, m.grad_weights, m.grad_weight_sums, m.to_local, m.metric_ref,
        m.curvature_ref, m.shear_ref, m.basis_ref_inverse, m.pair_kernel, m.h, m.areas,
        m.thickness, mech.mass, mech.inertia, mat.E, mat.nu, mat.shear_factor, mech.density,
        mech.hourglass, mech.hourglass_mode, mech.viscosity, mech.sound_speed,
        float(s.normal_filter), float(s.damping), bool(s.dynamic_relaxation), st.x, st.v, st.R,
        st.d, st.omega, *boundary.as_tuple(), *ws.as_tuple())


def solver_threads(settings: ExplicitSettings, n: int) -> int:
    """The numba threads an explicit run of n particles uses: the setting, else the default."""
    return settings.threads or default_threads(n)


@dataclass
class TimeStep:
    """The critical time step estimates (2/omega_max of each) and the step used."""

    membrane: float
    shear: float
    rotation: float
    global_estimate: float  # damped limit of omega_max of the linearised model, over sqrt(2)
    #                         under dynamic relaxation (inf if not computed)
    rotary_inertia_scale: float
    safety_factor: float
    dt: float
    estimate: str = "global"  # which estimate sets dt: "global" or "wave_speed"
    damping_ratio: float = 0.0  # xi = c_max / (2 omega_max) of the global estimate

    @property
    def wave_speed(self) -> float:
        return min(self.membrane, self.shear, self.rotation)

    @property
    def governing(self) -> str:
        if self.estimate == "global" and math.isfinite(self.global_estimate):
            return "global"
        lims = {"membrane": self.membrane, "shear": self.shear, "rotation": self.rotation,
                "global": self.global_estimate}
        return min(lims, key=lims.get)


def rotary_inertia_scale(model: Model, setting, mass_scaling: float = 1.0) -> float:
    """Scale factor on the rotary inertia so that rotations do not govern the time step."""
    if setting != "auto":
        return float(setting)
    mat = model.material
    s = float(np.min(model.min_pair_distance))
    t = float(np.min(model.thickness))
    rho = mat.rho * mass_scaling
    c_m = math.sqrt(mat.E / (rho * (1 - mat.nu ** 2)))
    om_r2 = 12 * mat.shear_factor * mat.G / (rho * t * t) + (2 * c_m / s) ** 2
    return max(1.0, om_r2 / (2 * c_m / s) ** 2)


LANCZOS_UP_TO = 100_000  # generalised coordinates; larger models: power iteration
LANCZOS_MAX_ITERATIONS = 300  # three-term Lanczos steps before giving up (EigenNoConvergence)
POWER_ITERATIONS = 40
POWER_MARGIN = 1.03  # on the eigenvalue (1.5 % on omega): the Rayleigh quotient is a lower bound


class EigenNoConvergence(RuntimeError):
    """The Lanczos iteration of :func:`lanczos_top_eigenpair` did not converge."""


def _top_eigenpair(matvec, dim: int, seed: int, tol: float):
    """Largest eigenvalue and unit eigenvector of a symmetric operator: Lanczos without a
    stored basis (:func:`lanczos_top_eigenpair`, a few vectors of memory) up to LANCZOS_UP_TO
    unknowns; above, POWER_ITERATIONS power iterations (fewer operator products) whose Rayleigh
    quotient, a lower bound, is raised by POWER_MARGIN."""
    def start():
        return np.random.default_rng(seed).standard_normal(dim)
    if dim <= LANCZOS_UP_TO:
        return lanczos_top_eigenpair(matvec, start, tol)
    lam, z = power_iterations(matvec, start(), POWER_ITERATIONS)
    return POWER_MARGIN * lam, z


def _top_ritz_pair(alpha, beta):
    """(largest eigenvalue, its unit eigenvector) of the tridiagonal matrix with diagonal
    alpha and off-diagonal beta (LAPACK stemr through scipy.linalg.eigh_tridiagonal)."""
    from scipy.linalg import eigh_tridiagonal

    k = len(alpha)
    if k == 1:
        return float(alpha[0]), np.ones(1)
    theta, s = eigh_tridiagonal(np.asarray(alpha), np.asarray(beta), select="i",
                                select_range=(k - 1, k - 1))
    return float(theta[0]), s[:, 0]


def lanczos_top_eigenpair(matvec, start, tol: float,
                          max_iterations: int = LANCZOS_MAX_ITERATIONS):
    """Largest eigenvalue theta and unit eigenvector of a symmetric operator by the Lanczos
    three-term recurrence from z = start(), without a stored basis and without
    reorthogonalisation (start is called once per pass, so that z is not held between them).

    Pass 1 runs beta_{j+1} q_{j+1} = A q_j - alpha_j q_j - beta_j q_{j-1} (Lanczos, J. Res.
    Nat. Bur. Standards 45, 1950; Parlett, The Symmetric Eigenvalue Problem, Ch. 13), keeping
    q_{j-1} and q_j only, and stops when the largest Ritz value theta of the tridiagonal T_j
    has the residual estimate beta_{j+1} |s_j| <= tol |theta| (s the unit eigenvector of T_j:
    ARPACK's test, which eigsh applied here before). Why this is sound without
    reorthogonalisation: in floating point the basis loses orthogonality, but Paige's analysis
    (Paige, PhD thesis, London 1971; J. Inst. Maths Applics 18, 1976; Linear Algebra Appl. 34,
    1980; Parlett Ch. 13) shows that it is lost only along Ritz vectors that have converged,
    that the extreme Ritz values still converge to the extreme eigenvalues (a converged one can
    reappear as a "ghost" copy, which does not move the largest Ritz value), that every Ritz
    value lies in the spectrum's interval up to a roundoff term of order eps ||A||, and that a
    small beta_{j+1} |s_j| still puts theta that close to an eigenvalue of A. So theta is, as
    eigsh's was, at most the largest eigenvalue (up to roundoff) and converged to the same
    tolerance; the time step keeps its safety factor and re-checks on top.

    Pass 2 reruns the recurrence from start() with the stored alpha and beta and accumulates the
    Ritz vector Q_j s (the second pass of Cullum and Willoughby, Lanczos Algorithms for Large
    Symmetric Eigenvalue Computations, Vol. 1, 1985; Parlett Ch. 13), normalised since the
    lost orthogonality can leave ||Q_j s|| slightly off 1. Memory: two basis vectors, the
    operator's result and the Ritz vector, against eigsh's 24 basis vectors and three work
    vectors; the price is the operator products of pass 1 done twice (the Euler column: 53
    iterations, 106 stiffness products against eigsh's 62).

    Raises EigenNoConvergence after ``max_iterations`` steps of pass 1.
    """
    alpha, beta = [], []
    q = np.array(start(), dtype=float)
    q /= np.linalg.norm(q)
    dim = q.size
    q_prev = np.zeros(dim)
    b = 0.0
    theta, s = 0.0, np.ones(1)
    for j in range(min(max_iterations, dim)):
        w = matvec(q)
        a = float(q @ w)
        w -= a * q
        w -= b * q_prev
        alpha.append(a)
        b = float(np.linalg.norm(w))
        theta, s = _top_ritz_pair(alpha, beta)
        if b * abs(s[-1]) <= tol * abs(theta) or b == 0.0 or j == dim - 1:
            break
        beta.append(b)
        q_prev, q = q, w
        q /= b
    else:
        raise EigenNoConvergence(f"Lanczos: no convergence in {max_iterations} iterations")
    # pass 2: q_1 ... q_k again from the same start and coefficients, accumulating Q_k s
    q = np.array(start(), dtype=float)
    q /= np.linalg.norm(q)
    vec = s[0] * q
    q_prev = np.zeros(dim)
    for j in range(len(alpha) - 1):
        w = matvec(q)
        w -= alpha[j] * q
        if j > 0:
            w -= beta[j - 1] * q_prev
        q_prev, q = q, w
        q /= beta[j]
        vec += s[j + 1] * q
    vec /= np.linalg.norm(vec)
    return theta, vec


def power_iterations(matvec, z, iterations: int):
    """(Rayleigh quotient of the last iterate, a lower bound on the largest eigenvalue, and the
    unit next iterate) of a few power iterations of a symmetric operator from z. The iterates
    overwrite z (float64), which is returned: no second vector is held while matvec runs."""
    lam = 0.0
    for _ in range(iterations):
        z /= np.linalg.norm(z)
        Kz = matvec(z)
        lam = float(z @ Kz)
        z[:] = Kz
        del Kz
    z /= np.linalg.norm(z)
    return lam, z


def stiffness_product(mech: Mechanics, x, d, R, z, ws: Workspace, threads=None):
    """M^-1/2 K M^-1/2 z at the state (x, d) for z (5n,): K z by central differences of the
    generalised internal force along the translations z[:, :3] and rotations z[:, 3:] about
    the axes :func:`sphshell.tangent.rotation_axes` (model, d, R) (R: the rotations (n, 3, 3),
    or None). Compiled perturbation and accumulation, which form the axes particle by particle
    (:func:`sphshell.kernels.perturbed_configuration`): besides the result, two (n, 3)
    configurations and the M^-1/2 factors are all it allocates (it runs while the solver's
    arrays are allocated, so its temporaries add to a run's peak memory)."""
    m = mech.model
    R = np.empty((0, 3, 3)) if R is None else np.ascontiguousarray(R, dtype=float)
    t1 = m.tangent1  # rotation_axes's reference tangent (model.frames[:, 0])
    zq = np.ascontiguousarray(z, dtype=float).reshape(-1, 5)
    w = 1.0 / np.sqrt(mech.mass)  # M^-1/2 (translations, then rotations), held only here
    qt = float(np.max(np.abs(zq[:, :3]).max(axis=1) * w))  # largest translation, rotation
    w = 1.0 / np.sqrt(mech.inertia)
    qr = float(np.max(np.abs(zq[:, 3:]).max(axis=1) * w))
    del w
    eps = min(1e-6 * float(np.max(m.spacing)) / max(qt, 1e-300), 1e-6 / max(qr, 1e-300))
    out = np.zeros((m.n, 5))
    xp, dp = np.empty((m.n, 3)), np.empty((m.n, 3))
    for sgn in (1.0, -1.0):
        kernels.perturbed_configuration(x, d, R, t1, zq, mech.mass, mech.inertia, sgn * eps,
                                        xp, dp)
        internal_forces(mech, xp, dp, ws=ws, threads=threads)
        kernels.add_generalized_forces(ws.f_cons, ws.tau, d, R, t1, -sgn, out)  # -dPi/dq
    del xp, dp
    out[:, :3] *= (1.0 / np.sqrt(mech.mass) / (2.0 * eps))[:, None]
    out[:, 3:] *= (1.0 / np.sqrt(mech.inertia) / (2.0 * eps))[:, None]
    return out.ravel()


def max_frequency(mech: Mechanics, x=None, d=None, *, threads: int | None = None,
                  tol: float = 1e-4, return_mode: bool = False, ws: Workspace | None = None):
    """omega_max of the linearised free model at (x, d) (default: the reference state): the
    square root of the largest eigenvalue of M^-1/2 K M^-1/2 (:func:`_top_eigenpair`), K v by
    central differences of the internal force. With return_mode, also the unit eigenvector
    (5n,) in mass-scaled generalised coordinates (a start vector for later checks)."""
    m = mech.model
    x = m.positions if x is None else x
    d = m.normals if d is None else d
    ws = ws or Workspace.allocate(m.n, outputs=False)
    # no (n, 2, 3) axes held: the products form them (48 B per particle of the set-up's peak)
    lam, vec = _top_eigenpair(lambda z: stiffness_product(mech, x, d, None, z, ws, threads),
                              5 * m.n, 0, tol)
    omega = math.sqrt(max(lam, 0.0))
    return (omega, vec) if return_mode else omega


def _viscous_product(mech: Mechanics, z3, ws: Workspace, threads=None):
    """M^-1/2 C M^-1/2 z for z (3n,), C the linearised artificial viscosity (Eq. 8, linear
    term) of all pairs at the reference state: for a small velocity field v every pair
    approaches under exactly one of v and -v, so C v = -(f_visc(s v) - f_visc(-s v)) / s."""
    m = mech.model
    w = (1.0 / np.sqrt(mech.mass))[:, None]
    v = np.asarray(z3, float).reshape(-1, 3) * w
    s = 1e-6 * mech.sound_speed / max(float(np.max(np.abs(v))), 1e-300)
    v *= s
    internal_forces(mech, m.positions, m.normals, v, ws=ws, threads=threads)
    out = ws.f_visc.copy()
    v *= -1.0
    internal_forces(mech, m.positions, m.normals, v, ws=ws, threads=threads)
    out -= ws.f_visc
    out *= w / -s
    return out.ravel()


def most_damped_mode(mech: Mechanics, *, threads: int | None = None,
                     ws: Workspace | None = None) -> tuple[float, float]:
    """(c_max, omega_c): the largest eigenvalue of M^-1/2 C M^-1/2 (C the linearised artificial
    viscosity, :func:`_viscous_product`) and the Rayleigh frequency of its mode,
    sqrt(z.K z / z.z) with the mode's translations z (:func:`stiffness_product`)."""
    m = mech.model
    ws = ws or Workspace.allocate(m.n, outputs=False)
    lam, vec = _top_eigenpair(lambda z: _viscous_product(mech, z, ws, threads), 3 * m.n, 1,
                              1e-3)
    c_max = max(lam, 0.0)
    zc = np.zeros((m.n, 5))
    zc[:, :3] = vec.reshape(-1, 3)
    del vec  # the set-up's temporaries add to a run's peak memory: one vector at a time
    zc = zc.ravel()
    zc /= np.linalg.norm(zc)
    om_c = math.sqrt(max(float(zc @ stiffness_product(mech, m.positions, m.normals, None, zc,
                                                      ws, threads)), 1e-300))
    return c_max, om_c


def viscous_limit(mech: Mechanics, omega_max: float, mode, damping: float = 0.0, *,
                  threads: int | None = None, ws: Workspace | None = None, damped=None
                  ) -> tuple[float, float]:
    """(stable step, damping ratio of the governing mode) of central differences with the
    artificial viscosity and mass-proportional damping (module doc), from two modes: the
    stiffest one (omega_max, ``mode`` (5n,) from :func:`max_frequency`) with its own damping
    rate, and the most damped one (``damped`` = (c_max, omega_c) of
    :func:`most_damped_mode`, computed if not given) at its Rayleigh frequency, whose
    viscosity acts on half of its pairs at a time (a pair is damped only while it
    approaches)."""
    m = mech.model
    if mech.viscosity <= 0.0 or m.n < 2:
        return damped_limit(omega_max, damping), damping / (2.0 * omega_max)
    ws = ws or Workspace.allocate(m.n, outputs=False)
    zk = np.asarray(mode, float).reshape(-1, 5)[:, :3].ravel()
    c_k = float(zk @ _viscous_product(mech, zk, ws, threads)) / float(np.sum(mode ** 2))
    del zk
    c_max, om_c = damped if damped is not None else most_damped_mode(mech, threads=threads,
                                                                        ws=ws)
    lim_k = damped_limit(omega_max, c_k + damping)
    lim_c = damped_limit(om_c, 0.5 * c_max + damping)
    if lim_k <= lim_c:
        return lim_k, (c_k + damping) / (2.0 * omega_max)
    return lim_c, (0.5 * c_max + damping) / (2.0 * om_c)


def damped_limit(omega: float, c: float) -> float:
    """Stable step of central differences for a mode of frequency omega with damping rate c
    (c = 2 xi omega): (2/omega)(sqrt(1 + xi^2) - xi) (Belytschko et al., Nonlinear Finite
    Elements, Sec. 6.3); it falls with both omega and c."""
    xi = c / (2.0 * omega)
    return 2.0 / omega * (math.sqrt(1.0 + xi * xi) - xi)


def current_max_frequency(mech: Mechanics, x, d, R, z, iterations: int = 3,
                          threads: int | None = None, ws: Workspace | None = None):
    """(omega, z'): a lower bound on omega_max of the current state by a few power iterations
    from the mode z of an earlier state (the Rayleigh quotient of the last iterate). ws, if
    given, is overwritten (scratch)."""
    ws = ws or Workspace.allocate(mech.model.n, outputs=False)
    lam, z = power_iterations(lambda y: stiffness_product(mech, x, d, R, y, ws, threads), z,
                              iterations)
    return math.sqrt(max(lam, 0.0)), z


def wave_speed_limits(model: Model, settings: ExplicitSettings):
    """(membrane, shear, rotation) limits of the step and the rotary-inertia scale (module doc)."""
    mat = model.material
    rho = mat.rho * settings.mass_scaling
    s = float(np.min(model.min_pair_distance))
    t = float(np.min(model.thickness))
    c_m = math.sqrt(mat.E / (rho * (1 - mat.nu ** 2)))
    c_s = math.sqrt(mat.shear_factor * mat.G / rho)
    s_I = rotary_inertia_scale(model, settings.rotary_inertia_scaling, settings.mass_scaling)
    om_r = math.sqrt((12 * mat.shear_factor * mat.G / (rho * t * t) + (2 * c_m / s) ** 2) / s_I)
    return s / c_m, s / c_s, 2.0 / om_r, s_I


def global_limit(mech: Mechanics, settings: ExplicitSettings, ws: Workspace | None = None):
    """(limit, xi, omega_max, mode) of the global estimate (module doc) before the safety
    factor and the dynamic-relaxation factor; None when the eigensolver finds no positive
    omega_max or does not converge (then the wave-speed estimates govern)."""
    try:
        # the most damped mode first, while the stiffest one is not yet held (peak memory)
        damped = (most_damped_mode(mech, threads=settings.threads, ws=ws)
                  if mech.viscosity > 0.0 and mech.model.n >= 2 else None)
        omega, mode = max_frequency(mech, threads=settings.threads, return_mode=True, ws=ws)
        if not omega > 0.0:
            return None
        limit, xi = viscous_limit(mech, omega, mode, settings.damping, threads=settings.threads,
                                  ws=ws, damped=damped)
    except EigenNoConvergence:
        return None
    return limit, xi, omega, mode


def critical_time_step(model: Model, settings: ExplicitSettings, mech: Mechanics | None = None,
                       global_estimate: bool = True, limit: tuple | None = None) -> TimeStep:
    """The step of a run: the safety factor times the global estimate (default) or times the
    smallest estimate (``time_step = "wave_speed"``, or without ``mech``). The global estimate
    is the damped limit of :func:`viscous_limit` (given as ``limit`` = (step, xi), or computed),
    over sqrt(2) under dynamic relaxation (module doc)."""
    dt_m, dt_s, dt_r, s_I = wave_speed_limits(model, settings)
    dt_g, xi = math.inf, 0.0
    if limit is None and global_estimate and mech is not None:
        found = global_limit(mech, settings)
        limit = None if found is None else found[:2]
    if limit is not None:
        dt_g, xi = limit
    g = dt_g / math.sqrt(2.0) if settings.dynamic_relaxation else dt_g
    if settings.time_step == "global" and math.isfinite(g):
        estimate, limit = "global", g
    else:
        estimate, limit = "wave_speed", min(dt_m, dt_s, dt_r, g)
    return TimeStep(dt_m, dt_s, dt_r, g, s_I, settings.safety_factor,
                    settings.safety_factor * limit, estimate, xi)


@dataclass
class Energies:
    """Energies at one instant (see ENERGY_NAMES)."""

    internal: float
    hourglass: float
    kinetic: float
    external_work: float
    viscous_dissipation: float
    damping_dissipation: float
    filter_dissipation: float
    kinetic_damping_removed: float

    @property
    def balance_error(self) -> float:
        """Stored + kinetic + dissipated energy minus the work done on the structure."""
        return (self.internal + self.hourglass + self.kinetic + self.viscous_dissipation
                + self.damping_dissipation + self.filter_dissipation
                + self.kinetic_damping_removed - self.external_work)

    @property
    def relative_balance_error(self) -> float:
        scale = max(abs(self.external_work), self.internal + self.hourglass + self.kinetic,
                    1e-300)
        return abs(self.balance_error) / scale

    def as_dict(self) -> dict:
        out = {k: getattr(self, k) for k in ENERGY_NAMES[:-1]}
        out["balance_error"] = self.balance_error
        return out


def energies_of(ws: Workspace) -> Energies:
    acc = ws.acc
    return Energies(float(np.sum(ws.energy)), float(np.sum(ws.e_hg)), float(acc[5]),
                    float(acc[0]), float(acc[1]), float(acc[2]), float(acc[3]), float(acc[4]))


class DivergenceError(RuntimeError):
    """The run has diverged: where, what, and what to do about it."""

    def __init__(self, step, time_, particle, quantity, cause, remedy):
        self.step, self.time, self.particle = step, time_, particle
        self.quantity, self.cause, self.remedy = quantity, cause, remedy
        super().__init__(f"diverged at step {step} (t = {time_:.6g}), particle {particle}: "
                         f"{quantity}; likely cause: {cause}; remedy: {remedy}")


def _likely_cause(s: ExplicitSettings):
    if s.safety_factor > 1.0:
        return (f"time step too large: safety {s.safety_factor:g} > 1",
                "set solver.safety_factor <= 0.8")
    if s.hourglass == 0.0:
        return ("unresisted zero-energy (hourglass) modes", "set solver.hourglass > 0 (e.g. 0.05)")
    return ("instability of the explicit scheme or a load beyond what the model can carry",
            "reduce solver.safety_factor, increase damping or refine the particles")


class ExplicitSolver:
    """Central-difference integration of a model under boundary conditions.

    ``step(nsteps)`` advances inside one compiled call; ``run`` drives a whole analysis and
    calls ``monitor(solver)`` at every output interval.
    """

    def __init__(self, model: Model, conditions, settings: ExplicitSettings,
                 global_estimate: bool = True):
        self.model = model
        self.settings = settings
        self.boundary: BoundaryArrays = compile_boundary(model, conditions)
        s_I = rotary_inertia_scale(model, settings.rotary_inertia_scaling, settings.mass_scaling)
        self.mech = Mechanics(model, model.mass * settings.mass_scaling,
                              model.rotary_inertia * settings.mass_scaling * s_I,
                              settings.hourglass, settings.viscosity)
        self.threads = solver_threads(settings, model.n)
        self._mode = None  # dominant mode of M^-1/2 K M^-1/2, the start of the re-checks
        # the workspace, also the estimates' scratch, keeps reactions of constrained particles
        b = self.boundary
        supported = np.any(b.trans_mode != 0, axis=1) | (b.rot_mode != 0)
        self.ws = Workspace.allocate(model.n, outputs=False, supported=supported)
        limit = None
        self._limit_ratio = 1.0  # global limit / (2 / omega_max): the damping's share
        found = global_limit(self.mech, settings, self.ws) if global_estimate else None
        if found is not None:
            limit_dt, xi, omega, mode = found
            self._mode = mode.astype(np.float32)  # (see check_time_step)
            del found, mode
            limit = (limit_dt, xi)
            self._limit_ratio = min(limit_dt * omega / 2.0, 1.0)
        self.time_step = critical_time_step(model, settings, self.mech, global_estimate,
                                            limit=limit)
        self.dt = self.time_step.dt
        self.nsteps = int(math.ceil(settings.duration / self.dt - 1e-9))
        self.step_changes: list[dict] = []  # steps shortened by the re-checks
        self.state = State.reference(model)
        self.step_count = 0
        self._step_loop = None  # (threads, loop, forces) of kernels.advance_entry
        internal_forces(self.mech, self.state.x, self.state.d, self.state.v, self.ws,
                        threads=self.threads)
        release_freed_memory()

    def step(self, nsteps: int):
        numba.set_num_threads(self.threads)
        args = self.step_arguments(nsteps)
        loop = self._step_loop
        if loop is None or loop[0] != self.threads:  # the compiled loop of this thread count
            loop = self._step_loop = (self.threads, *kernels.advance_entry(args, self.threads))
        try:
            t = loop[1](loop[2], *args)
        except TypeError:  # an array of another type than the loop's (replaced by a caller)
            loop = self._step_loop = (self.threads, *kernels.advance_entry(args, self.threads))
            t = loop[1](loop[2], *args)
        self.state.t = t
        self.step_count += int(nsteps)

    def step_arguments(self, nsteps: int) -> tuple:
        """The arguments of the step loop for ``nsteps`` steps (:func:`step_arguments`)."""
        return step_arguments(self.mech, self.boundary, self.state, self.ws, self.settings,
                              self.dt, nsteps)

    @property
    def energies(self) -> Energies:
        return energies_of(self.ws)

    def reaction(self, particles) -> np.ndarray:
        """Sum of the support reaction forces on a particle set."""
        return self.ws.reaction_forces(particles).sum(axis=0)

    def resultants(self) -> np.ndarray:
        """(n, 8) stress resultants N11 N22 N12 M11 M22 M12 T1 T2 (local frames) of the current
        state, formed on demand (the time loop does not keep them) by pass 1 of the internal
        forces with no force outputs (the workspace is left as it is)."""
        numba.set_num_threads(self.threads)
        return resultants_of(self.model, self.state.x, self.state.d)

    def refresh_forces(self):
        """Recompute the forces of the current state (after a restore)."""
        internal_forces(self.mech, self.state.x, self.state.d, self.state.v, self.ws,
                        threads=self.threads)

    def snapshot(self) -> dict:
        """A copy of everything the time loop carries from one step to the next."""
        st = self.state
        return {"t": st.t, "x": st.x.copy(), "v": st.v.copy(), "R": st.R.copy(),
                "d": st.d.copy(), "omega": st.omega.copy(), "acc": self.ws.acc.copy(),
                "step_count": self.step_count, "dt": self.dt}

    def set_time_step(self, dt: float):
        """Continue with step dt; the step count to the end of the analysis follows."""
        self.dt = float(dt)
        remaining = max(self.settings.duration - self.state.t, 0.0)
        self.nsteps = self.step_count + int(math.ceil(remaining / self.dt - 1e-9))

    def check_time_step(self, iterations: int = 2) -> bool:
        """Re-check the global estimate at the current state (module doc); shortens the step
        if it exceeds the safety factor times 2/omega_max now. True if it was shortened."""
        if self._mode is None or self.time_step.estimate != "global":
            return False
        st = self.state
        # the mode is only the start of the power iterations (all in double precision), so it
        # is kept in single precision between re-checks: 20 B per particle for the whole run
        omega, mode = current_max_frequency(self.mech, st.x, st.d, st.R,
                                            self._mode.astype(np.float64), iterations,
                                            self.threads, ws=self.ws)
        self._mode = mode.astype(np.float32)
        self.refresh_forces()  # the workspace was the scratch: the step loop needs its forces
        limit = self.settings.safety_factor * self._limit_ratio * 2.0 / max(omega, 1e-300)
        if self.settings.dynamic_relaxation:
            limit /= math.sqrt(2.0)
        if self.dt <= 1.005 * limit:  # 0.5 %: well above the noise of the estimates
            return False
        self.step_changes.append({"time": st.t, "step": self.step_count, "old_dt": self.dt,
                                  "new_dt": limit})
        self.set_time_step(limit)
        return True

    def diagnose(self, balance_limit: float = 0.05, strain_limit: float = 0.5):
        """None if the state is sound, else a DivergenceError describing the first problem."""
        st, ws, s = self.state, self.ws, self.settings
        cause, remedy = _likely_cause(s)
        for name, arr in (("position", st.x), ("velocity", st.v), ("angular velocity", st.omega),
                          ("force", ws.f_cons)):
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                return DivergenceError(self.step_count, st.t, int(np.argmax(bad)),
                                       f"non-finite {name}", cause, remedy)
        eps = ws.strains[:, :3] if len(ws.strains) else membrane_strains(ws.grad_x, self.model)
        strain = np.abs(eps).max(axis=1)
        if strain.max() > strain_limit:
            p = int(np.argmax(strain))
            return DivergenceError(self.step_count, st.t, p,
                                   f"membrane strain {strain[p]:.3g} beyond {strain_limit}",
                                   cause, remedy)
        e = self.energies
        scale = max(abs(e.external_work), e.internal + e.hourglass)
        if scale > 0 and e.kinetic > 10.0 * scale + 1e-300:
            p = int(np.argmax(np.sum(self.mech.mass[:, None] * st.v ** 2, axis=1)))
            return DivergenceError(self.step_count, st.t, p,
                                   f"kinetic energy {e.kinetic:.3g} growing beyond the work done "
                                   f"{scale:.3g}", cause, remedy)
        if self.step_count > 100 and scale > 0 and e.relative_balance_error > balance_limit:
            p = int(np.argmax(np.abs(ws.energy) + ws.e_hg))
            return DivergenceError(self.step_count, st.t, p,
                                   f"energy-balance error {100 * e.relative_balance_error:.2g} % "
                                   f"above {100 * balance_limit:.2g} %", cause, remedy)
        return None

    def run(self, monitor=None, progress=None, initial_output: bool = True) -> float:
        """Integrate to the end of the analysis; returns the wall time in seconds."""
        s = self.settings
        interval = s.output_interval or s.duration / 200.0
        t0 = time.perf_counter()
        if monitor is not None and initial_output:
            monitor(self)
        while self.step_count < self.nsteps:
            chunk = max(1, int(round(interval / self.dt)))
            k = min(chunk, self.nsteps - self.step_count)
            before = self.step_count
            self.step(k)
            if self.step_count // RECHECK_STEPS > before // RECHECK_STEPS:
                self.check_time_step()
            if monitor is not None:
                monitor(self)
            if progress is not None:
                progress(self)
        return time.perf_counter() - t0
