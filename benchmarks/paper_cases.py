"""End-to-end cost of the paper's two cases, and static versus explicit (issue 4/5 b, d), and
the Euler column in CalculiX where ccx is installed (item e, benchmarks/calculix_column.py).

Each measurement runs in a fresh Python process so that JIT compilation is counted: once with
the Numba cache emptied (cold) and once with it warm. Prints a table; --json writes one object.

    python benchmarks/paper_cases.py [--json] [--skip-cold] [--arch-ladder [--arch-sizes 5x47 ... 17x185]]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, also when imported
from calculix_column import calculix_row, format_row  # noqa: E402
from sphshell_runs import cpu_description, cpu_line, run_with_summary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CASES = {
    "euler_column (explicit, 50x5, 30 ms)": ROOT / "examples" / "euler_column.toml",
    "semicircular_arch (explicit, 5x47, 3 ms)": ROOT / "examples" / "semicircular_arch.toml",
    "semicircular_arch (static arc length, 5x47)":
        ROOT / "examples" / "semicircular_arch_static.toml",
}


def clear_numba_cache():
    for p in (ROOT / "src" / "sphshell").rglob("__pycache__"):
        for f in list(p.glob("*.nbi")) + list(p.glob("*.nbc")):
            f.unlink()


def run(case: Path):
    """(end-to-end wall time, the solver's own wall time) of one run in a fresh process."""
    wall, summary = run_with_summary(case)
    return wall, summary.get("wall_time_s")


ARCH_LADDER = ("5x47", "9x93", "13x139")


def static_variant(case: Path, directory: Path) -> Path:
    """The case file with ``analysis = "static"`` added after its name (amplitudes ignored)."""
    lines = case.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("name = "))
    lines[i] = lines[i][:-1] + '_static"'
    lines.insert(i + 1, 'analysis = "static"')
    out = directory / (case.stem + "_static.toml")
    out.write_text("\n".join(lines) + "\n")
    return out


def arch_ladder(sizes=ARCH_LADDER):
    """Static arc length against the quasi-static (30 ms) explicit run of the same arch model:
    wall times (end to end, compile cache warm) and limit loads, per resolution."""
    rows = []
    folder = ROOT / "examples" / "semicircular_arch"
    with tempfile.TemporaryDirectory() as tmp:
        # untimed runs of the smallest ladder model first: the cold runs above empty the compile
        # cache case by case, and the last of them (static) does not compile the explicit
        # kernels, so the ladder's first explicit run compiled them all (5 x 47: 19.7 s, not 9.3)
        run_with_summary(folder / f"arch_{ARCH_LADDER[0]}_30ms.toml")
        run_with_summary(static_variant(folder / f"arch_{ARCH_LADDER[0]}.toml", Path(tmp)))
        for size in sizes:
            ex_wall, ex = run_with_summary(folder / f"arch_{size}_30ms.toml")
            st_wall, st = run_with_summary(static_variant(folder / f"arch_{size}.toml",
                                                          Path(tmp)))
            rows.append({"model": size, "explicit_30ms_s": ex_wall, "static_s": st_wall,
                         "ratio": st_wall / ex_wall,
                         "explicit_solver_s": ex.get("wall_time_s"),
                         "static_solver_s": st.get("wall_time_s"),
                         "solver_ratio": st["wall_time_s"] / ex["wall_time_s"],
                         "explicit_limit_load": ex.get("limit_load", {}).get("value"),
                         "static_limit_load": st.get("limit_load", {}).get("value")})
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--skip-cold", action="store_true")
    ap.add_argument("--arch-ladder", action="store_true",
                    help="static vs 30 ms explicit arch at 5x47, 9x93, 13x139 (~4 min)")
    ap.add_argument("--arch-sizes", nargs="+", default=list(ARCH_LADDER),
                    help="the ladder's models (examples/semicircular_arch/arch_<size>.toml and "
                         "_30ms.toml), e.g. 17x185 (~4 min more)")
    a = ap.parse_args()
    rows = {}
    for name, case in CASES.items():
        cold = None
        if not a.skip_cold:
            clear_numba_cache()
            cold = run(case)
        warm = run(case)
        rows[name] = {"cold_total_s": cold[0] if cold else None, "warm_total_s": warm[0],
                      "solver_s": warm[1], "compile_and_setup_s": (cold[0] - warm[0]) if cold
                      else None}
    ex = rows["semicircular_arch (explicit, 5x47, 3 ms)"]["warm_total_s"]
    st = rows["semicircular_arch (static arc length, 5x47)"]["warm_total_s"]
    ccx = calculix_row({"wall_s": rows[next(iter(CASES))]["warm_total_s"]})  # None: no ccx
    result = {"cases": rows, "arch_static_over_explicit": st / ex, "calculix_column": ccx,
              "cpu": cpu_description()}
    if a.arch_ladder:
        result["arch_static_vs_quasistatic_explicit"] = arch_ladder(tuple(a.arch_sizes))
    if a.json:
        print(json.dumps(result, indent=2))
        return
    print(cpu_line(result["cpu"]))
    print(f"{'case':48s} {'cold (s)':>9s} {'warm (s)':>9s} {'solver (s)':>10s}")
    for name, r in rows.items():
        cold = f"{r['cold_total_s']:9.1f}" if r["cold_total_s"] else f"{'-':>9s}"
        print(f"{name:48s} {cold} {r['warm_total_s']:9.1f} {r['solver_s']:10.1f}")
    print(f"static / explicit (3 ms) wall time, arch 5x47: {st / ex:.2f} (target <= 0.1)")
    for r in result.get("arch_static_vs_quasistatic_explicit", []):
        print(f"arch {r['model']:>7s}: static {r['static_s']:7.1f} s, explicit 30 ms "
              f"{r['explicit_30ms_s']:7.1f} s, ratio {r['ratio']:.3f} (target <= 0.1; solvers "
              f"alone {r['static_solver_s']:.1f} / {r['explicit_solver_s']:.1f} s, "
              f"{r['solver_ratio']:.3f}); limit loads {r['static_limit_load']:.0f} / "
              f"{r['explicit_limit_load']:.0f} N")
    print(format_row(ccx) if ccx else "ccx (CalculiX) not installed: CalculiX row skipped")


if __name__ == "__main__":
    main()
