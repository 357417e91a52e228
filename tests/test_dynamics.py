"""Explicit dynamics: momentum conservation, hourglass stability, time step, energy balance."""

import numpy as np
import pytest

from sphshell import kernels
from sphshell.boundary import Force, Support, smooth_step
from sphshell.explicit import ExplicitSettings, ExplicitSolver, internal_forces
from sphshell.geometry import rectangular_plate
from sphshell.model import model_from_geometry
from sphshell.verification import cantilever_tip_deflection


def _momenta(sol):
    m, st = sol.mech, sol.state
    lin = np.sum(m.mass[:, None] * st.v, axis=0)
    ang = np.sum(np.cross(st.x, m.mass[:, None] * st.v), axis=0) + np.sum(
        m.inertia[:, None] * st.omega, axis=0)
    return lin, ang


def test_free_body_conserves_linear_and_angular_momentum(panel_model):
    s = ExplicitSettings(duration=1e-4, viscosity=2.0, hourglass=0.1, normal_filter=0.0)
    sol = ExplicitSolver(panel_model, [], s)
    rng = np.random.default_rng(3)
    sol.state.v[:] = 1e3 * rng.standard_normal(sol.state.v.shape)  # mm/s
    w = 50.0 * rng.standard_normal(sol.state.omega.shape)
    sol.state.omega[:] = w - np.sum(w * sol.state.d, 1, keepdims=True) * sol.state.d
    # momenta are those of the half-step velocities: compare before and after whole steps
    lin0, ang0 = _momenta(sol)
    sol.step(400)
    lin1, ang1 = _momenta(sol)
    p_scale = np.sum(sol.mech.mass) * 1e3
    assert np.allclose(lin1, lin0, atol=1e-10 * p_scale)
    L_scale = p_scale * 50.0
    assert np.allclose(ang1, ang0, atol=1e-6 * L_scale)


@pytest.mark.parametrize("normal", ["membrane", "bending", "director"])
def test_checkerboard_perturbation_does_not_grow(steel, normal):
    g = rectangular_plate(40.0, 40.0, 21, 21)
    m = model_from_geometry(g, 1.0, steel, hourglass_normal=normal)
    edges = np.unique(np.concatenate([g.sets[k] for k in ("x0", "x1", "y0", "y1")]))
    sol = ExplicitSolver(m, [Support(edges, ("clamped",))], ExplicitSettings(duration=1e-3))
    i = np.rint(m.positions[:, 0] / 2.0).astype(int)
    j = np.rint(m.positions[:, 1] / 2.0).astype(int)
    pattern = (-1.0) ** (i + j)
    interior = np.setdiff1d(np.arange(m.n), edges)
    sol.state.x[interior, 2] += 1e-3 * pattern[interior]
    internal_forces(sol.mech, sol.state.x, sol.state.d, sol.state.v, sol.ws)
    e0 = sol.energies
    stored0 = e0.internal + e0.hourglass
    assert stored0 > 0  # the checkerboard is resisted (hourglass control), not free
    amp0 = np.abs(sol.state.x[:, 2] @ pattern)
    sol.step(sol.nsteps)
    amp = np.abs(sol.state.x[:, 2] @ pattern)
    e = sol.energies
    assert np.all(np.isfinite(sol.state.x))
    assert amp <= amp0
    # no energy is created (stored + kinetic + dissipated stays near the initial stored
    # energy); the half-step kinetic energy of this highest-frequency mode is out of phase by
    # O(omega dt), so the sum is only bounded, not conserved, instant by instant: over 10 ms
    # (10 times this run) it oscillated between 0.89 and 1.105 times the initial energy with
    # the integration-corrected weights (0.80 to 0.97 with the Eq. 4-5 weights), no trend
    total = e.internal + e.hourglass + e.kinetic + e.viscous_dissipation + e.filter_dissipation
    assert total <= 1.12 * stored0


def _exact_max_frequency(mech):
    """omega_max from the dense eigenvalues of the exact tangent with the lumped masses."""
    from sphshell.tangent import tangent_stiffness

    m = mech.model
    K = tangent_stiffness(mech, m.positions.copy(), m.normals.copy()).toarray()
    w = np.column_stack([np.repeat(mech.mass[:, None], 3, 1),
                         np.repeat(mech.inertia[:, None], 2, 1)]).ravel() ** -0.5
    return np.sqrt(np.linalg.eigvalsh(0.5 * (K + K.T) * w[:, None] * w[None, :])[-1])


def test_global_time_step_is_the_stability_limit_of_the_discrete_model(plate_model):
    s = ExplicitSettings(duration=1e-3)
    sol = ExplicitSolver(plate_model, [], s)
    ts = sol.time_step
    # Lanczos on the force differences finds the largest eigenvalue of M^-1/2 K M^-1/2
    assert ts.global_estimate == pytest.approx(2.0 / _exact_max_frequency(sol.mech), rel=1e-4)
    assert ts.estimate == "global" and ts.governing == "global"
    assert sol.dt == pytest.approx(s.safety_factor * ts.global_estimate)
    # the wave-speed estimates are conservative with respect to 2/omega_max
    assert ts.wave_speed <= ts.global_estimate
    w = ExplicitSolver(plate_model, [], ExplicitSettings(duration=1e-3, time_step="wave_speed"))
    assert w.dt == pytest.approx(s.safety_factor * ts.wave_speed)
    assert w.time_step.governing in ("membrane", "shear", "rotation")


@pytest.mark.parametrize("mu", [1.0, 4.0])
def test_global_limit_with_artificial_viscosity_is_the_stability_limit(steel, mu):
    """A free strip with random velocities: stable at 0.95 x the global limit, unstable at
    1.2 x, for the paper's smallest and largest viscosity (at mu = 4 the most damped mode sets
    the limit, 0.66 x 2/omega_max)."""
    g = rectangular_plate(200.0, 10.0, 50, 5)
    m = model_from_geometry(g, 5.0, steel)
    s = ExplicitSettings(duration=1e-3, viscosity=mu)
    ts = ExplicitSolver(m, [], s).time_step
    if mu > 2.0:
        assert ts.damping_ratio > 1.0 and ts.global_estimate < 0.8 * 2.0 / _exact_max_frequency(
            ExplicitSolver(m, [], s, global_estimate=False).mech)
    grown = {}
    for factor in (0.95, 1.2):
        sol = ExplicitSolver(m, [], s, global_estimate=False)
        sol.dt = factor * ts.global_estimate
        sol.state.v[:] = 1e3 * np.random.default_rng(0).standard_normal(sol.state.v.shape)
        e0 = 0.5 * np.sum(sol.mech.mass[:, None] * sol.state.v ** 2)
        with np.errstate(all="ignore"):
            sol.step(3000)
        e = sol.energies
        total = e.kinetic + e.internal + e.hourglass
        grown[factor] = not (np.isfinite(total) and total < e0)
    assert grown == {0.95: False, 1.2: True}


def test_time_step_is_shortened_when_the_state_stiffens(plate_model):
    sol = ExplicitSolver(plate_model, [], ExplicitSettings(duration=1e-3))
    dt0 = sol.dt
    assert not sol.check_time_step()  # the reference state: the step stands
    # a 40 % biaxial stretch stiffens the Green-Lagrange membrane response (about 2x in E_t)
    sol.state.x[:] = 1.4 * plate_model.positions
    assert sol.check_time_step(iterations=6)
    assert sol.dt < 0.85 * dt0
    assert sol.step_changes and sol.step_changes[0]["old_dt"] == dt0
    assert sol.nsteps == int(np.ceil(1e-3 / sol.dt - 1e-9))


@pytest.mark.parametrize("nx,ny", [(26, 5), (51, 9)])
def test_cantilever_tip_deflection_against_timoshenko_beam(steel, nx, ny):
    L, b, t, P = 100.0, 10.0, 5.0, 10.0
    g = rectangular_plate(L, b, nx, ny)
    m = model_from_geometry(g, t, steel)
    conds = [Support(g.sets["x0"], ("clamped",)), Force(g.sets["x1"], (0, 0, P), distributed=True)]
    s = ExplicitSettings(duration=0.03, dynamic_relaxation=True, normal_filter=0.0, viscosity=0.0)
    sol = ExplicitSolver(m, conds, s)
    sol.run()
    tip = np.mean(sol.state.x[g.sets["x1"], 2])
    ref = cantilever_tip_deflection(P, L, steel.E, b * t ** 3 / 12,
                                    steel.shear_factor * steel.G * b * t)
    assert tip == pytest.approx(ref, rel=0.02)
    # static: the support reaction balances the load
    assert -sol.reaction(g.sets["x0"])[2] == pytest.approx(P, rel=1e-3)


def test_energy_balance_of_a_loaded_plate(steel):
    g = rectangular_plate(30.0, 10.0, 16, 6)
    m = model_from_geometry(g, 1.0, steel)
    conds = [Support(g.sets["x0"], ("clamped",)),
             Force(g.sets["x1"], (0, 0, 5.0), smooth_step(2e-4), distributed=True)]
    sol = ExplicitSolver(m, conds, ExplicitSettings(duration=4e-4, damping=2000.0))
    sol.run()
    e = sol.energies
    assert e.external_work > 0 and e.damping_dissipation > 0
    assert e.relative_balance_error < 1e-3


def _column_solver(threads):
    from sphshell.cases import ColumnCase, euler_column
    return euler_column(ColumnCase(nx=26, ny=3), threads=threads)


def _strip_solver(threads):
    """A 12 x 200 strip numbered across (2 400 particles, 18 chunks: two bands of the fused
    force pass), clamped at one end, pushed sideways and loaded at the other, in motion."""
    from sphshell.material import ElasticMaterial
    g = rectangular_plate(22.0, 398.0, 12, 200)
    m = model_from_geometry(g, 1.0, ElasticMaterial(210000.0, 0.3, 7.85e-9))
    conditions = [Support(g.sets["y0"], ("clamped",)),
                  Force(g.sets["y1"], (0.0, 5.0, 20.0), smooth_step(1e-4), distributed=True)]
    sv = ExplicitSolver(m, conditions, ExplicitSettings(duration=1.0, threads=threads))
    sv.state.v[:] = 50.0 * (m.positions[:, 1:2] / 398.0) ** 2 * m.normals
    sv.state.v[g.sets["y0"]] = 0.0
    assert kernels.band_count(len(m.neighbours.chunks) - 1) >= 2
    return sv


@pytest.mark.parametrize("build, steps", [(_column_solver, 200), (_strip_solver, 60)])
def test_serial_and_parallel_kernels_give_identical_steps(build, steps):
    """The serial and the parallel compilations of the time loop do the same arithmetic per
    particle, so a run is bit-identical on one thread and on two (the strip has two bands of
    the fused force pass, which then run in parallel, and many chunks)."""
    import numba
    states = []
    for threads in (1, 2):
        sv = build(threads)
        saved = numba.get_num_threads()
        try:
            sv.step(steps)
        finally:
            numba.set_num_threads(saved)
        states.append((sv.state.x.copy(), sv.state.d.copy(), sv.ws.f_cons.copy(),
                       sv.ws.acc.copy()))
    for a, b in zip(states[0][:3], states[1][:3]):
        assert np.array_equal(a, b)
    # the energy sums are reductions: their order differs between the chains, not their value
    assert np.allclose(states[0][3], states[1][3], rtol=1e-12, atol=0.0)


def test_a_shortened_time_step_survives_a_checkpoint(tmp_path, plate_model):
    from sphshell.checkpoint import load_checkpoint, restore, save_checkpoint
    s = ExplicitSettings(duration=1e-4)
    sol = ExplicitSolver(plate_model, [], s)
    sol.step(10)
    sol.set_time_step(0.5 * sol.dt)  # as a re-check at a stiffer state would
    save_checkpoint(tmp_path, sol, {"case_digest": "case"})
    data, _ = load_checkpoint(tmp_path, "case")
    resumed = ExplicitSolver(plate_model, [], s)
    restore(resumed, data)
    assert resumed.dt == sol.dt and resumed.nsteps == sol.nsteps
    assert resumed.step_count == 10


def test_time_loop_keeps_no_output_arrays_and_forms_them_on_demand(panel_model):
    """The explicit workspace has no rows of resultants, strains or grad d (memory); the
    resultants formed on demand and the membrane strains of the divergence check are those
    of a full internal-force evaluation of the same state, which they leave unchanged."""
    sol = ExplicitSolver(panel_model, [], ExplicitSettings(duration=1e-4))
    rng = np.random.default_rng(7)
    sol.state.v[:] = 1e3 * rng.standard_normal(sol.state.v.shape)
    sol.step(50)  # a deformed state
    ws = sol.ws
    assert ws.resultants.shape[0] == ws.strains.shape[0] == ws.grad_d.shape[0] == 0
    forces_before = [a.copy() for a in ws.as_tuple()]
    full = internal_forces(sol.mech, sol.state.x, sol.state.d, sol.state.v)
    res = sol.resultants()
    assert np.array_equal(res, full.resultants)
    assert np.abs(res[:, :3]).max() > 0 and np.abs(res[:, 3:6]).max() > 0
    for before, after in zip(forces_before, ws.as_tuple()):
        assert np.array_equal(before, after)  # the workspace is untouched
    from sphshell.explicit import membrane_strains
    eps = membrane_strains(ws.grad_x, panel_model)
    # E = 1/2 (a.a - A.A) is a difference of O(1) metric entries: its roundoff is an absolute
    # few 1e-16, whatever the strain (the kernel may also fuse its multiply-adds)
    assert np.allclose(eps, full.strains[:, :3], rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("normal_filter", [0.0, 0.01])
def test_prescribed_rotation_is_met_exactly_at_every_step(steel, normal_filter):
    # the constraint step turns a prescribed particle by the rotation vector of R_target R^T
    # (kernels.rotation_vector_of_entries) so that the configuration update lands on the
    # target (and the normal filter leaves it there): a strip whose end is turned by 1.2 rad
    # about a skew axis, clamped at the other
    from sphshell.boundary import PrescribedRotation, ramp
    g = rectangular_plate(40.0, 8.0, 11, 3)
    model = model_from_geometry(g, 2.0, steel)
    vec = 1.2 * np.array([0.3, 0.9, 0.2]) / np.linalg.norm([0.3, 0.9, 0.2])
    end = g.sets["x1"]
    sol = ExplicitSolver(model, [Support(g.sets["x0"], ("clamped",)),
                                 PrescribedRotation(end, tuple(vec), ramp(2e-4))],
                         ExplicitSettings(duration=2e-4, normal_filter=normal_filter))

    def check():
        target = kernels.rodrigues(*(min(sol.state.t / 2e-4, 1.0) * vec))
        assert np.abs(sol.state.R[end] - target).max() < 1e-12
        assert np.abs(sol.state.d[end] - target @ model.normals[end[0]]).max() < 1e-12

    for _ in range(3):
        for _ in range(20):  # single steps, then the rest of a third of the run in one call
            sol.step(1)
            check()
        sol.step(sol.nsteps // 3 - 20)
        check()


@pytest.mark.parametrize("normal_filter, damping", [(0.01, 0.0), (0.0, 500.0)])
def test_after_a_step_the_workspace_holds_the_forces_of_the_new_state(steel, normal_filter,
                                                                      damping):
    """The step loop keeps its new velocities and the normal filter's scratch in force arrays
    that are dead while they are used (Workspace.allocate: v_new in f_cons, omega_new in S,
    the filter's work in e_hg). After every step the workspace must still hold the forces,
    moments, hourglass energies and stresses of the new state, bit for bit those of a fresh
    evaluation, and the state must be that of separate arrays (a loaded, supported strip in
    motion, with and without the filter, with mass damping)."""
    from sphshell.explicit import Workspace

    g = rectangular_plate(30.0, 10.0, 16, 6)
    m = model_from_geometry(g, 1.0, steel)
    conds = [Support(g.sets["x0"], ("clamped",)),
             Force(g.sets["x1"], (0, 2.0, 5.0), smooth_step(2e-5), distributed=True)]
    s = ExplicitSettings(duration=1e-4, normal_filter=normal_filter, damping=damping)
    shared = ExplicitSolver(m, conds, s)
    assert shared.ws.v_new is shared.ws.f_cons and shared.ws.omega_new is shared.ws.S
    separate = ExplicitSolver(m, conds, s)
    ws = separate.ws
    ws.v_new, ws.omega_new, ws.work = (np.zeros_like(ws.f_cons), np.zeros_like(ws.S),
                                       np.zeros_like(ws.e_hg))
    for sol in (shared, separate):
        sol.state.v[:] = 200.0 * np.sin(m.positions[:, :1] / 5.0) * m.normals
        sol.state.v[g.sets["x0"]] = 0.0
        sol.refresh_forces()
    for _ in range(3):
        for sol in (shared, separate):
            sol.step(7)
        fresh = internal_forces(shared.mech, shared.state.x, shared.state.d, shared.state.v,
                                Workspace.allocate(m.n, outputs=False))
        for name in ("f_cons", "f_visc", "tau", "energy", "e_hg", "S", "P", "Q", "grad_x"):
            assert np.array_equal(getattr(shared.ws, name), getattr(fresh, name)), name
        for name in ("x", "v", "R", "d", "omega"):
            assert np.array_equal(getattr(shared.state, name), getattr(separate.state, name))
        assert np.array_equal(shared.ws.acc, separate.ws.acc)
        assert np.array_equal(shared.ws.reaction_force, separate.ws.reaction_force)
