"""Linear buckling of a square plate solved by CalculiX: the FE reference values of
examples/references/plate_buckling_calculix.csv, for sphshell's plate-buckling checks.

Plate a = b = 100, t = 1, E = 210000, nu = 0.3 (mm, N, MPa), z = 0; *BUCKLE under a unit
membrane stress, so that the factors are critical stresses, reported as k = sigma_cr b^2 t /
(pi^2 D), D = E t^3 / (12 (1 - nu^2)). Problems (Kirchhoff k1 in brackets):
  ss_compression: w = 0 on the edges, rotations free; sigma = 1 on x = 0, a (4; k2 6.25)
  clamped_compression: the same load, w = 0 and DOFs 4-6 fixed on the edges (Levy: 10.07)
  ss_shear: tau = 1 on all edges (+y on x = a, -y on x = 0, +x on y = b, -x on y = 0)
      (9.3245; Timoshenko's shorter series 9.34)
  ss_hard_*: the "hard" simple support that Kirchhoff theory implies, the rotation about the
      edge normal fixed too (DOF 4 on x = 0, a; DOF 5 on y = 0, b). "Rotations free" is the
      soft support of a shear-deformable plate, whose edge boundary layer softens it by O(t/b):
      k1 0.8 % (compression) and 0.6 % (shear) below the hard support's with t / b = 0.01
Loads: *CLOAD on the shell nodes, consistent forces of uniform edge tractions (1/6, 2/3, 1/6 of
each quadratic element edge's share, 1/2, 1/2 for S4). In-plane supports (statically
determinate): compression (0, b/2) in u_x, u_y and (a, b/2) in u_y; shear (0, 0) in u_x, u_y
and (a, 0) in u_y. A *STATIC step of the same deck checks the pre-buckling state (column
"prebuckling": the stresses of a corner, an edge and the centre element against the uniform
state, the support reactions against 0; 3e-7 is the 7 printed digits). S8R is expanded by
CalculiX to C3D20R, S4 to C3D8I; the clamp is a mean-rotation MPC (no knots). Shear factors
come in +/- pairs; ccx returns the positive ones. --check: reversing tau, freeing DOF 6 of the
clamped edges, moving the compression supports to the corners change k by < 1e-6 (20x20).
Meshes graded towards the edges (--graded): the clamped plate's k1 converges only as the width
of the edge elements (order 1 on uniform meshes), and S4 needs edge elements thinner than t to
resolve the soft support's boundary layer; S8R with soft or hard supports does not change.

    python benchmarks/calculix_plate_buckling.py [--mesh 10 20 40 80] [--s4 20 40 80]
        [--graded 40:0.9 80:0.95] [--problem ...] [--threads 1] [--csv PATH] [--check]

Without ``ccx`` on PATH (Debian: apt-get install calculix-ccx) it says so and exits 0.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

A = B = 100.0
T, E, NU = 1.0, 210000.0, 0.3
D = E * T ** 3 / (12.0 * (1.0 - NU ** 2))
SIGMA_K = math.pi ** 2 * D / (B ** 2 * T)  # sigma_cr = k * SIGMA_K (18.98 MPa)
PROBLEMS = {"ss_compression": ("compression", "soft", 4.0),  # load, support, Kirchhoff k1
            "clamped_compression": ("compression", "clamped", 10.07),
            "ss_shear": ("shear", "soft", 9.3245),
            "ss_hard_compression": ("compression", "hard", 4.0),
            "ss_hard_shear": ("shear", "hard", 9.3245)}


def grid(n: int, quadratic: bool):
    """Node ids {(i, j): id} on the (m + 1)^2 grid, m = 2n (S8R, no centre nodes) or n, and
    the connectivities (anticlockwise in x-y: normals +z)."""
    m = 2 * n if quadratic else n
    ids = {(i, j): j * (m + 1) + i + 1 for j in range(m + 1) for i in range(m + 1)
           if not (quadratic and i % 2 and j % 2)}
    s = 2 if quadratic else 1
    elements = []
    for ej in range(n):
        for ei in range(n):
            i, j = s * ei, s * ej
            conn = [(i, j), (i + s, j), (i + s, j + s), (i, j + s)]
            if quadratic:
                conn += [(i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)]
            elements.append([ids[c] for c in conn])
    return m, ids, elements


def axis(n: int, quadratic: bool, grade: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(coordinates of the m + 1 grid lines, of the n + 1 element boundaries) along an edge of
    length B: uniform, or graded towards both ends, x = B (s - g sin(2 pi s) / (2 pi)), s in
    [0, 1] (end elements (1 - g) times the uniform width); mid-side nodes at mid-length."""
    s = np.linspace(0.0, 1.0, n + 1)
    c = B * (s - grade * np.sin(2.0 * np.pi * s) / (2.0 * np.pi))
    if not quadratic:
        return c, c
    x = np.empty(2 * n + 1)
    x[0::2], x[1::2] = c, 0.5 * (c[:-1] + c[1:])
    return x, c


def edge_shares(n: int, quadratic: bool, grade: float = 0.0) -> np.ndarray:
    """Fractions of an edge's total force at its nodes (consistent for a uniform traction)."""
    q, share = (2, np.array([1.0, 4.0, 1.0]) / 6.0) if quadratic else (1, np.array([0.5, 0.5]))
    length = np.diff(axis(n, quadratic, grade)[1]) / B
    w = np.zeros(q * n + 1)
    for e in range(n):
        w[q * e:q * e + q + 1] += share * length[e]
    return w


def loads(load: str, n: int, quadratic: bool, sign: float = 1.0, grade: float = 0.0) -> dict:
    """{node id: [fx, fy]} of the unit edge tractions (per edge 1 MPa * t * b = 100 N)."""
    m, ids, _ = grid(n, quadratic)
    w = sign * edge_shares(n, quadratic, grade) * T * B
    f = {}
    for k in range(m + 1):
        if load == "shear":
            parts = [((m, k), 0.0, w[k]), ((0, k), 0.0, -w[k]),   # x = a: +y, x = 0: -y
                     ((k, m), w[k], 0.0), ((k, 0), -w[k], 0.0)]   # y = b: +x, y = 0: -x
        else:  # compression pushes into the plate
            parts = [((0, k), w[k], 0.0), ((m, k), -w[k], 0.0)]
        for node, fx, fy in parts:
            f.setdefault(ids[node], np.zeros(2))[:] += (fx, fy)
    return f


def _ids(nodes, per_line: int = 16) -> str:
    nodes = list(nodes)
    return "\n".join(", ".join(map(str, nodes[k:k + per_line]))
                     for k in range(0, len(nodes), per_line))


def deck(problem: str, n: int, element: str = "S8R", factors: int = 3, drilling: bool = True,
         sign: float = 1.0, corner_supports: bool = False, grade: float = 0.0,
         accuracy: float = 1e-6) -> str:
    """The model, a *STATIC step (the check of the pre-buckling state), the *BUCKLE step.
    ``sign`` = -1 reverses the loads; ``drilling`` = False leaves DOF 6 of clamped edges free;
    ``grade``: the mesh graded towards the edges (see axis).
    The default *BUCKLE accuracy (0.01) moved k3 of ss_shear 10x10 in the 4th digit."""
    load, support, _ = PROBLEMS[problem]
    quadratic = element.startswith("S8")
    if not quadratic and n % 2:
        raise ValueError("S4 meshes need an even n (supports at mid-edge)")
    m, ids, elements = grid(n, quadratic)
    on_x = sorted(ids[p] for p in ids if p[0] in (0, m))  # edges x = 0, a
    on_y = sorted(ids[p] for p in ids if p[1] in (0, m))
    j = 0 if load == "shear" or corner_supports else m // 2  # in-plane supports
    sup_xy, sup_y = ids[(0, j)], ids[(m, j)]
    bc = {"soft": ["NEDGE, 3, 3"], "hard": ["NEDGE, 3, 3", "NXEDGE, 4, 4", "NYEDGE, 5, 5"],
          "clamped": [f"NEDGE, 3, {6 if drilling else 5}"]}[support]
    check = [1, (n // 2) * n + 1, (n // 2) * n + n // 2 + 1]  # corner, edge, centre elements
    out = [f"** square plate {A:g} x {B:g} x {T:g}, {problem}, {element} {n} x {n}, mm N MPa",
           "*NODE, NSET=NALL"]
    x = axis(n, quadratic, grade)[0]  # A = B
    out += [f"{k}, {x[i]:.12g}, {x[j]:.12g}, 0"
            for (i, j), k in sorted(ids.items(), key=lambda item: item[1])]
    out.append(f"*ELEMENT, TYPE={element}, ELSET=EALL")
    out += [f"{e + 1}, " + ", ".join(map(str, c)) for e, c in enumerate(elements)]
    out += ["*NSET, NSET=NXEDGE", _ids(on_x), "*NSET, NSET=NYEDGE", _ids(on_y),
            "*NSET, NSET=NEDGE", "NXEDGE, NYEDGE", "*NSET, NSET=NSUP", f"{sup_xy}, {sup_y}",
            "*ELSET, ELSET=ECHECK", _ids(check),
            "*MATERIAL, NAME=STEEL", "*ELASTIC", f"{E:g}, {NU:g}",
            "*SHELL SECTION, ELSET=EALL, MATERIAL=STEEL", f"{T:g}",
            "*BOUNDARY"] + bc + [f"{sup_xy}, 1, 2", f"{sup_y}, 2, 2"]
    cload = ["*CLOAD"] + [f"{k}, {d + 1}, {v[d]:.15g}" for k, v in
                          sorted(loads(load, n, quadratic, sign, grade).items())
                          for d in (0, 1) if v[d] != 0.0]
    out += ["*STEP", "*STATIC"] + cload + ["*EL PRINT, ELSET=ECHECK", "S",
                                           "*NODE PRINT, NSET=NSUP", "RF", "*END STEP"]
    out += ["*STEP", "*BUCKLE", f"{factors}, {accuracy:g}"] + cload + ["*END STEP"]
    return "\n".join(out) + "\n"


def run_ccx(text: str, workdir: Path, threads: int = 1) -> tuple[float, str]:
    """Write the deck to workdir/plate.inp, run ccx there; wall seconds and the .dat text."""
    (workdir / "plate.inp").write_text(text)
    env = dict(os.environ, **{v: str(threads) for v in ("OMP_NUM_THREADS", "CCX_NPROC_STIFFNESS",
                                                       "CCX_NPROC_RESULTS",
                                                       "CCX_NPROC_EQUATION_SOLVER")})
    t0 = time.perf_counter()
    r = subprocess.run(["ccx", "-i", "plate"], cwd=workdir, capture_output=True, text=True,
                       env=env)
    wall = time.perf_counter() - t0
    dat = workdir / "plate.dat"
    if r.returncode != 0 or "*ERROR" in r.stdout or not dat.exists():
        tail = "\n".join((r.stdout + r.stderr).splitlines()[-20:])
        raise RuntimeError(f"ccx failed in {workdir} (rc {r.returncode}):\n{tail}")
    return wall, dat.read_text()


def buckling_factors(dat: str) -> list[float]:
    """The factors of the .dat's BUCKLING FACTOR OUTPUT table (lines "mode factor")."""
    if "B U C K L I N G" not in dat:
        raise ValueError("no buckling factors in the .dat file")
    table = dat[dat.index("B U C K L I N G"):].split("E I G E N V A L U E")[0]
    return [float(v) for v in re.findall(r"^\s*\d+\s+(\S+)\s*$", table, re.M)]


def _blocks(dat: str, title: str) -> list[list[float]]:
    """Rows of numbers of the first .dat block whose header starts with ``title``."""
    m = re.search(rf"^\s*{re.escape(title)}.*\n\s*\n((?:.+\n)+)", dat, re.M)
    return [[float(v) for v in line.split()[:8]] for line in m.group(1).splitlines()]


def prebuckling_error(dat: str, problem: str, n: int, element: str, sign: float = 1.0,
                      grade: float = 0.0) -> float:
    """Largest deviation of the *STATIC stresses in ECHECK from the uniform state (MPa) and of
    the support reactions from 0 (N); ccx's RF is the nodal force, applied load + reaction."""
    load = PROBLEMS[problem][0]
    target = np.zeros(6)  # sxx, syy, szz, sxy, sxz, syz
    target[3 if load == "shear" else 0] = sign * (1.0 if load == "shear" else -1.0)
    stress = np.array(_blocks(dat, "stresses (elem, integ.pnt.,sxx"))[:, 2:8]
    f = loads(load, n, element.startswith("S8"), sign, grade)
    rf = _blocks(dat, "forces (fx,fy,fz) for set NSUP")
    reaction = max(abs(r[1 + d] - f.get(int(r[0]), np.zeros(2))[d]) for r in rf for d in (0, 1))
    return max(float(np.abs(stress - target).max()), reaction)


def run(problem: str, n: int, element: str = "S8R", threads: int = 1, **kw) -> dict:
    with tempfile.TemporaryDirectory(prefix="ccx_plate_") as d:
        wall, dat = run_ccx(deck(problem, n, element, **kw), Path(d), threads)
    k = [f / SIGMA_K for f in buckling_factors(dat)]
    g = kw.get("grade", 0.0)
    return {"problem": problem, "element": element, "n": n, "grade": g, "k": k[:3],
            "mesh": f"{n}x{n}" + (f" graded {g:g}" if g else ""), "wall_s": wall,
            "prebuckling": prebuckling_error(dat, problem, n, element, kw.get("sign", 1.0), g)}


def extrapolate(rows: list[dict]) -> str | None:
    """Richardson extrapolation of k1 from the three finest uniform meshes (n doubling)."""
    r = sorted((r for r in rows if not r["grade"]), key=lambda r: r["n"])[-3:]
    if len(r) < 3 or not r[0]["n"] * 4 == r[1]["n"] * 2 == r[2]["n"]:
        return None
    (k0, k1, k2), meshes = [x["k"][0] for x in r], ", ".join(x["mesh"] for x in r)
    if (k1 - k0) * (k2 - k1) <= 0 or abs(k2 - k1) >= abs(k1 - k0):
        return f"k1 not monotone over {meshes}"
    p = math.log2((k1 - k0) / (k2 - k1))
    return f"k1 -> {k2 + (k2 - k1) / (2 ** p - 1):.5f} (order {p:.2f}, {meshes})"


def ccx_version() -> str:
    r = subprocess.run(["ccx", "-v"], capture_output=True, text=True)
    m = re.search(r"Version\s+(\S+)", r.stdout + r.stderr)
    return m.group(1) if m else "?"


def format_table(rows: list[dict]) -> str:
    lines = [f"CalculiX {ccx_version()}, square plate a = b = {A:g}, t = {T:g}: k = sigma_cr b^2 t"
             f" / (pi^2 D), pi^2 D / (b^2 t) = {SIGMA_K:.4f} MPa",
             f"{'problem':20s} {'element':7s} {'mesh':>16s} {'k1':>9s} {'k2':>9s} {'k3':>9s} "
             f"{'k1/Kirchh.':>10s} {'prebuckling':>11s} {'wall (s)':>8s}"]
    for r in rows:
        lines.append(f"{r['problem']:20s} {r['element']:7s} {r['mesh']:>16s} "
                     + " ".join(f"{v:9.5f}" for v in r["k"])
                     + f" {r['k'][0] / PROBLEMS[r['problem']][2]:10.5f} "
                     f"{r['prebuckling']:11.1e} {r['wall_s']:8.1f}")
    for p, el in sorted({(r["problem"], r["element"]) for r in rows}):
        x = extrapolate([r for r in rows if (r["problem"], r["element"]) == (p, el)])
        lines += [f"{p} {el}: {x}"] if x else []
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict], comment: str):
    lines = ["problem,element,mesh,k1,k2,k3", f"# {comment}"]
    lines += [f"{r['problem']},{r['element']},{r['mesh']}," + ",".join(f"{v:.6f}" for v in r["k"])
              for r in rows]
    Path(path).write_text("\n".join(lines) + "\n")


def checks(threads: int, n: int = 20) -> list[str]:
    """Setup choices that could move the answer, each against the default on S8R n x n."""
    out = []
    for problem, kw in (("clamped_compression", {"drilling": False}),
                        ("ss_shear", {"sign": -1.0}),
                        ("ss_compression", {"corner_supports": True})):
        k = [" ".join(f"{v:.6f}" for v in run(problem, n, threads=threads, **x)["k"])
             for x in (kw, {})]
        out.append(f"{problem} S8R {n}x{n} {kw}: k = {k[0]} (default {k[1]})")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", type=int, nargs="*", default=[10, 20, 40, 80],
                    help="n of the n x n S8R meshes")
    ap.add_argument("--s4", type=int, nargs="*", default=[20, 40, 80],
                    help="n of the S4 meshes (even)")
    ap.add_argument("--graded", nargs="*", default=["40:0.9", "80:0.95"],
                    help="N:G, S8R and S4 N x N meshes graded towards the edges (end elements "
                    "1 - G times the uniform width)")
    ap.add_argument("--problem", nargs="+", choices=list(PROBLEMS), default=list(PROBLEMS))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--csv", type=Path, help="write the table (problem,element,mesh,k1,k2,k3)")
    ap.add_argument("--check", action="store_true", help="also run the setup checks (20x20)")
    ap.add_argument("--date", default=datetime.date.today().isoformat(), help="for the CSV")
    a = ap.parse_args(argv)
    if shutil.which("ccx") is None:
        print("ccx not found (Debian: apt-get install calculix-ccx): skipped")
        return 0
    rows = []  # one ccx run at a time
    graded = [(int(n), float(g)) for n, g in (x.split(":") for x in a.graded)]
    runs = ([("S8R", n, 0.0) for n in a.mesh] + [("S4", n, 0.0) for n in a.s4]
            + [(e, n, g) for e in ("S8R", "S4") for n, g in graded])
    for problem, (element, n, g) in ((p, r) for p in a.problem for r in runs):
        rows.append(run(problem, n, element, a.threads, grade=g))
        print(f"{problem} {element} {rows[-1]['mesh']}: {rows[-1]['wall_s']:.1f} s",
              file=sys.stderr)
    print(format_table(rows))
    if a.check:
        print("\n".join(checks(a.threads)))
    if a.csv:
        args = " ".join(sys.argv[1:] if argv is None else argv)
        write_csv(a.csv, rows, f"CalculiX {ccx_version()}, python benchmarks/"
                  f"calculix_plate_buckling.py {args}, {a.date}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
