"""Euler column of Lin et al. (2013), Sec. 5.1: post-buckling of a clamped strip.

Runs the explicit SPH shell analysis, prints the critical load against 4 pi^2 EI/L^2 and the
post-buckling path against the clamped elastica and against the extensible, shear-deformable
(Reissner) beam, and writes a CSV and a PNG plot.

    python examples/euler_column.py [--nx 50 --ny 5] [--out results/euler_column]
    python examples/euler_column.py --convergence     # 25x3, 50x5, 100x10
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sphshell.cases import COLUMN_FIELDS, ColumnCase, column_history, euler_column
from sphshell.verification import (clamped_column_path, clamped_elastica_load_ratio,
                                   critical_load_from_postbuckling, timoshenko_critical_load)

HERE = Path(__file__).resolve().parent
CHECK_SHORTENINGS = (2, 5, 10, 20, 30, 40, 50, 60)


def run(case: ColumnCase, out: Path, quiet=False) -> dict:
    t0 = time.perf_counter()
    solver = euler_column(case)
    rows, monitor = column_history(solver, case)
    ts = solver.time_step
    if not quiet:
        print(f"{case.nx} x {case.ny} particles, dt = {ts.dt:.3e} s (safety {ts.safety_factor}, "
              f"{ts.estimate} estimate; limits: membrane {ts.membrane:.3e}, shear "
              f"{ts.shear:.3e}, rotation {ts.rotation:.3e}, global {ts.global_estimate:.3e}), "
              f"{solver.nsteps} steps, {solver.threads} thread(s)")
    wall = solver.run(monitor)
    total = time.perf_counter() - t0
    r = np.array(rows)
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(out / f"history_{case.nx}x{case.ny}.csv", r, delimiter=",",
               header=",".join(COLUMN_FIELDS), comments="")
    D, P, w = r[:, 1], r[:, 2], r[:, 3]
    Pe = case.euler_load
    G = case.material.G
    Pt = timoshenko_critical_load(Pe, case.material.shear_factor * G * case.width * case.thickness)
    Pc, npts = critical_load_from_postbuckling(w, P, case.length, case.imperfection)
    # the same fit to the fixed-end reaction, which does not carry the damping drag on the
    # axial motion (the loaded end does: alpha m v / 2, about 150 N at mid-ramp)
    Pc_fixed, _ = critical_load_from_postbuckling(w, r[:, 12], case.length, case.imperfection)
    path = []
    rows = [int(np.argmin(np.abs(D - d))) for d in CHECK_SHORTENINGS]
    beams = reissner_beam(case, D[rows])  # one solve for all the check points
    for i, beam in zip(rows, beams):
        ref = Pe * float(clamped_elastica_load_ratio(D[i] / case.length))
        path.append({"end_shortening": float(D[i]), "axial_force": float(P[i]),
                     "elastica": ref, "error": float(P[i] / ref - 1),
                     "reissner_beam": float(beam), "error_reissner_beam": float(P[i] / beam - 1)})
    late = D >= 2.0
    ref_all = Pe * clamped_elastica_load_ratio(D[late] / case.length)
    res = {
        "particles": f"{case.nx}x{case.ny}", "critical_load": Pc, "euler_load": Pe,
        "critical_load_error": Pc / Pe - 1, "critical_load_fixed_end": Pc_fixed,
        "critical_load_fixed_end_error": Pc_fixed / Pe - 1, "timoshenko_load": Pt,
        "max_path_error_2_to_60mm": float(np.max(np.abs(P[late] / ref_all - 1))),
        "path": path, "energy_balance_error_max": float(np.max(np.abs(r[:, 11])) / np.max(np.abs(r[:, 7]))),
        "kinetic_to_internal_max_after_2mm": float(np.max(r[late, 6] / r[late, 4])),
        "damping_over_work": float(r[-1, 9] / r[-1, 7]),
        "hourglass_over_internal": float(r[-1, 5] / r[-1, 4]),
        "steps": solver.nsteps, "dt": ts.dt, "wall_time_run": wall, "wall_time_total": total,
    }
    (out / f"summary_{case.nx}x{case.ny}.json").write_text(json.dumps(res, indent=2))
    if not quiet:
        print(f"critical load (elastica fit of the post-buckling branch, {npts} points): "
              f"{Pc:.1f} N   analytic 4 pi^2 EI/L^2 = {Pe:.1f} N   error {100 * (Pc / Pe - 1):+.2f} %"
              f"   (Timoshenko, shear-corrected: {Pt:.1f} N)")
        print(f"  the same fit to the fixed-end reaction (no damping drag): {Pc_fixed:.1f} N, "
              f"error {100 * (Pc_fixed / Pe - 1):+.2f} %")
        print(" end shortening   axial force   elastica    error   Reissner beam   error")
        for p in path:
            print(f"   {p['end_shortening']:7.2f} mm   {p['axial_force']:9.1f} N  {p['elastica']:9.1f} N"
                  f"  {100 * p['error']:+6.2f} %   {p['reissner_beam']:9.1f} N  "
                  f"{100 * p['error_reissner_beam']:+6.2f} %")
        print(f"max |error| vs elastica for 2 <= D <= 60 mm: {100 * res['max_path_error_2_to_60mm']:.2f} %;"
              f" energy balance error <= {100 * res['energy_balance_error_max']:.3f} %;"
              f" max KE/IE after 2 mm {res['kinetic_to_internal_max_after_2mm']:.2e};"
              f" damping dissipation / work {100 * res['damping_over_work']:.2f} %")
        print(f"wall time {total:.1f} s ({wall:.1f} s stepping)")
    return res


def reissner_beam(case: ColumnCase, shortening):
    """Axial force of the column as an extensible, shear-deformable (Reissner) beam."""
    m = case.material
    A = case.width * case.thickness
    return clamped_column_path(case.length, m.E * case.inertia, EA=m.E * A,
                               kGA=m.shear_factor * m.G * A, shortening=shortening)["load"]


def plot(out: Path, cases, case: ColumnCase):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    Dg = np.linspace(0, case.shortening, 300)
    ax.plot(Dg, case.euler_load * clamped_elastica_load_ratio(Dg / case.length) / 1e3, "k--",
            label="elastica (exact, inextensible)")
    Db = np.linspace(1.0, case.shortening, 60)
    ax.plot(Db, reissner_beam(case, Db) / 1e3, "k-", lw=0.8,
            label="Reissner beam (extensible, shear-deformable)")
    ref = HERE / "references" / "euler_column_calculix_S8R_100x5.csv"
    if ref.exists():
        c = np.loadtxt(ref, delimiter=",", skiprows=1)
        ax.plot(c[:, 0], c[:, 1] / 1e3, "g:", label="CalculiX S8R 100x5 (static)")
    dyn = HERE / "references" / "euler_column_calculix_S8R_100x5_dynamic_30ms.csv"
    if dyn.exists() and case.duration == 0.03:
        c = np.loadtxt(dyn, delimiter=",", skiprows=1)
        ax.plot(c[:, 1], c[:, 2] / 1e3, "--", color="C3", lw=0.9, zorder=3,
                label="CalculiX S8R 100x5 (dynamic, 30 ms, same damping)")
    for c in cases:
        r = np.loadtxt(out / f"history_{c.nx}x{c.ny}.csv", delimiter=",", skiprows=1)
        ax.plot(r[:, 1], r[:, 2] / 1e3, label=f"sphshell {c.nx}x{c.ny} (explicit)")
    ax.axhline(case.euler_load / 1e3, color="gray", lw=0.5)
    ax.set_xlabel("end shortening (mm)")
    ax.set_ylabel("axial force (kN)")
    ax.set_ylim(0, 35)
    ax.legend()
    ax.set_title("Clamped Euler column, Lin et al. 2013 Sec. 5.1")
    fig.tight_layout()
    fig.savefig(out / "load_displacement.png", dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=50)
    ap.add_argument("--ny", type=int, default=5)
    ap.add_argument("--duration", type=float, default=0.03)
    ap.add_argument("--convergence", action="store_true")
    ap.add_argument("--gradient-order", type=int, default=None, choices=(1, 2))
    ap.add_argument("--out", type=Path, default=Path("results/euler_column"))
    a = ap.parse_args()
    sizes = [(25, 3), (50, 5), (100, 10)] if a.convergence else [(a.nx, a.ny)]
    extra = {} if a.gradient_order is None else {"gradient_order": a.gradient_order}
    cases = [ColumnCase(nx=nx, ny=ny, duration=a.duration, **extra) for nx, ny in sizes]
    results = [run(c, a.out) for c in cases]
    if a.convergence:
        print("\nconvergence:  particles  critical-load error  max path error (2-60 mm)")
        for r in results:
            print(f"              {r['particles']:>8}  {100 * r['critical_load_error']:+8.2f} %"
                  f"   {100 * r['max_path_error_2_to_60mm']:8.2f} %")
    plot(a.out, cases, cases[0])
    print(f"wrote {a.out}/history_*.csv, summary_*.json, load_displacement.png")


if __name__ == "__main__":
    main()
