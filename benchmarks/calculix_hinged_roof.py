"""The hinged cylindrical roof under a central point load solved by CalculiX: the FE reference of
examples/references/hinged_roof_calculix.csv (geometrically nonlinear, snap-through).

Benchmark of Sabir & Lock (1972), as collected by Sze, Liu & Lo (2004, Finite Elem. Anal. Des.
40, "Popular benchmark problems for geometric nonlinear analysis of shells"), thick variant:
  cylindrical panel R = 2540, axial length L = 508, arc half-angle 0.1 rad, h = 12.7,
  E = 3102.75, nu = 0.3 (units mm, N, MPa).
  Straight edges (phi = +-0.1) hinged: u_x = u_y = u_z = 0, rotations free; curved edges
  (z = 0, z = L) free; a point load P at the centre (phi = 0, z = L/2) towards the axis.

Model: the full panel, n x n S8R elements (n even, so that the centre is a corner node), the
mid-surface points (R cos phi, R sin phi, z), phi in [-0.1, 0.1] (grid index i), z in [0, L]
(index j); element normals outward, written exactly with *NORMAL (radial). The hinge is a
translational SPC (DOFs 1-3) on the straight-edge shell nodes: CalculiX applies it to the mean
of the expanded through-thickness nodes and leaves the fibre rotation free (a hinge about the
mid-surface line, as the benchmark intends).

Load by displacement control: *STEP, NLGEOM with *STATIC, DIRECT (fixed increments, no
cut-backs), the centre node's u_x ramped linearly from 0 to -W_END (its other DOFs are free),
so the limit point is passed without arc length (CalculiX has none). The centre's reaction R_x
is printed at every increment; the load P = -R_x (positive inward) and the deflection
w = -u_x. As checks the x-reaction total of the hinged edges is printed too (equilibrium:
it must balance R_x), and the x-displacement of the free-edge midpoint (phi = 0, z = 0) and of
a crown-line node: a snap-back in w (which displacement control cannot follow: the path would
jump) would show as a jump of these between increments and as a curve that changes with the
increment; neither happens for h = 12.7 (the summary prints the largest jump).

    python benchmarks/calculix_hinged_roof.py [--mesh 8 16 32] [--inc 0.25] [--w-end 30]
        [--threads 1] [--csv PATH] [--reference] [--keep DIR] [--json]

--csv writes the curve of the (last) mesh (columns w_mm, P_N); --reference writes it to
examples/references/hinged_roof_calculix.csv with a '#' comment line under the column header
(np.loadtxt(..., delimiter=",", skiprows=1) skips the header and ignores the comment). The
reference: python benchmarks/calculix_hinged_roof.py --mesh 64 --inc 0.25 --threads 2 --reference
(120 increments, 1378 s on 2 threads).

Results (S8R, 0.25 mm increments; limit load from the parabola through the peak sample and its
neighbours):
   mesh   P_lim (N)  w_lim   P(5)    P(10)   P(15)   P(20)   P(25)   P(30)
   8x8     2231.9    10.60  1566.8  2222.8  1505.7   528.4  1514.4  3818.2
   16x16   2220.5    10.76  1538.0  2206.2  1550.5   522.1  1469.4  3696.8
   32x32   2217.1    10.83  1526.1  2200.2  1569.7   520.2  1451.1  3639.4
   48x48   2216.4    10.85  1522.4  2198.6  1575.9   519.7  1445.5  3619.9
   64x64   2216.1    10.86  1520.4  2197.9  1579.2   519.5  1442.7  3609.3
The limit load converges fast (64x64 about 0.02 % above the extrapolation); the post-limit
loads only about as 1/n (the point load): at w = 30 mm 64x64 is about 0.9 % above the
extrapolated 3578 N. Halving the increment (0.125 mm, 8x8 ... 32x32) leaves the loads at the
common points unchanged to the printed 7 digits and moves the fitted limit load by < 1e-5. The
load stays positive (minimum 509 N near w = 19.5 mm) and w is monotonic along the path: the
path has no snap-back in w, so displacement control follows it.

Without ``ccx`` on PATH (Debian: apt-get install calculix-ccx) it says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import calculix_column as cc  # noqa: E402  (run_ccx, _blocks, ccx_version, ccx_available)

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "examples" / "references" / "hinged_roof_calculix.csv"

R, L, THETA, H = 2540.0, 508.0, 0.1, 12.7
E, NU = 3102.75, 0.3
W_END = 30.0
REPORT_AT = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)


def node_id(i: int, j: int, n: int) -> int:
    """Node on the half-spacing grid: i = 0..2n along the arc, j = 0..2n along z."""
    return j * (2 * n + 1) + i + 1


def mesh(n: int):
    """Nodes {id: (x, y, z, phi)} and S8R connectivities of the n x n panel."""
    if n < 2 or n % 2:
        raise ValueError("n must be even (the centre must be a corner node)")
    nodes = {}
    for j in range(2 * n + 1):
        for i in range(2 * n + 1):
            if i % 2 and j % 2:
                continue  # S8R has no element-centre node
            phi = -THETA + 2.0 * THETA * i / (2 * n)
            nodes[node_id(i, j, n)] = (R * math.cos(phi), R * math.sin(phi), L * j / (2 * n), phi)
    elements = []
    for ej in range(n):
        for ei in range(n):
            i, j = 2 * ei, 2 * ej
            # (phi, z) anticlockwise: e_phi x e_z = radial, the normal points outward
            corners = [(i, j), (i + 2, j), (i + 2, j + 2), (i, j + 2)]
            mids = [(i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)]
            elements.append([node_id(a, b, n) for a, b in corners + mids])
    return nodes, elements


_ids = cc._lines_of_ids  # node ids, 16 per line


def _g(v: float) -> str:
    # ccx truncates numeric fields at 20 characters: short fields, no round-off noise
    return "%.13g" % (0.0 if abs(v) < 1e-12 else v)


def deck(n: int, inc: float = 0.25, w_end: float = W_END, exact_normals: bool = True) -> str:
    nodes, elements = mesh(n)
    centre = node_id(n, n, n)
    hinged = [node_id(i, j, n) for j in range(2 * n + 1) for i in (0, 2 * n)]
    # free-edge midpoints (z = 0, z = L), crown-line nodes at phi = -0.05 and +0.05: mirror pairs
    monitors = [node_id(n, 0, n), node_id(n, 2 * n, n), node_id(n // 2, n, n),
                node_id(3 * n // 2, n, n)]
    steps = w_end / inc
    if abs(steps - round(steps)) > 1e-9:
        raise ValueError("the increment must divide w_end")
    out = [f"** hinged cylindrical roof (Sabir & Lock 1972; Sze, Liu & Lo 2004), h = {H:g}, "
           f"S8R {n} x {n}, units mm N MPa",
           "*NODE, NSET=NALL"]
    out += [f"{k}, {_g(x)}, {_g(y)}, {_g(z)}" for k, (x, y, z, _) in nodes.items()]
    out.append("*ELEMENT, TYPE=S8R, ELSET=EALL")
    out += [f"{m + 1}, " + ", ".join(str(k) for k in conn) for m, conn in enumerate(elements)]
    if exact_normals:
        out.append("*NORMAL")
        for m, conn in enumerate(elements, 1):
            for k in conn:
                phi = nodes[k][3]
                out.append(f"{m}, {k}, {_g(math.cos(phi))}, {_g(math.sin(phi))}, 0")
    out += ["*NSET, NSET=NHINGE", _ids(hinged), "*NSET, NSET=NLOAD", str(centre),
            "*NSET, NSET=NMON", _ids(monitors),
            "*MATERIAL, NAME=MAT", "*ELASTIC", f"{E:g}, {NU:g}",
            "*SHELL SECTION, ELSET=EALL, MATERIAL=MAT", f"{H:g}",
            "*BOUNDARY", "NHINGE, 1, 3",
            f"*STEP, NLGEOM, INC={int(round(steps)) + 10}", "*STATIC, DIRECT",
            f"{inc / w_end:.12g}, 1.0",
            "*BOUNDARY", f"NLOAD, 1, 1, {-w_end:g}",
            "*NODE PRINT, NSET=NLOAD", "U, RF",
            "*NODE PRINT, NSET=NHINGE, TOTALS=ONLY", "RF",
            "*NODE PRINT, NSET=NMON", "U",
            "*END STEP"]
    return "\n".join(out) + "\n"


def parse(dat: str) -> list[dict]:
    """One dict per printed increment: t, w (centre, inward), P (= -R_x), hinge R_x total, the
    monitors' u_x (free-edge midpoints, crown-line nodes; each a mirror pair)."""
    u = [rows[0] for _, rows in cc._blocks(dat, "displacements (vx,vy,vz) for set NLOAD")]
    f = [(t, rows[0]) for t, rows in cc._blocks(dat, "forces (fx,fy,fz) for set NLOAD")]
    hinge = [rows[0] for _, rows in cc._blocks(dat, "total force (fx,fy,fz) for set NHINGE")]
    mon = [rows for _, rows in cc._blocks(dat, "displacements (vx,vy,vz) for set NMON")]
    m = min(len(u), len(f), len(hinge), len(mon))
    return [{"t": f[k][0], "w": -u[k][1], "P": -f[k][1][1], "hinge_Rx": hinge[k][0],
             "edge_ux": mon[k][0][1], "edge2_ux": mon[k][1][1], "crown_ux": mon[k][2][1],
             "crown2_ux": mon[k][3][1]} for k in range(m)]


def limit_point(w, P):
    """(sampled maximum, its w, parabolic vertex load, its w) of the first local maximum."""
    k = next((k for k in range(1, len(P) - 1) if P[k] >= P[k - 1] and P[k] > P[k + 1]), None)
    if k is None:
        return None
    (w0, w1, w2), (p0, p1, p2) = w[k - 1:k + 2], P[k - 1:k + 2]
    # parabola through the three samples
    d = (w0 - w1) * (w0 - w2) * (w1 - w2)
    a = (w2 * (p1 - p0) + w1 * (p0 - p2) + w0 * (p2 - p1)) / d
    b = (w2 ** 2 * (p0 - p1) + w1 ** 2 * (p2 - p0) + w0 ** 2 * (p1 - p2)) / d
    c = p1 - a * w1 ** 2 - b * w1
    wv = -b / (2 * a)
    return P[k], w[k], c - b * b / (4 * a), wv


def interp(x, xs, ys):
    for k in range(1, len(xs)):
        if xs[k] >= x - 1e-9:
            s = (x - xs[k - 1]) / (xs[k] - xs[k - 1])
            return ys[k - 1] + s * (ys[k] - ys[k - 1])
    return None


def run(n: int, inc: float = 0.25, w_end: float = W_END, threads: int = 1,
        keep: Path | None = None) -> dict:
    d = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="ccx_hinged_roof_"))
    d.mkdir(parents=True, exist_ok=True)
    try:
        wall, dat = cc.run_ccx(deck(n, inc, w_end), d, f"roof_{n}", threads, timeout=6 * 3600)
    finally:
        if keep is None:
            shutil.rmtree(d, ignore_errors=True)
    rows = parse(dat)
    if not rows or abs(rows[-1]["w"] - w_end) > 1e-6 * w_end:
        raise RuntimeError(f"ccx stopped at w = {rows[-1]['w'] if rows else 0:g} mm")
    w = [0.0] + [r["w"] for r in rows]
    P = [0.0] + [r["P"] for r in rows]
    lp = limit_point(w, P)
    # checks: equilibrium with the hinges, smoothness of the monitored displacements
    equil = max(abs(r["P"] - r["hinge_Rx"]) for r in rows) / max(abs(p) for p in P)
    jumps = []
    for key in ("edge_ux", "crown_ux"):
        v = [0.0] + [r[key] for r in rows]
        dv = [abs(v[k + 1] - v[k]) for k in range(len(v) - 1)]
        # an increment's change over the mean of its neighbours' (~1 on a smooth path)
        jumps.append(max((dv[k] / (0.5 * (dv[k - 1] + dv[k + 1]) + 1e-30)
                          for k in range(1, len(dv) - 1)), default=1.0))
    asym = max(max(abs(r["edge_ux"] - r["edge2_ux"]), abs(r["crown_ux"] - r["crown2_ux"]))
               for r in rows)
    return {"mesh": f"{n}x{n}", "n": n, "elements": n * n, "increment_mm": inc,
            "increments": len(rows), "wall_s": wall,
            "limit_load_N": lp[0] if lp else None, "limit_w_mm": lp[1] if lp else None,
            "limit_load_parabola_N": lp[2] if lp else None,
            "limit_w_parabola_mm": lp[3] if lp else None,
            "min_load_after_limit_N": min(P[P.index(lp[0]):]) if lp else None,
            "min_w_mm": w[P.index(min(P[P.index(lp[0]):]))] if lp else None,
            "loads_N": {f"{x:g}": interp(x, w, P) for x in REPORT_AT if x <= w_end + 1e-9},
            "equilibrium_error": equil, "largest_step_ratio": max(jumps),
            "asymmetry_mm": asym, "edge_ux_end_mm": rows[-1]["edge_ux"],
            "curve": list(zip(w, P))}


def write_csv(path: Path, row: dict, comment: str | None = None):
    lines = ["w_mm,P_N"] + ([f"# {comment}"] if comment else [])
    lines += [f"{w:.6e},{p:.7e}" for w, p in row["curve"]]
    Path(path).write_text("\n".join(lines) + "\n")


def format_table(rows: list[dict]) -> str:
    at = list(rows[0]["loads_N"])
    head = (f"{'mesh':>6s} {'inc':>5s} {'P_lim (N)':>10s} {'w_lim':>6s} {'P_lim fit':>10s} "
            f"{'w fit':>6s} " + " ".join(f"{'P(' + a + ')':>8s}" for a in at)
            + f" {'P_min':>8s} {'w_min':>6s} {'wall(s)':>8s}")
    lines = [f"CalculiX {cc.ccx_version()}, S8R, hinged roof h = {H:g}, displacement control "
             f"(P in N, w in mm; fit: parabola through the peak and its neighbours)", head]
    for r in rows:
        lines.append(f"{r['mesh']:>6s} {r['increment_mm']:5.3g} {r['limit_load_N']:10.2f} "
                     f"{r['limit_w_mm']:6.2f} {r['limit_load_parabola_N']:10.2f} "
                     f"{r['limit_w_parabola_mm']:6.2f} "
                     + " ".join(f"{r['loads_N'][a]:8.1f}" for a in at)
                     + f" {r['min_load_after_limit_N']:8.1f} {r['min_w_mm']:6.2f} "
                     f"{r['wall_s']:8.1f}")
    lines.append("checks: |P - hinge reaction| / max P <= "
                 f"{max(r['equilibrium_error'] for r in rows):.1e}; largest change of a monitored u_x "
                 "in one increment over its neighbours' mean: "
                 f"{max(r['largest_step_ratio'] for r in rows):.3f} (>> 1: a jump, snap-back); "
                 f"mirror-pair asymmetry <= {max(r['asymmetry_mm'] for r in rows):.1e} mm")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", type=int, nargs="+", default=[8, 16, 32],
                    help="n of the n x n meshes (even)")
    ap.add_argument("--inc", type=float, default=0.25, help="fixed increment of w (mm)")
    ap.add_argument("--w-end", type=float, default=W_END)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--csv", type=Path, help="write the last mesh's curve (w_mm, P_N) here")
    ap.add_argument("--reference", action="store_true", help=f"also write {REFERENCE.name}")
    ap.add_argument("--keep", type=Path, help="run ccx in this folder and keep the files")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if cc.ccx_available() is None:
        print("ccx not found (Debian: apt-get install calculix-ccx): skipped")
        return 0
    rows = [run(n, a.inc, a.w_end, a.threads, a.keep) for n in a.mesh]
    last = rows[-1]
    comment = (f"CalculiX {cc.ccx_version()} S8R {last['mesh']} full panel, NLGEOM, displacement "
               f"control, fixed increments of {a.inc:g} mm; python "
               f"benchmarks/calculix_hinged_roof.py --mesh {last['n']} --inc {a.inc:g}"
               + (f" --threads {a.threads}" if a.threads != 1 else "") + " --reference")
    if a.csv:
        write_csv(a.csv, last, comment)
    if a.reference:
        write_csv(REFERENCE, last, comment)
    if a.json:
        print(json.dumps([{k: v for k, v in r.items() if k != "curve"} for r in rows], indent=2))
    else:
        print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
