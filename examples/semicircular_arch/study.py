"""Run the semicircular-arch cases and tabulate the limit loads against the references.

    NUMBA_NUM_THREADS=1 python examples/semicircular_arch/study.py            # all cases
    NUMBA_NUM_THREADS=1 python examples/semicircular_arch/study.py arch_9x93  # some of them
    python examples/semicircular_arch/study.py --table                        # no runs

Each case file is built as ``sphshell run`` builds it (load_case + build_case) and integrated by
the same ExplicitSolver; the history rows (the case's own history requests) are written to
results/semicircular_arch/<stem>/history.csv, the energies to <stem>/study.json.

Why not ``sphshell run`` itself: its divergence check (relative energy balance above 5 % after
step 100, or kinetic energy above 10 x the work done) looks at the first few hundred steps,
when the crown has moved by micrometres and the external work is a few thousandths of N mm,
while the default normal filter (Eq. 26) already rotates the directors near the clamped ends
towards their neighbours' average (not the reference normal on a curved shell) and so puts
about 0.1 - 3 N mm into the model. At the paper's 3 ms the work grows fast enough and the check
passes; at 30 ms it can stop the run depending on where the history samples fall (it stopped
17 x 185 at 30 ms). The integration is the same, so where ``sphshell run`` completes it gives
the same history (checked for the 5 x 47 case: the same limit load to all printed digits).

Limit load: the first crown load that is the largest within +-10 mm of crown displacement
around it and is followed by a drop of more than 2 % (see path_limit_load): the limit point of
the crown-load / crown-displacement curve.
Not the summary.json ``limit_load`` of ``sphshell run``: sphshell.results.limit_load takes the
maximum before the load *first* falls 2 % below its running maximum, and at 3 ms the crown
reaction wiggles by a few per cent in the first 0.2 ms (the inertia of the suddenly accelerated
crown), so that rule stops at 0.1 - 0.2 mm of crown displacement.

Writes results/semicircular_arch/study.csv and load_displacement.png (all the curves with the
elastica and the CalculiX reference).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.explicit import ExplicitSolver
from sphshell.results import HistoryWriter, evaluate_history, history_columns, read_history
from sphshell.runner import history_requests
from sphshell.verification import semicircular_arch_limit_load, semicircular_arch_path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
OUT = ROOT / "results" / "semicircular_arch"
CALCULIX = HERE.parent / "references" / "semicircular_arch_calculix_S8R_10x96.csv"

E, NU, R, H = 210000.0, 0.3, 100.0, 5.0
CASES = {  # stem: (case file, width)
    "arch_5x47_mesh": (HERE.parent / "semicircular_arch.toml", 20.0),
    "arch_5x47_mesh_30ms": (HERE / "arch_5x47_mesh_30ms.toml", 20.0),
    "arch_b10_5x47": (HERE / "arch_b10_5x47.toml", 10.0),
    "arch_b10_5x47_30ms": (HERE / "arch_b10_5x47_30ms.toml", 10.0),
    **{f"arch_{n}": (HERE / f"arch_{n}.toml", 20.0) for n in ("5x47", "9x93", "13x139", "17x185")},
    **{f"arch_{n}_30ms": (HERE / f"arch_{n}_30ms.toml", 20.0)
       for n in ("5x47", "9x93", "13x139", "17x185")},
}


def section(b: float, h: float = H):
    """EI, EA, kGA of a b x h rectangle (k = 5/6)."""
    G = E / (2 * (1 + NU))
    return E * b * h ** 3 / 12, E * b * h, 5 / 6 * G * b * h


def elastica_limit(b: float):
    return semicircular_arch_limit_load(R, *section(b))


def path_limit_load(displacement, load, drop: float = 0.02, window: float = 10.0):
    """(P_limit, displacement there, row index) of the first limit point, or None.

    The first row whose load is the largest within +-``window`` (mm) of crown displacement
    around it and after which the load falls more than ``drop`` below it. The window skips the
    few-per-cent wiggles of the crown reaction in the first 0.2 ms of a 3 ms run; taking the
    first such peak (not the global maximum) keeps a later breakdown of the run out of it.
    """
    D, P = np.asarray(displacement, float), np.asarray(load, float)
    for i in range(len(P)):
        near = np.abs(D - D[i]) <= window
        if P[i] > 0 and P[i] >= P[near].max() and np.any(P[i:] < (1 - drop) * P[i]):
            return float(P[i]), float(D[i]), i
    return None


def run(file: Path, out: Path) -> dict:
    """Build and integrate a case file; history.csv and study.json in ``out``."""
    built = build_case(load_case(file), file)
    requests = history_requests(built.case)
    out.mkdir(parents=True, exist_ok=True)
    hist = HistoryWriter(out / "history.csv", history_columns(requests))
    solver = ExplicitSolver(built.model, built.conditions, built.settings)
    t0 = time.perf_counter()
    solver.run(lambda sv: hist.append(sv.state.t, evaluate_history(sv, requests, built.sets)))
    wall = time.perf_counter() - t0
    hist.close()
    e = solver.energies
    info = {"case": built.case.name, "file": str(file), "particles": built.model.n,
            "steps": solver.step_count, "dt": solver.time_step.dt, "wall_s": wall,
            "threads": solver.threads, "energies": e.as_dict(),
            "energy_balance_error": e.relative_balance_error}
    (out / "study.json").write_text(json.dumps(info, indent=2, default=float))
    return info


def analyse(out: Path) -> dict:
    header, data = read_history(out / "history.csv")
    col = {n: k for k, n in enumerate(header)}
    D, P = data[:, col["crown_displacement"]], data[:, col["crown_load"]]
    s = json.loads((out / "study.json").read_text())
    lim = path_limit_load(D, P)
    ke, ie = data[:, col["energy_kinetic"]], data[:, col["energy_internal"]]
    late = ie > 0.01 * ie.max()  # as sphshell's kinetic_to_internal_max
    e = s["energies"]
    return {"particles": s["particles"], "steps": s["steps"], "wall_s": s["wall_s"],
            "P_limit": lim[0] if lim else float("nan"),
            "d_limit": lim[1] if lim else float("nan"),
            "ke_ie_at_limit": float(ke[lim[2]] / ie[lim[2]]) if lim else float("nan"),
            "ke_ie_max": float(np.max(ke[late] / ie[late])),
            "balance_error": s["energy_balance_error"],
            "hourglass_over_work": e["hourglass"] / e["external_work"],
            "filter_over_work": e["filter_dissipation"] / e["external_work"],
            "lateral_max": float(np.max(np.abs(data[:, col["crown_lateral"]])))}


def plot(results: dict):
    """Crown load against crown displacement, b = 20 mm: 3 ms runs left, 30 ms runs right."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    d, p = semicircular_arch_path(R, *section(20.0), n=111, v_max=110.0)
    ref = np.loadtxt(CALCULIX, delimiter=",", skiprows=1)
    for ax, title, slow in ((axes[0], "loading over 3 ms (the paper's)", False),
                            (axes[1], "loading over 30 ms", True)):
        ax.plot(d, p / 1e3, "k--", lw=1.2, label="elastica with extension and shear")
        ax.plot(ref[:, 0], ref[:, 1] / 1e3, "k:", lw=1.5, label="CalculiX S8R 10 x 96")
        for stem, row in results.items():
            if row["width"] != 20.0 or stem.endswith("_30ms") != slow:
                continue
            header, data = read_history(OUT / stem / "history.csv")
            col = {n: k for k, n in enumerate(header)}
            ax.plot(data[:, col["crown_displacement"]], data[:, col["crown_load"]] / 1e3,
                    lw=1, label=f"sphshell {stem.removeprefix('arch_')}")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("crown displacement (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("crown load (kN)")
    fig.suptitle("Clamped semicircular arch, R = 100, h = 5, b = 20 mm", fontsize=11)
    fig.tight_layout()
    fig.savefig(OUT / "load_displacement.png", dpi=120)
    plt.close(fig)


KEYS = ["case", "width", "particles", "steps", "wall_s", "P_limit", "d_limit", "elastica",
        "elastica_d", "vs_elastica", "ke_ie_at_limit", "ke_ie_max", "balance_error",
        "hourglass_over_work", "filter_over_work", "lateral_max"]


def main(argv) -> int:
    table_only = "--table" in argv
    stems = [a for a in argv if a != "--table"] or list(CASES)
    OUT.mkdir(parents=True, exist_ok=True)
    results = {}
    for stem in stems:
        file, b = CASES[stem]
        out = OUT / stem
        if not table_only:
            run(file, out)
        elif not (out / "study.json").is_file():
            continue
        row = analyse(out)
        P_ref, d_ref = elastica_limit(b)
        row.update(case=stem, width=b, elastica=P_ref, elastica_d=d_ref,
                   vs_elastica=row["P_limit"] / P_ref - 1)
        results[stem] = row
        print(f"{stem:20s} n={row['particles']:5d} P_lim={row['P_limit']:9.1f} N at "
              f"{row['d_limit']:6.2f} mm ({100 * row['vs_elastica']:+.2f} % vs elastica "
              f"{P_ref:.1f} N), KE/IE at limit {row['ke_ie_at_limit']:.4f}, max "
              f"{row['ke_ie_max']:.3f}, balance {row['balance_error']:.1e}, hourglass/work "
              f"{100 * row['hourglass_over_work']:.2f} %, max |crown ux| "
              f"{row['lateral_max']:.1e} mm, wall {row['wall_s']:.0f} s", flush=True)
    name = "study.csv" if len(results) == len(CASES) else f"study_{'_'.join(results)}.csv"
    with open(OUT / name, "w", newline="") as fh:
        w = csv.DictWriter(fh, KEYS)
        w.writeheader()
        for r in results.values():
            w.writerow({k: r[k] for k in KEYS})
    plot(results)
    print(f"wrote {OUT / name} and {OUT / 'load_displacement.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
