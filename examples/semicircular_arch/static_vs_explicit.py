"""The arch's static (arc-length) and explicit (30 ms, quasi-static) paths in one plot, with
the elastica and CalculiX references, and their wall times (issue 3/5).

    python examples/semicircular_arch/static_vs_explicit.py [--out results/arch_static_vs_explicit]
"""

import argparse
import time
from pathlib import Path

import numpy as np

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.results import read_history
from sphshell.runner import run_analysis
from sphshell.verification import semicircular_arch_path

HERE = Path(__file__).resolve().parent
CASES = {"explicit, 30 ms": HERE / "arch_5x47_mesh_30ms.toml",
         "static, arc length": HERE.parent / "semicircular_arch_static.toml"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("results/arch_static_vs_explicit"))
    a = ap.parse_args()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    E, nu, b, h, R = 210000.0, 0.3, 20.0, 5.0, 100.0
    v, P = semicircular_arch_path(R, E * b * h ** 3 / 12, E * b * h,
                                  5 / 6 * E / (2 * (1 + nu)) * b * h, v_max=100.0)
    ax.plot(v, P / 1e3, "k--", label="elastica (extension + shear)")
    ref = HERE.parent / "references" / "semicircular_arch_calculix_S8R_10x96.csv"
    c = np.loadtxt(ref, delimiter=",", skiprows=1)
    ax.plot(c[:, 0], c[:, 1] / 1e3, "g:", label="CalculiX S8R 10x96")
    for label, path in CASES.items():
        out = a.out / path.stem
        t0 = time.perf_counter()
        s = run_analysis(build_case(load_case(path), path), out, progress=False)
        wall = time.perf_counter() - t0
        header, d = read_history(out / "history.csv")
        x, y = d[:, header.index("crown_displacement")], d[:, header.index("crown_load")]
        lim = s.get("limit_load", {}).get("value")
        print(f"{label:20s} wall {wall:6.1f} s   limit load {lim:.1f} N")
        ax.plot(x, y / 1e3, label=f"sphshell 5x47 {label} ({wall:.0f} s)")
    ax.set_xlabel("crown displacement (mm)")
    ax.set_ylabel("crown load (kN)")
    ax.legend()
    ax.set_title("Semicircular arch, b = 20 mm")
    fig.tight_layout()
    a.out.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out / "static_vs_explicit.png", dpi=120)
    print(f"wrote {a.out / 'static_vs_explicit.png'}")


if __name__ == "__main__":
    main()
