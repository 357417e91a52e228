"""Cost of one explicit step: time per particle-neighbour pair on flat plates and curved
shells, and peak memory.

Builds flat square-ish steel plates of N = 250, 2 500 and 25 000 particles (250 000 with
--large; 250 000 and 1 000 000 with --huge), clamped along one short edge and loaded by a
transverse force on the opposite edge, and curved shells of the same particle counts:
cylindrical panels of radius 40 mm = 20 spacings (``--shapes plate cylinder``, the default;
at most 61 particles along an arc of up to 3 rad, the rest along the axis), as curved as the
paper's arch (h kappa = 0.065 against its 0.075), so that they get the curved model's
weights (no integration correction, which is only applied to nearly flat models); and times
``ExplicitSolver.step`` (the whole compiled time loop: three neighbour passes of the
internal forces, normal filter, velocity update, constraints, configuration update, energy
accounting) after a warm-up, on 1 thread and on all threads (numba.set_num_threads). The
shell starts in motion (smooth bending velocity along the normals plus a small seeded random
part) so that the timed steps see a developed state.

    python benchmarks/step_cost.py            # table
    python benchmarks/step_cost.py --json     # one JSON object
    python benchmarks/step_cost.py --tiny     # one tiny plate, a few steps (smoke test)
    python benchmarks/step_cost.py --large    # adds N = 250 000
    python benchmarks/step_cost.py --huge     # adds N = 250 000 and 1 000 000
    python benchmarks/step_cost.py --shapes plate   # flat plates only

Each time is the best of --repeats batches of ``steps`` steps (about --target seconds each; at
most 4 batches from N = 250 000 on), the batches of the thread counts alternating so that a
busy phase of a shared machine hits them alike. Reported per size: pairs (directed neighbour
pairs, sum of the list lengths), steps per batch, ns per pair per step, particle-steps per
second, microseconds per particle-step, the speedup (1-thread time / all-threads time) and the
peak memory per particle.

Peak memory: for each size from N = 2 500 on (unless --no-memory), a fresh Python process
imports the package, builds (with the global time-step estimate) and steps a tiny plate, so
that the compiled kernels and the modules of the set-up are loaded, resets its peak resident
set size (Linux: /proc/self/clear_refs, so that a transient of the warm-up, such as compiling
a kernel whose cache is missing, does not count) and notes its resident set size, then builds the plate (geometry, model, solver; the geometry is released once
the model is built, as :func:`sphshell.build.build_case` does) and runs a few steps on each
thread count; the peak resident set size (VmHWM; getrusage where it cannot be reset) minus the
noted one, divided by N, is the memory per particle of the whole set-up and run (1 kB = 1000
bytes), shown next to the target of TARGET_BYTES_PER_PARTICLE. The set-up is a run's: with the
global time-step estimate (the timed solvers skip it, as it does not change the step's cost),
whose force products allocate while the model and the workspace are held. Sizes whose
estimated need exceeds the available memory are skipped.

The JSON keys ``ns_per_pair_1thread``, ``ns_per_pair_all_threads``, ``speedup_2threads``,
``speedup_all_threads`` and ``peak_bytes_per_particle`` refer to the flat plate of N = 25 000
when it is run (else to the largest size of the first shape; ``reference_n`` and
``reference_shape`` say which); ``speedup_2threads`` is null where numba has fewer than 2
threads. ``curved`` holds the same keys for the cylindrical panel of the same size. Each row
of ``sizes`` names its ``shape``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time

import numba
import numpy as np

from sphshell.boundary import Force, Support, ramp
from sphshell.explicit import ExplicitSettings, ExplicitSolver
from sphshell.geometry import cylindrical_panel, rectangular_plate
from sphshell.material import ElasticMaterial
from sphshell.model import model_from_geometry, release_freed_memory

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/, also imported
from sphshell_runs import cpu_description, cpu_line  # noqa: E402

STEEL = ElasticMaterial(E=210000.0, nu=0.3, rho=7.85e-9)

# (nx, ny) of each size; the plate is nx x ny particles at 2 mm spacing
GRIDS = {50: (10, 5), 250: (25, 10), 2500: (50, 50), 25000: (250, 100), 250000: (500, 500),
         1000000: (1000, 1000)}
MEMORY_FROM = 2500  # smallest size whose peak memory is measured (below, noise dominates)
BYTES_PER_PARTICLE_GUESS = 4000  # for the check that a size fits in the available memory
TARGET_BYTES_PER_PARTICLE = 1500  # peak memory target of an explicit run
START_BLOCK = 4096  # particles per block of the initial velocity (build)
SPACING = 2.0  # mm
THICKNESS = 1.0  # mm


SHAPES = ("plate", "cylinder")
PANEL_RADIUS = 20 * SPACING  # mm: h kappa = 1.3 / 20 = 0.065, curved (the arch: 0.075)
PANEL_ARC_MAX = 61  # particles along the arc at most (an arc of 3 rad)


def geometry(n: int, shape: str):
    """The N-particle grid as a flat plate or a cylindrical panel, with its clamped and its
    loaded edge set and the load direction (transverse to the surface there)."""
    nx, ny = GRIDS[n]
    if shape == "plate":
        g = rectangular_plate(SPACING * (nx - 1), SPACING * (ny - 1), nx, ny)
        return g, g.sets["x0"], g.sets["x1"], np.array([0.0, 0.0, 1.0]), nx
    if shape == "cylinder":  # axis z; the arc (n_arc particles, index fastest) about +x
        n_arc = min(nx, PANEL_ARC_MAX)
        n_axial = max(n // n_arc, 2)
        angle = SPACING * (n_arc - 1) / PANEL_RADIUS
        g = cylindrical_panel(PANEL_RADIUS, SPACING * (n_axial - 1), angle, n_arc, n_axial,
                              axis="z")
        edge = g.sets["arc1"]
        return g, g.sets["arc0"], edge, g.normals[edge[0]].copy(), n_arc
    raise ValueError(f"unknown shape {shape!r}, expected one of {SHAPES}")


def build(n: int, threads: int, shape: str = "plate", global_estimate: bool = False
          ) -> ExplicitSolver:
    nx, ny = GRIDS[n]
    g, clamped, loaded, direction, n_first = geometry(n, shape)
    model = model_from_geometry(g, THICKNESS, STEEL, source=f"{shape} {nx}x{ny}")
    del g  # as in a run: build_case keeps the model, not the geometry
    load = -1e-3 * STEEL.E * THICKNESS ** 3 * ny * SPACING / (nx * SPACING) ** 2
    conditions = [Support(clamped, ("clamped",)),
                  Force(loaded, tuple(load * direction), ramp(1e-4), distributed=True)]
    settings = ExplicitSettings(duration=1.0, threads=threads)
    solver = ExplicitSolver(model, conditions, settings, global_estimate=global_estimate)
    # start in motion everywhere (a smooth bending velocity and a small seeded random part), so
    # that the timed steps see a developed state: no particles at rest, no subnormal numbers
    # while a wave front spreads from the loaded edge, mixed signs in the viscosity test
    # (formed block by block: the peak-memory child measures a run's set-up, which has no such
    # temporaries; the same numbers as on all particles at once, the random stream included)
    rng = np.random.default_rng(12345)
    v = solver.state.v
    for a0 in range(0, model.n, START_BLOCK):
        a1 = min(model.n, a0 + START_BLOCK)
        s = np.arange(a0, a1) % n_first / (n_first - 1)  # 0 at the clamped edge, 1 at the loaded
        v[a0:a1] = 100.0 * (s ** 2)[:, None] * model.normals[a0:a1]  # bending, along the normals
        v[a0:a1] += 1.0 * rng.standard_normal((a1 - a0, 3))
    v[clamped] = 0.0
    release_freed_memory()  # the temporaries of this start, which a run does not make
    return solver


def timed_batch(solver: ExplicitSolver, threads: int, steps: int) -> float:
    """Wall time of ``steps`` steps on ``threads`` threads, seconds per step."""
    solver.threads = threads  # ExplicitSolver.step calls numba.set_num_threads(threads)
    t0 = time.perf_counter()
    solver.step(steps)
    return (time.perf_counter() - t0) / steps


def resident_bytes() -> int:
    """Current resident set size of this process (Linux /proc; else the peak so far)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return peak_resident_bytes()


def reset_peak_resident() -> bool:
    """Reset the peak resident set size to the current one (Linux >= 4.0); False if unable."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _proc_bytes(path: str, key: str):
    """The value of a 'key: N kB' line of a /proc file, in bytes (None if unavailable)."""
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return 1024 * int(line.split()[1])
    except OSError:
        pass
    return None


def peak_resident_bytes() -> int:
    """Peak resident set size of this process since start or since reset_peak_resident
    (VmHWM of /proc/self/status; else getrusage: kB on Linux, bytes on macOS)."""
    peak = _proc_bytes("/proc/self/status", "VmHWM")
    if peak is not None:
        return peak
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if sys.platform == "darwin" else int(peak) * 1024


def available_bytes() -> float:
    """Memory available to a new process (MemAvailable of /proc/meminfo), inf if unknown."""
    avail = _proc_bytes("/proc/meminfo", "MemAvailable")
    return math.inf if avail is None else float(avail)


def warm_large_model_paths(shape: str) -> None:
    """Build the tiny warm-up model the way plates of more than a few thousand particles are
    built: its neighbour lists by the compiled cell search (the tiny one takes SciPy's k-d tree,
    sphshell.neighbours.COMPILED_SEARCH_FROM) and its integration correction factorised (the
    tiny one is solved matrix-free, sphshell.model.MATRIX_FREE_ROWS). Loading the cell
    search's compiled kernels, and the first use of SuperLU and of the BLAS it calls (about
    2.6 MB), are fixed costs of the process like the other kernels: without this the measured
    set-up counted them (cell search: plate 2 500 1.94 kB per particle, 25 000 1.52; SuperLU:
    25 000 1.47 -> 1.57 kB). It runs before the usual warm-up, so that the heap the measured
    set-up starts from is the one the usual warm-up leaves (after it instead: the 2 500
    cylinder, which has no correction, 1.18 -> 1.53 kB per particle, allocator state alone)."""
    import sphshell.model as model_module
    import sphshell.neighbours as neighbours_module
    saved = model_module.MATRIX_FREE_ROWS, neighbours_module.COMPILED_SEARCH_FROM
    model_module.MATRIX_FREE_ROWS = 0
    neighbours_module.COMPILED_SEARCH_FROM = 0
    try:
        build(50, 1, shape)
    finally:
        model_module.MATRIX_FREE_ROWS, neighbours_module.COMPILED_SEARCH_FROM = saved


def peak_memory_child(n: int, thread_counts, shape: str = "plate") -> dict:
    """In this (fresh) process: peak memory of building and stepping the N-particle model."""
    # load the compiled kernels (those of the time-step estimate too) and the modules the
    # set-up imports, allocate the thread pool: a process's fixed cost, not a particle's. The
    # estimate runs on the measured build's thread count, whose force-pass variant it loads
    # (on 1 thread the 2-thread variant was loaded in the measured set-up: about 1.5 MB, 0.6
    # kB per particle of the cylinder at N = 2 500)
    warm_large_model_paths(shape)
    warm = build(50, thread_counts[-1], shape, global_estimate=True)
    for k in thread_counts:
        timed_batch(warm, k, 2)
    del warm
    reset_peak_resident()
    base = resident_bytes()
    # as a run sets up: with the global time-step estimate (its products allocate while the
    # model and the workspace are held); on all threads, which does not change the arrays
    solver = build(n, thread_counts[-1], shape, global_estimate=True)
    for k in thread_counts:
        timed_batch(solver, k, 3)
    peak = peak_resident_bytes()
    return {"n": n, "baseline_bytes": base, "peak_bytes": peak,
            "peak_bytes_per_particle": (peak - base) / solver.model.n}


def peak_memory(n: int, shape: str = "plate") -> float | None:
    """Peak bytes per particle of the N-particle model, measured in a fresh process."""
    cmd = [sys.executable, os.path.abspath(__file__), "--peak-memory", str(n), "--shape", shape]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)["peak_bytes_per_particle"]


def measure(n: int, thread_counts, target_s: float, repeats: int, min_steps: int,
            shape: str = "plate") -> dict:
    """Best time per step over ``repeats`` batches for each thread count.

    The batches of the thread counts alternate, so that a slow phase of a shared machine
    affects them alike; the minimum is the least disturbed estimate.
    """
    solver = build(n, thread_counts[0], shape)
    pairs = int(solver.model.neighbours.ptr[-1])
    # aim at target_s per timed batch with ~45 ns per pair per step on one thread
    steps = max(min_steps, int(target_s / (45e-9 * max(pairs, 1))))
    particles = solver.model.n  # the panel's grid can be a few particles short of n
    row = {"shape": shape, "n": n, "particles": particles, "pairs": pairs,
           "pairs_per_particle": pairs / particles, "steps": steps,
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
        row[f"particle_steps_per_s_{k}"] = particles / dt
        row[f"us_per_particle_step_{k}"] = 1e6 * dt / particles
    if not np.all(np.isfinite(solver.state.x)):
        raise RuntimeError(f"N = {n}: the {shape} blew up during the benchmark")
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tiny", action="store_true", help="only a tiny plate, a few steps")
    ap.add_argument("--large", action="store_true", help="add N = 250 000")
    ap.add_argument("--huge", action="store_true", help="add N = 250 000 and 1 000 000")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    ap.add_argument("--target", type=float, default=0.25, help="seconds per timed batch")
    ap.add_argument("--repeats", type=int, default=8, help="timed batches per thread count")
    ap.add_argument("--shapes", nargs="+", choices=SHAPES, default=list(SHAPES),
                    help="flat plates and/or cylindrical panels (default: both)")
    ap.add_argument("--peak-memory", type=int, metavar="N", help=argparse.SUPPRESS)
    ap.add_argument("--shape", choices=SHAPES, default="plate", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)

    nmax = numba.config.NUMBA_NUM_THREADS
    thread_counts = [1] + ([2] if nmax >= 2 else []) + ([nmax] if nmax > 2 else [])
    if a.peak_memory:  # child process of peak_memory()
        print(json.dumps(peak_memory_child(a.peak_memory, thread_counts, a.shape)))
        return None
    if a.tiny:
        sizes, target, repeats, min_steps = [50], 0.02, 2, 5
    else:
        sizes = [250, 2500, 25000] + ([250000] if a.large or a.huge else []) \
            + ([1000000] if a.huge else [])
        target, repeats, min_steps = a.target, a.repeats, 5
    skipped = [n for n in sizes if 2.0 * BYTES_PER_PARTICLE_GUESS * n > available_bytes()]
    sizes = [n for n in sizes if n not in skipped]
    rows = []
    for shape in a.shapes:
        for n in sizes:
            row = measure(n, thread_counts, target, repeats if n < 250000 else min(repeats, 4),
                          min_steps, shape)
            measured = not (a.tiny or a.no_memory) and n >= MEMORY_FROM
            row["peak_bytes_per_particle"] = peak_memory(n, shape) if measured else None
            rows.append(row)
    numba.set_num_threads(nmax)

    def summary(shape):
        rs = [r for r in rows if r["shape"] == shape]
        if not rs:
            return None
        ref = next((r for r in rs if r["n"] == 25000), rs[-1])
        return {
            "reference_n": ref["n"], "reference_shape": shape,
            "ns_per_pair_1thread": ref["ns_per_pair_1"],
            "ns_per_pair_all_threads": ref[f"ns_per_pair_{nmax}"],
            "speedup_2threads": (ref["s_per_step_1"] / ref["s_per_step_2"]) if nmax >= 2
            else None,
            "speedup_all_threads": ref["s_per_step_1"] / ref[f"s_per_step_{nmax}"],
            "peak_bytes_per_particle": ref["peak_bytes_per_particle"],
        }

    out = {
        **summary(a.shapes[0]),
        "curved": summary("cylinder") if a.shapes[0] != "cylinder" else None,
        "target_bytes_per_particle": TARGET_BYTES_PER_PARTICLE,
        "skipped_sizes": skipped,
        "threads_all": nmax,
        "thread_counts": thread_counts,
        "sizes": rows,
        "numba": numba.__version__, "numpy": np.__version__, "python": sys.version.split()[0],
        "machine": platform.processor() or platform.machine(),
        "cpu": cpu_description(),
    }
    if a.json:
        print(json.dumps(out, indent=2))
        return out
    print(f"explicit step cost, clamped flat plates and cylindrical panels; numba "
          f"{numba.__version__}, {nmax} thread(s) available; {cpu_line(out['cpu'])}")
    print(f"{'shape':>8} {'N':>8} {'pairs':>9} {'steps':>6} | {'ns/pair/step':>12} {'':>8} | "
          f"{'particle-steps/s':>16} {'':>9} | {'us/particle-step':>16} {'':>8} | {'speedup':>7}"
          f" | {'peak':>7} {'target':>7}")
    print(f"{'':>8} {'':>8} {'':>9} {'':>6} | {'1 thread':>12} {f'{nmax} thr':>8} | "
          f"{'1 thread':>16} {f'{nmax} thr':>9} | {'1 thread':>16} {f'{nmax} thr':>8} | {'':>7}"
          f" | {'kB/part':>7} {'kB/part':>7}")
    for r in rows:
        mem = r["peak_bytes_per_particle"]
        print(f"{r['shape']:>8} {r['n']:>8} {r['pairs']:>9} {r['steps']:>6} | "
              f"{r['ns_per_pair_1']:>12.1f} "
              f"{r[f'ns_per_pair_{nmax}']:>8.1f} | {r['particle_steps_per_s_1']:>16.3e} "
              f"{r[f'particle_steps_per_s_{nmax}']:>9.3e} | {r['us_per_particle_step_1']:>16.3f} "
              f"{r[f'us_per_particle_step_{nmax}']:>8.3f} | "
              f"{r['s_per_step_1'] / r[f's_per_step_{nmax}']:>7.2f} | "
              + (f"{mem / 1e3:>7.2f}" if mem is not None else f"{'-':>7}")
              + f" {TARGET_BYTES_PER_PARTICLE / 1e3:>7.2f}")
    for n in skipped:
        print(f"{n:>8} skipped: needs about {2 * BYTES_PER_PARTICLE_GUESS * n / 1e9:.1f} GB, "
              f"{available_bytes() / 1e9:.1f} GB available")
    return out


if __name__ == "__main__":
    main()
