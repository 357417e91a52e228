"""The pinched hemisphere with an 18 deg hole under LARGE radial loads, solved by CalculiX: the FE
reference of examples/references/hemisphere_nonlinear_calculix.csv (geometrically nonlinear).

Benchmark "hemispherical shell subjected to alternating radial forces" of Sze, Liu & Lo (2004,
Finite Elem. Anal. Des. 40, "Popular benchmark problems for geometric nonlinear analysis of
shells"), the nonlinear version of MacNeal & Harder's linear test (the linear one is
benchmarks/calculix_pinched_hemisphere.py): mid-surface radius R = 10, polar angle 18..90 deg
from the pole (+z), t = 0.04, E = 6.825e7, nu = 0.3 (consistent units); the hole edge and the
equator (z = 0) free; four radial point loads P on the equator, outward along +x at (R, 0, 0)
and -x at (-R, 0, 0), inward at (0, +-R, 0).

Load convention: P is the force at EACH of the four load points of the FULL hemisphere, from 0
to P_MAX = 400. The quarter model (0 <= azimuth <= 90 deg) carries P / 2 at its two load points,
which lie on its symmetry planes (the linear benchmark's load 2 on the full hemisphere is the
familiar 1 on the quarter, radial displacement 0.094). Outputs: u_outward = u_x at (R, 0, 0) and
u_inward = -u_y at (0, R, 0).

Model: quarter, n x n S8R (n along the meridian, n around 90 deg), nodes on the exact sphere,
exact radial normals (*NORMAL). Symmetry planes y = 0 (DOFs 2, 6) and x = 0 (DOFs 1, 6): CalculiX
projects the DOF-6 axis onto the shell's tangent plane, which keeps the fibre in the plane and
leaves the bending rotation free (translation alone is too flexible, see the linear script).
u_z = 0 at the hole-edge node in y = 0 holds the last rigid mode (the loads have no z part, so
it carries no reaction). --model full: the whole hemisphere, n x 4n elements, held by point
constraints only (u_y = 0 at the hole-edge and equator nodes at 0 and 180 deg, u_x = 0 at 90 and
270 deg, u_z = 0 at the hole-edge node at 0 deg), all satisfied by the doubly symmetric
solution: a check of the symmetry conditions under large rotations.

Solution: *STEP, NLGEOM with *STATIC load control, automatic incrementation (first increment
INC0 of the step, at most INC_MAX), *CLOAD of fixed direction ramped linearly to P_MAX. The
load-point displacements are printed at TIME POINTS (P = 1, 2, 5, then every 10 to 400), which
the incrementation is made to hit exactly: no interpolation. The path has no limit point to 400.

    python benchmarks/calculix_hemisphere_nonlinear.py [--mesh 8 16 32] [--model quarter]
        [--inc0 0.0025] [--inc-max 0.025] [--threads 1] [--csv PATH] [--reference] [--keep DIR]

--csv writes the last mesh's path (P,u_outward,u_inward, then a '#' comment line); --reference
writes examples/references/hemisphere_nonlinear_calculix.csv at the P of REFERENCE_AT. The
reference: python benchmarks/calculix_hemisphere_nonlinear.py --mesh 48 --reference (52
increments, 531 s on one thread, a shared 2-core machine).

Results (S8R quarter; uo outward, ui inward; stiffness = u / P at P = 1):
   mesh    uo(100)  ui(100)  uo(200)  ui(200)  uo(400)  ui(400)  uo/P     ui/P    wall(s)
   8x8     2.5424   3.7542   3.2881   5.6533   3.8695   7.5866   0.04642  0.04669     7
   16x16   2.5955   3.8055   3.4007   5.8577   4.0482   8.0915   0.04670  0.04696    47
   32x32   2.5980   3.8063   3.4085   5.8668   4.0742   8.1516   0.04672  0.04698   211
   48x48   2.5981   3.8063   3.4089   5.8670   4.0754   8.1533   0.04672  0.04698   531
   Sze et al. (2004), table: 2.596 3.833 3.406 5.902 4.067 8.178
48x48 and 32x32 differ by <= 3e-4 (relative). The mean of uo/P and ui/P at P = 1, 0.046853, is
half the linear S8R value 0.09372 (benchmarks/calculix_pinched_hemisphere.py, load 2) to 1e-4:
the load convention checks (MacNeal & Harder's 0.094 for a load of 2, i.e. 0.047 per unit
load). The full model 8x32 gives the quarter 8x8's path to 6 digits; first increment 0.001 and
at most 0.01 (126 increments, 16x16) changes nothing to 6 digits. Against Sze et al.'s table (as
transcribed in ElmerCSC/elmerfem fem/tests/SD_Shell_OpenHemisphere_High_Order/runhemisphere.m,
P / P_max = 0.05 ... 1 with P_max = 400 on the full hemisphere, i.e. 200 on the quarter): uo
+0.04 ... +0.21 %, ui -0.30 ... -0.71 % (largest near P = 80 ... 120).

Without ``ccx`` on PATH (Debian: apt-get install calculix-ccx) it says so and exits 0.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import calculix_column as cc  # noqa: E402  (run_ccx, _blocks, ccx_version, ccx_available)

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "examples" / "references" / "hemisphere_nonlinear_calculix.csv"

R, T, E, NU = 10.0, 0.04, 6.825e7, 0.3
TH0, TH1 = math.radians(18.0), math.radians(90.0)
P_MAX = 400.0
PRINT_AT = [1.0, 2.0, 5.0] + [10.0 * k for k in range(1, 41)]
REPORT_AT = (1.0, 100.0, 200.0, 400.0)
REFERENCE_AT = (0, 10, 20, 40, 60, 80, 100, 150, 200, 250, 300, 350, 400)
# Sze, Liu & Lo (2004) table (transcribed in elmerfem's runhemisphere.m): P -> (uo, ui)
SZE_2004 = {100.0: (2.596, 3.833), 200.0: (3.406, 5.902), 400.0: (4.067, 8.178)}


def _g(v: float) -> str:
    # ccx truncates numeric fields at 20 characters: short fields, no round-off noise
    return "%.13g" % (0.0 if abs(v) < 1e-12 else v)


def mesh(n: int, model: str = "quarter"):
    """Nodes {(i, j): (id, x, y, z)} on the half-spacing grid (i: hole -> equator, 0..2n; j:
    azimuth, 0..2n over 90 deg, or 0..8n-1 periodic over 360 deg) and S8R connectivities."""
    full = model == "full"
    nj = 8 * n if full else 2 * n + 1
    span = 2.0 * math.pi if full else 0.5 * math.pi
    nodes = {}
    for i in range(2 * n + 1):
        for j in range(nj):
            if i % 2 and j % 2:
                continue  # S8R has no element-centre node
            th = TH0 + (TH1 - TH0) * i / (2 * n)
            ph = span * j / (8 * n if full else 2 * n)
            nodes[(i, j)] = (len(nodes) + 1, R * math.sin(th) * math.cos(ph),
                             R * math.sin(th) * math.sin(ph), R * math.cos(th))
    key = (lambda i, j: (i, j % nj)) if full else (lambda i, j: (i, j))
    elements = []
    for a in range(n):
        for b in range(4 * n if full else n):
            i, j = 2 * a, 2 * b
            # (theta, phi) anticlockwise: e_theta x e_phi is the outward normal
            grid = [(i, j), (i + 2, j), (i + 2, j + 2), (i, j + 2),
                    (i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)]
            elements.append([nodes[key(p, q)][0] for p, q in grid])
    return nodes, elements


def deck(n: int, model: str = "quarter", inc0: float = 0.0025, inc_max: float = 0.025) -> str:
    nodes, elements = mesh(n, model)
    nid = lambda i, j: nodes[(i, j)][0]  # noqa: E731
    eq = 2 * n
    jdeg = (lambda d: 8 * n * d // 360) if model == "full" else (lambda d: 2 * n * d // 90)
    out = [f"** pinched hemisphere, 18 deg hole, NLGEOM (Sze, Liu & Lo 2004), S8R {model} {n}",
           "*NODE, NSET=NALL"]
    out += [f"{k}, {_g(x)}, {_g(y)}, {_g(z)}" for k, x, y, z in nodes.values()]
    out.append("*ELEMENT, TYPE=S8R, ELSET=EALL")
    out += [f"{m}, " + ", ".join(map(str, c)) for m, c in enumerate(elements, 1)]
    coords = {v[0]: v[1:] for v in nodes.values()}
    out.append("*NORMAL")  # exact sphere normals (else ccx averages the element normals)
    for m, c in enumerate(elements, 1):
        out += [f"{m}, {k}, " + ", ".join(_g(v / R) for v in coords[k]) for k in c]
    bc = []
    if model == "quarter":
        for (i, j), (k, *_) in nodes.items():
            if j == 0:
                bc += [f"{k}, 2, 2, 0.", f"{k}, 6, 6, 0."]   # plane y = 0
            if j == 2 * n:
                bc += [f"{k}, 1, 1, 0.", f"{k}, 6, 6, 0."]   # plane x = 0
        fac = 0.5  # the load points lie on the symmetry planes
    else:
        for d in (0, 180):
            bc += [f"{nid(0, jdeg(d))}, 2, 2, 0.", f"{nid(eq, jdeg(d))}, 2, 2, 0."]
        for d in (90, 270):
            bc += [f"{nid(0, jdeg(d))}, 1, 1, 0.", f"{nid(eq, jdeg(d))}, 1, 1, 0."]
        fac = 1.0
    bc.append(f"{nid(0, 0)}, 3, 3, 0.")  # vertical rigid translation: hole edge, plane y = 0
    loads = [f"{nid(eq, jdeg(0))}, 1, {_g(fac * P_MAX)}",
             f"{nid(eq, jdeg(90))}, 2, {_g(-fac * P_MAX)}"]
    if model == "full":
        loads += [f"{nid(eq, jdeg(180))}, 1, {_g(-P_MAX)}", f"{nid(eq, jdeg(270))}, 2, {_g(P_MAX)}"]
    tp = [_g(p / P_MAX) for p in PRINT_AT]
    times = "\n".join(", ".join(tp[k:k + 8]) for k in range(0, len(tp), 8))  # <= 16 per line
    out += ["*NSET, NSET=NOUT", str(nid(eq, jdeg(0))), "*NSET, NSET=NIN", str(nid(eq, jdeg(90))),
            "*NSET, NSET=NFIXZ", str(nid(0, 0)),
            "*MATERIAL, NAME=MAT", "*ELASTIC", f"{E:g}, {NU:g}",
            "*SHELL SECTION, ELSET=EALL, MATERIAL=MAT", f"{T:g}",
            "*BOUNDARY", *bc,
            "*TIME POINTS, NAME=TP", times,
            "*STEP, NLGEOM, INC=2000", "*STATIC", f"{inc0:g}, 1.0, 1e-7, {inc_max:g}",
            "*CLOAD", *loads,
            "*NODE PRINT, NSET=NOUT, TIME POINTS=TP", "U",
            "*NODE PRINT, NSET=NIN, TIME POINTS=TP", "U",
            "*NODE PRINT, NSET=NFIXZ, TIME POINTS=TP", "RF",
            "*END STEP"]
    return "\n".join(out) + "\n"


def parse(dat: str) -> np.ndarray:
    """Rows (P, u_outward, u_inward, R_z of the u_z support), P per load point (full)."""
    uo = cc._blocks(dat, "displacements (vx,vy,vz) for set NOUT")
    ui = cc._blocks(dat, "displacements (vx,vy,vz) for set NIN")
    rz = cc._blocks(dat, "forces (fx,fy,fz) for set NFIXZ")
    m = min(len(uo), len(ui), len(rz))
    rows = [(0.0, 0.0, 0.0, 0.0)]
    rows += [(uo[k][0] * P_MAX, uo[k][1][0][1], -ui[k][1][0][2], rz[k][1][0][3]) for k in range(m)]
    return np.array(rows)


def count_increments(sta: Path) -> int:
    """Converged increments of the step, from the .sta file (one line each)."""
    if not sta.exists():
        return -1
    return sum(1 for line in sta.read_text().splitlines()
               if line.split()[:1] and line.split()[0].isdigit())


def run(n: int, model: str = "quarter", inc0: float = 0.0025, inc_max: float = 0.025,
        threads: int = 1, keep: Path | None = None) -> dict:
    d = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="ccx_hemisphere_nl_"))
    d.mkdir(parents=True, exist_ok=True)
    job = f"hemi_{model}_{n}"
    try:
        wall, dat = cc.run_ccx(deck(n, model, inc0, inc_max), d, job, threads, timeout=6 * 3600)
        incs = count_increments(d / f"{job}.sta")
    finally:
        if keep is None:
            shutil.rmtree(d, ignore_errors=True)
    path = parse(dat)
    if abs(path[-1, 0] - P_MAX) > 1e-6 * P_MAX:
        raise RuntimeError(f"ccx stopped at P = {path[-1, 0]:g}")
    at = {p: tuple(path[np.argmin(abs(path[:, 0] - p)), 1:3]) for p in REPORT_AT}
    return {"n": n, "model": model, "mesh": f"{n}x{n}" if model == "quarter" else f"{n}x{4 * n}",
            "elements": n * n * (4 if model == "full" else 1), "wall_s": wall,
            "increments": incs, "path": path, "at": at,
            "stiffness": (at[1.0][0], at[1.0][1]),  # per unit load, at P = 1
            "max_rz": float(np.max(abs(path[:, 3])))}


def write_csv(path: Path, rows: np.ndarray, comment: str):
    lines = ["P,u_outward,u_inward", f"# {comment}"]
    lines += [f"{p:g},{uo:.6e},{ui:.6e}" for p, uo, ui in rows[:, :3]]
    Path(path).write_text("\n".join(lines) + "\n")


def format_table(results: list[dict]) -> str:
    head = (f"{'model':>8s} {'mesh':>7s} " + " ".join(f"{'uo(' + f'{p:g}' + ')':>9s} "
            f"{'ui(' + f'{p:g}' + ')':>9s}" for p in REPORT_AT[1:])
            + f" {'uo/P (P=1)':>10s} {'ui/P (P=1)':>10s} {'mean':>9s} {'incs':>5s} {'wall(s)':>8s}")
    lines = [f"CalculiX {cc.ccx_version()}, S8R, NLGEOM, P per load point of the full hemisphere "
             "(uo = outward u_x at (R,0,0), ui = inward -u_y at (0,R,0))", head]
    for r in results:
        lines.append(f"{r['model']:>8s} {r['mesh']:>7s} "
                     + " ".join(f"{r['at'][p][0]:9.5f} {r['at'][p][1]:9.5f}" for p in REPORT_AT[1:])
                     + f" {r['stiffness'][0]:10.6f} {r['stiffness'][1]:10.6f} "
                     f"{sum(r['stiffness']) / 2:9.6f} "
                     f"{r['increments']:5d} {r['wall_s']:8.1f}")
    lines.append(f"{'Sze 2004':>16s} " + " ".join(f"{SZE_2004[p][0]:9.3f} {SZE_2004[p][1]:9.3f}"
                                                   for p in REPORT_AT[1:]))
    lines.append(f"check: |R_z| of the u_z support <= {max(r['max_rz'] for r in results):.1e} "
                 f"(loads up to {P_MAX:g})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", type=int, nargs="+", default=[8, 16, 32],
                    help="n: quarter n x n, full n x 4n elements")
    ap.add_argument("--model", choices=("quarter", "full"), default="quarter")
    ap.add_argument("--inc0", type=float, default=0.0025, help="first increment (of the step)")
    ap.add_argument("--inc-max", type=float, default=0.025, help="largest increment")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--csv", type=Path, help="write the last mesh's path here")
    ap.add_argument("--reference", action="store_true", help=f"also write {REFERENCE.name}")
    ap.add_argument("--keep", type=Path, help="run ccx in this folder and keep the files")
    a = ap.parse_args(argv)
    if cc.ccx_available() is None:
        print("ccx not found (Debian: apt-get install calculix-ccx): skipped")
        return 0
    results = []
    for n in a.mesh:
        results.append(run(n, a.model, a.inc0, a.inc_max, a.threads, a.keep))
        print(f"done {a.model} n = {n}: {results[-1]['wall_s']:.1f} s", file=sys.stderr)
    last = results[-1]
    comment = (f"CalculiX {cc.ccx_version()} S8R {a.model} {last['mesh']}, NLGEOM, load control "
               f"(automatic increments, first {a.inc0:g} at most {a.inc_max:g} of the step, TIME "
               "POINTS at every printed P: no interpolation); P per load point of the full "
               "hemisphere (quarter model: P/2); python "
               f"benchmarks/calculix_hemisphere_nonlinear.py --mesh {last['n']}"
               + (f" --threads {a.threads}" if a.threads != 1 else "")
               + " --reference; 2026-12-15")
    if a.csv:
        write_csv(a.csv, last["path"], comment)
    if a.reference:
        sel = [k for k, p in enumerate(last["path"][:, 0])
               if any(abs(p - q) < 1e-6 for q in REFERENCE_AT)]
        write_csv(REFERENCE, last["path"][sel], comment)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
