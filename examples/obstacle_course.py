"""Shell verification problems that the method was not tuned for, in one table.

Runs the example case files of the thin strip rolled into a circle, the cantilever under an end
load, the Scordelis-Lo roof and
the pinched hemisphere (each with the gradient order its file sets, then with the other one),
and the hinged roof's snap-through, and prints each result against its closed form or its
literature and CalculiX references.

    python examples/obstacle_course.py            # about 2 minutes on 2 cores
    python examples/obstacle_course.py --quick    # coarser particles (about 20 s)

Reference values: the closed form of sphshell.verification.cantilever_end_rotation and the
elastica of sphshell.verification.cantilever_tip_load_elastica;
Belytschko et al. (1985) and MacNeal & Harder (1985) for the roof (0.3024 / 0.3086) and the
hemisphere (0.0924 / 0.094); CalculiX S8R converged values in examples/references/ (0.30192,
0.09372).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.runner import run_analysis
from sphshell.verification import cantilever_end_rotation, cantilever_tip_load_elastica

HERE = Path(__file__).resolve().parent


def _run(case: Path, replace: dict, tmp: Path, name: str):
    """History of the case file with the given text replacements (as a structured array)."""
    text = case.read_text()
    for old, new in replace.items():
        if old not in text:
            raise SystemExit(f"{case.name}: '{old}' not found")
        text = text.replace(old, new)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    summary = run_analysis(build_case(load_case(path), path), tmp / name, progress=False)
    if summary["status"] != "completed":
        raise SystemExit(f"{name}: {summary['status']} ({summary.get('message', '')})")
    return np.genfromtxt(tmp / name / "history.csv", delimiter=",", names=True)


def rollup(order: int, tmp: Path) -> list[str]:
    # the first-order model has a (perhaps spurious) negative eigenvalue at 330 degrees, where
    # Newton steps of 18 or 9 degrees fail (see the README): 3.6 degree steps for it
    step = 0.05 if order == 2 else 0.01
    h = _run(HERE / "cantilever_rollup.toml", {"gradient_order = 2": f"gradient_order = {order}",
                                               "initial_increment = 0.05":
                                               f"initial_increment = {step}"},
             tmp, f"rollup_{order}")
    theta = 2.0 * np.pi * h["time"][1:]
    ux, uz, M = cantilever_end_rotation(theta, 100.0, 12000.0 * 5.0 / 12.0)
    tip = np.hypot(h["tip_x"][1:] - ux, h["tip_z"][1:] - uz) / 100.0
    m = h["end_moment"][1:] / M
    return [f"rolled strip 41x3, order {order}", "tip off the circle, 0-2 pi (of L)",
            f"{np.max(tip) * 100:.2f} %", "0 (closed form)",
            f"end moment {m[0]:.4f} at {np.degrees(theta[0]):.1f} deg, {m[-1]:.4f} at 2 pi"]


def end_shear(order: int, tmp: Path) -> list[str]:
    h = _run(HERE / "cantilever_end_shear.toml", {"gradient_order = 2": f"gradient_order = {order}"},
             tmp, f"end_shear_{order}")
    L, EI, P = 10.0, 100.0, 4.0
    err = 0.0
    for lam, ux, uz in zip(h["time"][1:], h["tip_x"][1:], h["tip_z"][1:]):
        u, w, _ = cantilever_tip_load_elastica(lam * P, L, EI)
        err = max(err, float(np.hypot(ux - u, uz - w)) / L)
    u, w, _ = cantilever_tip_load_elastica(P, L, EI)
    return [f"cantilever end load 41x5, order {order}", "tip off the elastica, 0-P (of L)",
            f"{err * 100:.2f} %", f"elastica w = {w:.4f} at P",
            f"w {(h['tip_z'][-1] / w - 1) * 100:+.2f} % at P"]


def roof(order: int, size: tuple[int, int], tmp: Path) -> list[str]:
    h = _run(HERE / "scordelis_lo_roof.toml",
             {"gradient_order = 2": f"gradient_order = {order}", "n_arc = 41": f"n_arc = {size[0]}",
              "n_axial = 49": f"n_axial = {size[1]}"}, tmp, f"roof_{order}")
    w = float(h["free_edge_deflection"][-1])
    return [f"Scordelis-Lo roof {size[0]}x{size[1]}, order {order}", "free-edge deflection",
            f"{w:.4f}", "0.3024 / 0.3086; CalculiX 0.30192",
            f"{(w / 0.3024 - 1) * 100:+.1f} % / {(w / 0.30192 - 1) * 100:+.1f} % (CalculiX)"]


def hemisphere(order: int, size: tuple[int, int], tmp: Path) -> list[str]:
    h = _run(HERE / "pinched_hemisphere.toml",
             {"gradient_order = 2": f"gradient_order = {order}",
              "n_meridian = 25": f"n_meridian = {size[0]}", "n_circ = 128": f"n_circ = {size[1]}"},
             tmp, f"hemisphere_{order}")
    u = float(h["radial_displacement"][-1])
    return [f"pinched hemisphere {size[0]}x{size[1]}, order {order}", "displacement under load",
            f"{u:.4f}", "0.0924 / 0.094; CalculiX 0.09372",
            f"{(u / 0.0924 - 1) * 100:+.1f} % / {(u / 0.09372 - 1) * 100:+.1f} % (CalculiX)"]


def hinged_roof(size: int, tmp: Path) -> list[str]:
    """The snap-through's limit load by static arc length (quadratic gradients, its file)."""
    h = _run(HERE / "hinged_roof.toml", {"n_arc = 21": f"n_arc = {size}",
                                         "n_axial = 21": f"n_axial = {size}"}, tmp, "hinged")
    P = h["load"]
    peak = float(np.max(P[:len(P) // 2]))  # the sampled limit (summary.json interpolates it)
    return [f"hinged roof {size}x{size}, order 2", "limit load (sampled)", f"{peak:.1f} N",
            "CalculiX S8R 2216.1 N", f"{(peak / 2216.1 - 1) * 100:+.2f} %"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarser roof and hemisphere")
    a = ap.parse_args()
    roof_size = (21, 25) if a.quick else (41, 49)
    hemi_size = (13, 64) if a.quick else (25, 128)
    rows = []
    print("| problem | quantity | sphshell | reference | error |\n|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for order in (2, 1):
            rows.append(rollup(order, Path(tmp)))
            rows.append(end_shear(order, Path(tmp)))
            rows.append(roof(order, roof_size, Path(tmp)))
            rows.append(hemisphere(order, hemi_size, Path(tmp)))
            print(*(f"| {' | '.join(r)} |" for r in rows[-4:]), sep="\n", flush=True)
        print(f"| {' | '.join(hinged_roof(21 if a.quick else 31, Path(tmp)))} |", flush=True)


if __name__ == "__main__":
    main()
