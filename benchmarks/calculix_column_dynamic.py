"""The paper's Euler column loaded exactly as examples/euler_column.toml, solved by CalculiX's
implicit nonlinear dynamics: an independent FE answer to the explicit run's dynamic buckling.

The deck reuses benchmarks/calculix_column.py (S8R mesh, node numbering, clamped end edges, the
imperfection w(x) = w0 (1 - cos 2 pi x / L) / 2 written into the node coordinates) and adds:

* *DENSITY 7.85e-9 t/mm^3 and mass-proportional Rayleigh damping *DAMPING, ALPHA=1043, BETA=0
  (the case's 0.25 omega_1), or none with --alpha 0;
* *STEP, NLGEOM with *DYNAMIC, DIRECT (fixed increments, --dt, default 2e-5 s over 0.03 s;
  CalculiX's HHT integrator with its default alpha = -0.05, whose numerical dissipation is
  small beside the Rayleigh damping: undamped, the ringing decays at about 160 1/s);
* the loaded edge's x-displacement -60 mm times the quintic smooth step
  10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and acceleration at both ends), tabulated in an
  *AMPLITUDE of --points values;
* the x-reaction totals of both end edges, the mid-span and one loaded-edge displacement
  printed at every increment.

Written to examples/references/euler_column_calculix_S8R_100x5_dynamic_30ms.csv with
``--reference`` (columns: time, end shortening, compression at the loaded and at the fixed end,
mid-span deflection). The reference was computed with 100 x 5 elements and dt = 2e-5 s (1 500
increments, 916 s on one thread); dt = 4e-5 s moved the ringing by up to 2.9 % at 2-5 mm of
shortening and the peak by 0.1 %, and nothing beyond 30 mm.

    python benchmarks/calculix_column_dynamic.py [--nx 100 --ny 5] [--dt 2e-5] [--alpha 1043]
                                                 [--out DIR] [--reference]

Skipped (exit 0, a message) when ccx is not installed. Units mm, N, s, t.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import calculix_column as cc  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "examples" / "references" / "euler_column_calculix_S8R_100x5_dynamic_30ms.csv"
RHO = 7.85e-9  # t/mm^3
DURATION = 0.03  # s, the case's ramp and run
ALPHA = 1043.0  # 1/s, mass-proportional damping of examples/euler_column.toml
COLUMNS = ("time_s", "end_shortening_mm", "reaction_loaded_end_N", "reaction_fixed_end_N",
           "midspan_wz_mm")


def smooth_step(tau: float) -> float:
    """The quintic ramp of sphshell's smooth_step amplitude."""
    tau = min(max(tau, 0.0), 1.0)
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def amplitude_card(points: int) -> str:
    values = [f"{DURATION * k / (points - 1):.10g}, {smooth_step(k / (points - 1)):.12g}"
              for k in range(points)]
    lines = ["*AMPLITUDE, NAME=SMOOTH"]
    lines += [", ".join(values[i:i + 4]) for i in range(0, len(values), 4)]
    return "\n".join(lines) + "\n"


def dynamic_deck(nx: int, ny: int, dt: float, alpha: float, points: int = 1501) -> str:
    model = cc._model(nx, ny, cc.W0)
    material = f"*DENSITY\n{RHO:g}\n" + (f"*DAMPING, ALPHA={alpha:g}, BETA=0\n" if alpha else "")
    elastic = f"*ELASTIC\n{cc.E:g}, {cc.NU:g}\n"
    assert elastic in model
    model = model.replace(elastic, elastic + material)
    one = cc.node_id(2 * nx, 0, nx)  # a node of the loaded edge: its u_x is the shortening
    step = ("*STEP, NLGEOM, INC=1000000\n*DYNAMIC, DIRECT\n"
            f"{dt:g}, {DURATION:g}\n" + cc._supports()
            + f"*BOUNDARY, AMPLITUDE=SMOOTH\nLOADED, 1, 1, {-cc.SHORTENING:g}\n"
            + "*NODE PRINT, NSET=LOADED, TOTALS=ONLY\nRF\n"
            + "*NODE PRINT, NSET=FIXED, TOTALS=ONLY\nRF\n"
            + "*NODE PRINT, NSET=MIDSPAN\nU\n"
            + "*NODE PRINT, NSET=LOADEDONE\nU\n*END STEP\n")
    return model + f"*NSET, NSET=LOADEDONE\n{one}\n" + amplitude_card(points) + step


def parse_history(dat: str) -> list[tuple]:
    """(time, shortening, loaded-end compression, fixed-end compression, mid-span w) rows."""
    def totals(name):
        return [(t, rows[0][0]) for t, rows in
                cc._blocks(dat, f"total force (fx,fy,fz) for set {name}") if rows]

    def disp(name):
        return [(t, rows[0][1:4]) for t, rows in
                cc._blocks(dat, f"displacements (vx,vy,vz) for set {name}") if rows]

    loaded, fixed = totals("LOADED"), totals("FIXED")
    mid, edge = disp("MIDSPAN"), disp("LOADEDONE")
    n = min(len(loaded), len(fixed), len(mid), len(edge))
    # the support pushes the loaded end towards -x and the fixed end towards +x
    return [(loaded[k][0], -edge[k][1][0], -loaded[k][1], fixed[k][1], mid[k][1][2])
            for k in range(n)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=100)
    ap.add_argument("--ny", type=int, default=5)
    ap.add_argument("--dt", type=float, default=2e-5)
    ap.add_argument("--alpha", type=float, default=ALPHA)
    ap.add_argument("--points", type=int, default=1501, help="values of the tabulated ramp")
    ap.add_argument("--out", type=Path, default=Path("results/calculix_column_dynamic"))
    ap.add_argument("--reference", action="store_true", help=f"also write {REFERENCE.name}")
    a = ap.parse_args(argv)
    if cc.ccx_available() is None:
        print("ccx not found (Debian: apt-get install calculix-ccx): skipped")
        return 0
    a.out.mkdir(parents=True, exist_ok=True)
    wall, dat = cc.run_ccx(dynamic_deck(a.nx, a.ny, a.dt, a.alpha, a.points), a.out, "dynamic",
                           timeout=6 * 3600)
    rows = parse_history(dat)
    targets = [a.out / "history.csv"] + ([REFERENCE] if a.reference else [])
    for path in targets:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS)
            w.writerows([f"{v:.7e}" for v in r] for r in rows)
    peak = max(rows, key=lambda r: r[2])
    print(json.dumps({"mesh": f"{a.nx}x{a.ny}", "dt": a.dt, "alpha": a.alpha, "wall_s": wall,
                      "increments": len(rows), "peak_force_N": peak[2],
                      "peak_at_shortening_mm": peak[1]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
