"""Compilation of the explicit solver's kernels ahead of a run, on two cores.

Numba compiles a function on its first call and keeps the machine code in an on-disk cache
(``cache=True``), so only the first run after an install or an upgrade compiles. That run
compiles the internal-force pass and the step loop with its parts (a few seconds each: 2.4 s
and 3.6 s on a Zen 5, 7 s and 8 s on a Zen 3; README, Performance): numba holds a global
lock while it compiles, so threads cannot share the work.
:func:`precompile_explicit` splits it between two processes when the cache is cold:

1. a helper process compiles the internal-force pass of the requested variant (serial or
   parallel, :mod:`sphshell.kernels`) on a tiny model and writes it to the cache, then the
   time-step estimate's products (which the solver's set-up calls) and the field output's
   resultants; the CLI starts it as soon as the case file is read, :func:`start_early`, so
   that the model's set-up runs beside it;
2. meanwhile this process compiles its share of the force pass first (the gather of a chunk
   range, :func:`compile_force_share`, which the helper finds in the cache when it gets
   there; not where the model's set-up has just compiled the integration correction's
   constraint pass here, about 1 s: the helper then compiles it), then the parts of the
   step loop (velocity update, constraints, energy pass, configuration update, normal
   filter) by calling them on the same tiny model with the
   argument types the step loop passes, then the step loop itself, which takes the force pass
   as a first-class function and so is compiled without it (:func:`sphshell.kernels.
   advance_entry`: no wait for the helper), and the field output's rotation vectors; then it
   waits for the helper.

The results do not depend on any of this (the same functions are compiled, only where and
when). If the helper fails, the run compiles what is missing itself on first use; if it is
slow, this process waits for it (at most HELPER_TIMEOUT_S). With a warm cache (the usual
case) nothing is started.
"""

from __future__ import annotations

import inspect
import math
import os
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np

from . import kernels
from .boundary import Force, PrescribedDisplacement, Support, compile_boundary, ramp
from .explicit import (ExplicitSettings, Mechanics, State, Workspace, force_call_arguments,
                       resultants_of, step_arguments)
from .geometry import rectangular_plate
from .material import ElasticMaterial
from .model import model_from_geometry

HELPER_TIMEOUT_S = 300.0  # longest wait for the helper process (then the run compiles the rest)


def cache_is_cold(dispatcher) -> bool:
    """True if numba's on-disk cache holds no usable compiled version of the dispatcher (none
    yet, stale after an edit, or from another numba version). Reads numba's cache index; if
    that is not possible (numba internals changed), False: compile in-process as usual."""
    try:
        return not dispatcher._cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - any failure means "do not start a helper"
        return False


def compiled_here(dispatcher) -> bool:
    """True if this process compiled the dispatcher (a cache miss), rather than loading it
    from the on-disk cache or not calling it; False if numba does not say."""
    try:
        return sum(dispatcher.stats.cache_misses.values()) > 0
    except Exception:  # noqa: BLE001 - numba internals changed: as if not compiled here
        return False


def _variant(threads: int) -> int:
    """Index of the member of a (parallel, serial) kernel pair that ``threads`` runs."""
    return 1 if threads == 1 else 0


def _tiny_problem():
    """A 5 x 3 plate with a support, a prescribed displacement and a load: arrays of the same
    types as any explicit run's (the kernels are compiled for types, not sizes)."""
    g = rectangular_plate(4.0, 2.0, 5, 3)
    # without the integration correction, whose compiled passes (sphshell.kernels.
    # constraint_pass) the run's own model set-up compiles: not on the helper's path
    model = model_from_geometry(g, 0.1, ElasticMaterial(E=1000.0, nu=0.3, rho=1e-6),
                                source="compilation model", integration_correction=False)
    conditions = [Support(g.sets["x0"], ("clamped",)),
                  PrescribedDisplacement(g.sets["x1"], {"ux": -0.01}, ramp(1.0)),
                  Force(g.sets["x1"], (0.0, 0.0, 1e-3), ramp(1.0))]
    return model, conditions


def compile_forces(args: tuple, threads: int) -> None:
    """Compile (or load) the internal-force pass for ``threads`` by calling it on ``args``."""
    numba.set_num_threads(threads)
    kernels._internal_forces[_variant(threads)](*args)


def compile_step_parts(mech: Mechanics, boundary, state: State, ws: Workspace,
                       threads: int) -> None:
    """Compile the functions the step loop calls, other than the force pass, with the argument
    types of its calls (:func:`sphshell.kernels._advance_py`)."""
    numba.set_num_threads(threads)
    k = _variant(threads)
    m, b, st = mech.model, boundary, state
    dt, damping, alpha = 1e-6, 0.0, 0.01
    rot_free = np.empty(m.n, np.bool_)
    rot_free[:] = b.rot_mode == 0
    (kernels._integrate_parallel, kernels._integrate_serial)[k](
        dt, mech.mass, mech.inertia, damping, ws.f_cons, ws.f_visc, ws.tau, st.d, st.v,
        st.omega, ws.v_new, ws.omega_new)
    kernels._constrain(dt, dt, m.positions, st.x, st.R, st.d, mech.mass, mech.inertia,
                       b.trans_mode, b.pt_p, b.pt_c, b.pt_val, b.pt_amp, b.rot_mode, b.rot_p,
                       b.rot_axes, b.rot_naxes, b.rot_material, b.pr_p, b.pr_vec, b.pr_amp,
                       b.amp_kind, b.amp_ptr, b.amp_t, b.amp_v, ws.v_new, ws.omega_new,
                       ws.reaction_force, ws.reaction_moment, ws.reaction_rows,
                       np.empty((4, 3)))
    (kernels._energy_parallel, kernels._energy_serial)[k](
        damping, mech.mass, mech.inertia, ws.reaction_force, ws.reaction_moment,
        ws.reaction_rows, ws.f_visc, st.v, ws.v_new, st.omega, ws.omega_new)
    (kernels._update_parallel, kernels._update_serial)[k](dt, m.normals, st.x, st.v, st.omega,
                                                          st.R, st.d)
    nb = m.neighbours
    (kernels._filter_average_parallel, kernels._filter_average_serial)[k](
        alpha, nb.ptr, nb.idx, m.pair_kernel, m.h, m.areas, m.normals, st.R, st.d, ws.v_new,
        ws.work)
    (kernels._filter_rotate_parallel, kernels._filter_rotate_serial)[k](
        rot_free, m.normals, st.R, st.d, ws.v_new, ws.tau, ws.work)


def compile_force_share(args: tuple) -> None:
    """Compile the force pass's gather of a chunk range (pass 3,
    :func:`sphshell.kernels._gather_range`, which its loops call) for the force pass's
    arguments ``args`` by calling it on an empty range: this process's share of the force
    pass, which the helper then loads from the cache. Numba compiles a callee, or loads it,
    by its argument types, which the force pass's calls give it as these do (chunk bounds are
    int64, like the plain integers here), serial and parallel alike."""
    by_name = dict(zip(inspect.signature(kernels._internal_forces_py).parameters, args))
    kernels._gather_range(0, 0, *(by_name[name] for name in
                                  tuple(inspect.signature(kernels._gather_range.py_func)
                                        .parameters)[2:]))


def compile_estimate_products(mech: Mechanics, ws: Workspace) -> None:
    """Compile the products of the time-step estimate (explicit.stiffness_product) with the
    argument types it passes."""
    m = mech.model
    dt = 1e-6
    z = np.zeros((m.n, 5))
    none = np.empty((0, 3, 3))  # no rotations: the axes of the reference state
    kernels.perturbed_configuration(m.positions, m.normals, none, m.tangent1, z, mech.mass,
                                    mech.inertia, dt, np.empty((m.n, 3)), np.empty((m.n, 3)))
    kernels.add_generalized_forces(ws.f_cons, ws.tau, m.normals, none, m.tangent1, 1.0, z)


def _start_helper(threads: int) -> subprocess.Popen:
    """Start the helper process that compiles the force pass for ``threads`` on its own tiny
    problem (the same arrays as :func:`_tiny_problem` here)."""
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1])  # import this very package in the helper
    env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
    return subprocess.Popen([sys.executable, "-m", "sphshell.jit", str(int(threads))],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait(proc: subprocess.Popen) -> None:
    try:
        proc.communicate(timeout=HELPER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def explicit_kernels_cold(threads: int) -> bool:
    """True if neither the force pass nor the step loop for ``threads`` is in the cache."""
    k = _variant(int(threads))
    return cache_is_cold(kernels._internal_forces[k]) and cache_is_cold(kernels._advance[k])


_COUNTS = {"plate": ("nx", "ny"), "cylindrical_panel": ("n_arc", "n_axial"),
           "arch": ("n_arc", "n_width"), "annulus": ("n_radial", "n_circ"),
           "spherical_cap": ("n_meridian", "n_circ")}
_early: dict[int, subprocess.Popen] = {}  # helpers started before the model was built


def threads_of_case(case) -> int | None:
    """The number of threads an explicit case will run on, if it can be told from the case
    file alone: the solver's ``threads``, else the default for the particle count of a
    generated geometry (about the product of its two counts); None for a mesh."""
    from .explicit import default_threads
    if case.analysis != "explicit" or case.solver is None:
        return None
    if case.solver.threads:
        return int(case.solver.threads)
    names = _COUNTS.get(case.geometry.type)
    if names is None:
        return None
    return default_threads(math.prod(int(getattr(case.geometry, k)) for k in names))


def start_early(case) -> bool:
    """Start the force-pass helper of an explicit case before its model is built (the model's
    set-up then runs beside it), if the cache is cold and the thread count is known from the
    case file; :func:`precompile_explicit` waits for it. True if one was started."""
    threads = threads_of_case(case)
    if threads is None or threads in _early or not explicit_kernels_cold(threads):
        return False
    try:
        _early[threads] = _start_helper(threads)
    except OSError:
        return False
    return True


def precompile_explicit(threads: int) -> bool:
    """Compile the explicit solver's kernels for ``threads`` on two processes if the cache is
    cold (module doc); True if it did, False if the cache was warm (nothing done)."""
    threads = int(threads)
    proc = _early.pop(threads, None)  # started by start_early for this thread count
    if not explicit_kernels_cold(threads):
        if proc is not None:
            _wait(proc)
        return False
    if proc is None:
        try:
            proc = _start_helper(threads)
        except OSError:
            pass  # no helper: everything compiles here
    model, conditions = _tiny_problem()
    boundary = compile_boundary(model, conditions)
    mech = Mechanics(model, model.mass, model.rotary_inertia, 0.05, 1.0)
    state = State.reference(model)
    ws = Workspace.allocate(model.n, outputs=False)
    if not compiled_here(kernels.constraint_pass):
        # (the model's set-up compiled the integration correction's pass here, about 1 s: the
        # helper, which then has less to do than this process, compiles the whole force pass)
        compile_force_share(force_call_arguments(mech, state.x, state.v, state.d, ws))
    compile_step_parts(mech, boundary, state, ws, threads)
    # the step loop, which takes the force pass as a first-class function: compiled without
    # it, so with no wait for the helper's force pass (kernels.advance_entry)
    settings = ExplicitSettings(duration=1.0, threads=threads)
    kernels.advance_entry(step_arguments(mech, boundary, state, ws, settings, 1e-6, 1), threads,
                          load_forces=False)
    kernels.rotation_vector(state.R[0])  # the field output's rotations (results.py)
    if proc is not None:
        _wait(proc)
    return True


def _helper_main(argv) -> int:
    threads = int(argv[0])
    model, _ = _tiny_problem()
    mech = Mechanics(model, model.mass, model.rotary_inertia, 0.05, 1.0)
    st = State.reference(model)
    ws = Workspace.allocate(model.n, outputs=False)
    compile_forces(force_call_arguments(mech, st.x, st.v, st.d, ws), threads)
    compile_estimate_products(mech, ws)  # the solver's set-up's
    resultants_of(model, st.x, st.d)  # the field output's, on compile_forces' thread count
    return 0


if __name__ == "__main__":
    sys.exit(_helper_main(sys.argv[1:]))
