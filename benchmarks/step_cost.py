"""Cost of one explicit step: time per particle-neighbour pair on flat plates.

Builds flat square-ish steel plates of N = 250, 2 500 and 25 000 particles (250 000 with
--large), clamped along one short edge and loaded by a transverse force on the opposite edge,
and times ``ExplicitSolver.step`` (the whole compiled time loop: three neighbour passes of the
internal forces, normal filter, velocity update, constraints, configuration update, energy
accounting) after a warm-up, on 1 thread and on all threads (numba.set_num_threads). The plate
starts in motion (smooth bending velocity plus a small seeded random part) so that the timed
steps see a developed state.

    python benchmarks/step_cost.py            # table
    python benchmarks/step_cost.py --json     # one JSON object
    python benchmarks/step_cost.py --tiny     # one tiny plate, a few steps (smoke test)
    python benchmarks/step_cost.py --large    # adds N = 250 000

Each time is the best of --repeats batches of ``steps`` steps (about --target seconds each), the
batches of the thread counts alternating so that a busy phase of a shared machine hits them
alike. Reported per size: pairs (directed neighbour pairs, sum of the list lengths), steps per
batch, ns per pair per step, particle-steps per second, microseconds per particle-step, and
the speedup (1-thread time / all-threads time). The JSON keys ``ns_per_pair_1thread``,
``ns_per_pair_all_threads``, ``speedup_2threads`` and ``speedup_all_threads`` refer to the
largest size run (N = 25 000 by default; ``reference_n`` says which); ``speedup_2threads`` is
null where numba has fewer than 2 threads.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time

import numba
import numpy as np

from sphshell.boundary import Force, Support, ramp
from sphshell.explicit import ExplicitSettings, ExplicitSolver
from sphshell.geometry import rectangular_plate
from sphshell.material import ElasticMaterial
from sphshell.model import model_from_geometry

STEEL = ElasticMaterial(E=210000.0, nu=0.3, rho=7.85e-9)

# (nx, ny) of each size; the plate is nx x ny particles at 2 mm spacing
GRIDS = {50: (10, 5), 250: (25, 10), 2500: (50, 50), 25000: (250, 100), 250000: (500, 500)}
SPACING = 2.0  # mm
THICKNESS = 1.0  # mm


def build(n: int, threads: int) -> ExplicitSolver:
    nx, ny = GRIDS[n]
    g = rectangular_plate(SPACING * (nx - 1), SPACING * (ny - 1), nx, ny)
    model = model_from_geometry(g, THICKNESS, STEEL, source=f"plate {nx}x{ny}")
    load = -1e-3 * STEEL.E * THICKNESS ** 3 * ny * SPACING / (nx * SPACING) ** 2
    conditions = [Support(g.sets["x0"], ("clamped",)),
                  Force(g.sets["x1"], (0.0, 0.0, load), ramp(1e-4), distributed=True)]
    settings = ExplicitSettings(duration=1.0, threads=threads)
    solver = ExplicitSolver(model, conditions, settings, power_iteration=False)
    # start in motion everywhere (a smooth bending velocity and a small seeded random part), so
    # that the timed steps see a developed state: no particles at rest, no subnormal numbers
    # while a wave front spreads from the loaded edge, mixed signs in the viscosity test
    X = model.positions
    L = float(np.ptp(X[:, 0]))
    rng = np.random.default_rng(12345)
    v = solver.state.v
    v[:, 2] = 100.0 * (X[:, 0] / L) ** 2
    v += 1.0 * rng.standard_normal(v.shape)
    v[g.sets["x0"]] = 0.0
    return solver


def timed_batch(solver: ExplicitSolver, threads: int, steps: int) -> float:
    """Wall time of ``steps`` steps on ``threads`` threads, seconds per step."""
    solver.threads = threads  # ExplicitSolver.step calls numba.set_num_threads(threads)
    t0 = time.perf_counter()
    solver.step(steps)
    return (time.perf_counter() - t0) / steps


def measure(n: int, thread_counts, target_s: float, repeats: int, min_steps: int) -> dict:
    """Best time per step over ``repeats`` batches for each thread count.

    The batches of the thread counts alternate, so that a slow phase of a shared machine
    affects them alike; the minimum is the least disturbed estimate.
    """
    solver = build(n, thread_counts[0])
    pairs = int(solver.model.neighbours.ptr[-1])
    # aim at target_s per timed batch with ~45 ns per pair per step on one thread
    steps = max(min_steps, int(target_s / (45e-9 * max(pairs, 1))))
    row = {"n": n, "pairs": pairs, "pairs_per_particle": pairs / n, "steps": steps,
           "repeats": repeats}
    for k in thread_counts:  # warm-up (compilation is cached; pages, caches, thread pool)
        timed_batch(solver, k, max(2, steps // 5))
    best = {k: math.inf for k in thread_counts}
    for _ in range(repeats):
        for k in thread_counts:
            best[k] = min(best[k], timed_batch(solver, k, steps))
    for k in thread_counts:
        dt = best[k]
        row[f"s_per_step_{k}"] = dt
        row[f"ns_per_pair_{k}"] = 1e9 * dt / pairs
        row[f"particle_steps_per_s_{k}"] = n / dt
        row[f"us_per_particle_step_{k}"] = 1e6 * dt / n
    if not np.all(np.isfinite(solver.state.x)):
        raise RuntimeError(f"N = {n}: the plate blew up during the benchmark")
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tiny", action="store_true", help="only a tiny plate, a few steps")
    ap.add_argument("--large", action="store_true", help="add N = 250 000")
    ap.add_argument("--target", type=float, default=0.25, help="seconds per timed batch")
    ap.add_argument("--repeats", type=int, default=8, help="timed batches per thread count")
    a = ap.parse_args(argv)

    nmax = numba.config.NUMBA_NUM_THREADS
    thread_counts = [1] + ([2] if nmax >= 2 else []) + ([nmax] if nmax > 2 else [])
    if a.tiny:
        sizes, target, repeats, min_steps = [50], 0.02, 2, 5
    else:
        sizes = [250, 2500, 25000] + ([250000] if a.large else [])
        target, repeats, min_steps = a.target, a.repeats, 5
    rows = [measure(n, thread_counts, target, repeats, min_steps) for n in sizes]
    numba.set_num_threads(nmax)

    ref = rows[-1]
    out = {
        "reference_n": ref["n"],
        "ns_per_pair_1thread": ref["ns_per_pair_1"],
        "ns_per_pair_all_threads": ref[f"ns_per_pair_{nmax}"],
        "speedup_2threads": (ref["s_per_step_1"] / ref["s_per_step_2"]) if nmax >= 2 else None,
        "speedup_all_threads": ref["s_per_step_1"] / ref[f"s_per_step_{nmax}"],
        "threads_all": nmax,
        "thread_counts": thread_counts,
        "sizes": rows,
        "numba": numba.__version__, "numpy": np.__version__, "python": sys.version.split()[0],
        "machine": platform.processor() or platform.machine(),
    }
    if a.json:
        print(json.dumps(out, indent=2))
        return out
    print(f"explicit step cost, flat clamped plates; numba {numba.__version__}, "
          f"{nmax} thread(s) available")
    print(f"{'N':>8} {'pairs':>9} {'steps':>6} | {'ns/pair/step':>12} {'':>8} | "
          f"{'particle-steps/s':>16} {'':>9} | {'us/particle-step':>16} {'':>8} | {'speedup':>7}")
    print(f"{'':>8} {'':>9} {'':>6} | {'1 thread':>12} {f'{nmax} thr':>8} | "
          f"{'1 thread':>16} {f'{nmax} thr':>9} | {'1 thread':>16} {f'{nmax} thr':>8} | {'':>7}")
    for r in rows:
        print(f"{r['n']:>8} {r['pairs']:>9} {r['steps']:>6} | {r['ns_per_pair_1']:>12.1f} "
              f"{r[f'ns_per_pair_{nmax}']:>8.1f} | {r['particle_steps_per_s_1']:>16.3e} "
              f"{r[f'particle_steps_per_s_{nmax}']:>9.3e} | {r['us_per_particle_step_1']:>16.3f} "
              f"{r[f'us_per_particle_step_{nmax}']:>8.3f} | "
              f"{r['s_per_step_1'] / r[f's_per_step_{nmax}']:>7.2f}")
    return out


if __name__ == "__main__":
    main()
