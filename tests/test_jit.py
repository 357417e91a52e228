"""Compilation ahead of a run on two processes (sphshell.jit): with a cold cache, the helper
process compiles the force pass and then the time-step estimate's products and the field
output's resultants, this one its share of the force pass (the gather of a chunk range), the
parts of the step loop and the step loop itself (which takes the force pass as a first-class
function, so that it compiles without it); every kernel ends with one compiled signature (the
warm-up calls use the step loop's argument types), and a warm cache starts nothing."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

LISTENER = textwrap.dedent("""
    import json, sys
    from numba.core import event
    compiled = []
    class Listener(event.Listener):
        def on_start(self, ev):
            pass
        def on_end(self, ev):
            compiled.append(ev.data["dispatcher"].py_func.__name__)
    event.register("numba:compile", Listener())
""")  # the names of the functions numba compiles, in compiled

CHILD = LISTENER + textwrap.dedent("""
    from sphshell import jit, kernels
    threads = int(sys.argv[1])
    if sys.argv[2] == "no-helper":  # the helper cannot be started: all compiles here
        def refuse(*args):
            raise OSError("no helper")
        jit._start_helper = refuse
    k = jit._variant(threads)
    cold_before = jit.explicit_kernels_cold(threads)
    did = jit.precompile_explicit(threads)
    from sphshell.explicit import ExplicitSettings, ExplicitSolver
    model, conditions = jit._tiny_problem()
    solver = ExplicitSolver(model, conditions, ExplicitSettings(duration=1e-3, threads=threads))
    solver.step(2)
    solver.resultants()
    loops = [loop for loop, _ in kernels._step_loops.values()]  # the step loop (advance_entry)
    parts = [*loops, kernels._internal_forces[k], kernels._constrain,
             (kernels._integrate_parallel, kernels._integrate_serial)[k],
             (kernels._update_parallel, kernels._update_serial)[k],
             (kernels._filter_average_parallel, kernels._filter_average_serial)[k],
             (kernels._filter_rotate_parallel, kernels._filter_rotate_serial)[k],
             (kernels._energy_parallel, kernels._energy_serial)[k],
             kernels.perturbed_configuration, kernels.add_generalized_forces,
             kernels._strains_and_resultants[k]]
    print(json.dumps({"cold_before": cold_before, "did": did,
                      "cold_after": jit.explicit_kernels_cold(threads),
                      "compiled": compiled, "step_loops": len(loops),
                      "signatures": {d.py_func.__name__: len(d.signatures) for d in parts}}))
""")


def run_child(cache, threads=1, helper=True):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", CHILD, str(threads),
                          "helper" if helper else "no-helper"], capture_output=True,
                         text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def cold_then_warm(tmp_path_factory):
    cache = tmp_path_factory.mktemp("numba_cache")
    return run_child(cache), run_child(cache)


def test_cold_cache_compiles_force_pass_in_helper(cold_then_warm):
    cold, _ = cold_then_warm
    assert cold["cold_before"] and cold["did"] and not cold["cold_after"]
    # the force pass was compiled by the helper process and loaded here from the cache
    assert "_internal_forces_py_serial" not in cold["compiled"]
    assert "_hourglass_chunk" not in cold["compiled"]
    assert "_strains_range" not in cold["compiled"]
    assert "_advance_py_serial" in cold["compiled"]
    assert "_constrain" in cold["compiled"]
    # and the time-step estimate's products (loaded here from the cache with one signature
    # each: the same types); the step loop compiled here without the force pass
    assert "perturbed_configuration" not in cold["compiled"]
    assert "add_generalized_forces" not in cold["compiled"]
    assert "_strains_loop_serial" not in cold["compiled"]


SHARE_THEN_HELPER = LISTENER + textwrap.dedent("""
    from sphshell import jit
    from sphshell.explicit import Mechanics, State, Workspace, force_call_arguments
    if sys.argv[1] == "share":  # this process's share of the force pass, as precompile_explicit
        model, _ = jit._tiny_problem()
        mech = Mechanics(model, model.mass, model.rotary_inertia, 0.05, 1.0)
        st = State.reference(model)
        ws = Workspace.allocate(model.n, outputs=False)
        jit.compile_force_share(force_call_arguments(mech, st.x, st.v, st.d, ws))
    else:  # then the helper's work (its thread count), in another process on the same cache
        jit._helper_main([sys.argv[2]])
    print(json.dumps(compiled))
""")


@pytest.mark.parametrize("threads, force_pass", [(1, "_internal_forces_py_serial"),
                                                  (2, "_internal_forces_py")])
def test_helper_loads_this_process_share_of_the_force_pass(tmp_path, threads, force_pass):
    """The share (one range kernel, whatever the thread count) is what both variants of the
    force pass call: the helper of either finds it in the cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba_cache"))
    runs = {}
    for step in ("share", "helper"):
        out = subprocess.run([sys.executable, "-c", SHARE_THEN_HELPER, step, str(threads)],
                             capture_output=True, text=True, env=env, timeout=600)
        assert out.returncode == 0, out.stderr
        runs[step] = json.loads(out.stdout.strip().splitlines()[-1])
    assert "_gather_range" in runs["share"]
    assert not {force_pass, "_hourglass_chunk"} & set(runs["share"])
    # the helper compiled the rest of the force pass and found the share in the cache (with
    # other argument types it would have compiled it again)
    assert force_pass in runs["helper"]
    assert "_gather_range" not in runs["helper"]


def test_warm_up_calls_match_the_step_loop_types(cold_then_warm):
    cold, _ = cold_then_warm
    # one signature each: the step loop reused what the warm-up calls compiled
    assert cold["step_loops"] == 1
    assert set(cold["signatures"].values()) == {1}, cold["signatures"]


def test_warm_cache_starts_nothing(cold_then_warm):
    _, warm = cold_then_warm
    assert not warm["cold_before"] and not warm["did"]
    assert warm["compiled"] == []


def test_without_helper_everything_compiles_here(tmp_path):
    r = run_child(tmp_path / "numba_cache", helper=False)
    assert r["did"] and not r["cold_after"]
    assert "_internal_forces_py_serial" in r["compiled"]  # compiled here instead
    assert set(r["signatures"].values()) == {1}, r["signatures"]
