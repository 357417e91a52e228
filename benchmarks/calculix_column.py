"""The Euler column solved by CalculiX, next to sphshell's run (performance issue, item e).

Lin et al. (2013) Sec 5.1: a clamped steel strip L = 200, b = 10, h = 5 mm, E = 210000 MPa,
nu = 0.3, shortened by 60 mm; Euler load 4 pi^2 E I / L^2 = 21 589.8 N (I = b h^3 / 12).

The script writes CalculiX decks for S8R shells on an nx x ny mesh (x along the length, y across
the width, the strip in the z = 0 plane):

* a *BUCKLE deck: both end edges clamped, a unit axial compression on the x = L edge (consistent
  nodal forces), so that the first buckling factor is the buckling load in N. (A prescribed unit
  shortening as the buckling load does not work in CalculiX 2.20: the factors came out clustered
  about 1, unrelated to the column.)
* a *STATIC, NLGEOM deck: the same supports, the x = L edge displaced by 60 mm along -x with
  automatic incrementation (initial increment 0.12 mm, at most MAX_INCREMENT of the step), and the
  node coordinates perturbed by sphshell's imperfection w(x) = w0 (1 - cos 2 pi x / L) / 2 with
  w0 = L / 1000 = 0.2 mm (the analytic first clamped mode; CalculiX has no *IMPERFECTION keyword,
  so the geometry itself is written perturbed).

"Clamped" is all six degrees of freedom of every node of an end edge fixed (as for the S8R 100 x 5
reference curve in examples/references/); the loaded edge is left free along x only. Fixing only
the translations is not a clamp in CalculiX (a pinned column's modes came out).

The mesh is chosen to match sphshell's critical-load accuracy: *BUCKLE is run on a ladder of
meshes (CANDIDATES, coarsest first) and the coarsest whose buckling load is within the error of
sphshell's detected critical load (read from its summary.json; 1.38 % for the 50 x 5 run) of the
Euler load is taken for the timed NLGEOM run. S8R converges from above (10 x 2: +1.46 %,
12 x 2: +1.13 %, 100 x 5: -0.14 %). The same critical-load fit as sphshell's
(sphshell.verification.critical_load_from_postbuckling) is applied to the CalculiX path too.

The increment cap matters for the wall time but not the answer: on 12 x 2, caps of 0.005 / 0.02 /
0.05 of the step took 203 / 57 / 29 increments, ~8.4 / 2.0 / 1.1 s, all with the same force at
60 mm; without a cap (or 0.1) ccx stays on the straight, unbuckled branch (1.9 MN at 60 mm),
which static_run rejects. MAX_INCREMENT = 0.02 (1.2 mm) keeps ~30 points in the fitting window.
ccx runs on one thread (OMP_NUM_THREADS=1), as sphshell does for 250 particles; the ratio is the
NLGEOM static ccx wall time over sphshell's end-to-end wall time (warm Numba cache).

    python benchmarks/calculix_column.py [--json] [--mesh NXxNY] [--no-sphshell]

Without ``ccx`` on PATH (Debian: apt-get install calculix-ccx) it prints that the row is skipped
and exits 0. Units mm, N, MPa, s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # benchmarks/, also when imported
from sphshell_runs import run_with_summary  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SPHSHELL_CASE = ROOT / "examples" / "euler_column.toml"

L, B, H, E, NU = 200.0, 10.0, 5.0, 210000.0, 0.3
P_EULER = 4.0 * math.pi ** 2 * E * (B * H ** 3 / 12.0) / L ** 2  # 21 589.8 N
SHORTENING = 60.0
W0 = L / 1000.0  # imperfection amplitude, as in examples/euler_column.toml
MAX_INCREMENT = 0.02  # of the step (1.2 mm); see the module docstring
ELASTICA_60 = 25453.0  # inextensible clamped elastica at 60 mm (examples/references/README.md)
SPHSHELL_CRITICAL_ERROR = 2e-4  # fallback when sphshell is not run: -0.02 % (21 586.5 N,
# 50 x 5, session 12; 21 292 N, -1.38 %, in an earlier session)
# two elements across the width at least: with one, the reduced-integration S8R strip has
# spurious zero-energy modes and *BUCKLE returns loads near 0 (2x1 ... 20x1 all did)
CANDIDATES = [(4, 2), (5, 2), (6, 2), (8, 2), (10, 2), (12, 2), (16, 2), (20, 2), (25, 2),
              (50, 5), (100, 5)]


def ccx_available() -> str | None:
    return shutil.which("ccx")


# ---------------------------------------------------------------------------------------------
# decks

def node_id(i: int, j: int, nx: int) -> int:
    """Node on the half-spacing grid (i = 0..2 nx along x, j = 0..2 ny across)."""
    return j * (2 * nx + 1) + i + 1


def s8r_mesh(nx: int, ny: int, w0: float = 0.0):
    """Nodes {id: (x, y, z)} and S8R connectivities of the strip; z = w0 (1 - cos 2 pi x/L)/2."""
    nodes = {}
    for j in range(2 * ny + 1):
        for i in range(2 * nx + 1):
            if i % 2 and j % 2:
                continue  # element centres: S8R has no centre node
            x, y = L * i / (2 * nx), B * j / (2 * ny)
            nodes[node_id(i, j, nx)] = (x, y, 0.5 * w0 * (1.0 - math.cos(2.0 * math.pi * x / L)))
    elements = []
    for ej in range(ny):
        for ei in range(nx):
            i, j = 2 * ei, 2 * ej
            corners = [(i, j), (i + 2, j), (i + 2, j + 2), (i, j + 2)]  # anticlockwise: +z
            mids = [(i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)]
            elements.append([node_id(a, b, nx) for a, b in corners + mids])
    return nodes, elements


def _lines_of_ids(ids, per_line: int = 16) -> str:
    ids = list(ids)
    return "\n".join(", ".join(str(k) for k in ids[n:n + per_line])
                     for n in range(0, len(ids), per_line))


def _model(nx: int, ny: int, w0: float) -> str:
    nodes, elements = s8r_mesh(nx, ny, w0)
    x0 = [node_id(0, j, nx) for j in range(2 * ny + 1)]
    x1 = [node_id(2 * nx, j, nx) for j in range(2 * ny + 1)]
    mid = node_id(nx, ny, nx) if (nx % 2 == 0 or ny % 2 == 0) else node_id(nx, ny + 1, nx)
    out = [f"** Euler column (Lin et al. 2013, Sec 5.1), S8R {nx} x {ny}, units mm N MPa",
           "*NODE, NSET=NALL"]
    out += [f"{k}, {x:.10g}, {y:.10g}, {z:.10g}" for k, (x, y, z) in nodes.items()]
    out.append("*ELEMENT, TYPE=S8R, ELSET=EALL")
    out += [f"{n + 1}, " + ", ".join(str(k) for k in conn) for n, conn in enumerate(elements)]
    out += ["*NSET, NSET=FIXED", _lines_of_ids(x0), "*NSET, NSET=LOADED", _lines_of_ids(x1),
            "*NSET, NSET=MIDSPAN", str(mid),
            "*MATERIAL, NAME=STEEL", "*ELASTIC", f"{E:g}, {NU:g}",
            "*SHELL SECTION, ELSET=EALL, MATERIAL=STEEL", f"{H:g}"]
    return "\n".join(out) + "\n"


def _supports() -> str:
    """Both end edges clamped (all six DOFs); the loaded edge is left free along x."""
    return "*BOUNDARY\nFIXED, 1, 6\nLOADED, 2, 6\n"


def _edge_forces(nx: int, ny: int, total: float) -> str:
    """*CLOAD of a uniform axial compression ``total`` on the x = L edge: the consistent nodal
    forces of quadratic edges (1/6, 2/3, 1/6 of each element's share)."""
    w = [0.0] * (2 * ny + 1)
    for e in range(ny):
        w[2 * e] += 1.0 / 6.0
        w[2 * e + 1] += 2.0 / 3.0
        w[2 * e + 2] += 1.0 / 6.0
    return "*CLOAD\n" + "\n".join(f"{node_id(2 * nx, j, nx)}, 1, {-total * w[j] / ny:.12g}"
                                   for j in range(2 * ny + 1)) + "\n"


def buckle_deck(nx: int, ny: int, modes: int = 2) -> str:
    """*BUCKLE under a unit axial compression, so that the buckling factors are loads in N.

    The reference load is a force, not the prescribed shortening of the static deck: with a
    nonzero *BOUNDARY as the only load, CalculiX 2.20 *BUCKLE returned factors clustered about 1
    that have nothing to do with the column (checked on this mesh ladder)."""
    return (_model(nx, ny, 0.0) + f"*STEP\n*BUCKLE\n{modes}\n" + _supports()
            + _edge_forces(nx, ny, 1.0) + "*NODE PRINT, NSET=MIDSPAN\nU\n*END STEP\n")


def static_deck(nx: int, ny: int, w0: float = W0, shortening: float = SHORTENING,
                initial: float = 0.002, max_increment: float = MAX_INCREMENT) -> str:
    """NLGEOM static, displacement control to ``shortening`` over step time 1 (auto increments)."""
    return (_model(nx, ny, w0)
            + "*STEP, NLGEOM, INC=100000\n*STATIC\n"
            + f"{initial:g}, 1.0, 1e-8, {max_increment:g}\n" + _supports()
            + f"*BOUNDARY\nLOADED, 1, 1, {-shortening:.10g}\n"
            + "*NODE PRINT, NSET=LOADED, TOTALS=ONLY\nRF\n"
            + "*NODE PRINT, NSET=MIDSPAN\nU\n*END STEP\n")


# ---------------------------------------------------------------------------------------------
# running and parsing

def run_ccx(deck: str, workdir: Path, job: str = "job", threads: int = 1,
            timeout: float = 3600.0) -> tuple[float, str]:
    """Write ``deck`` to workdir/job.inp, run ccx there; wall seconds and the .dat text."""
    workdir = Path(workdir)
    (workdir / f"{job}.inp").write_text(deck)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), CCX_NPROC_EQUATION_SOLVER=str(threads),
               CCX_NPROC_STIFFNESS=str(threads), CCX_NPROC_RESULTS=str(threads))
    t0 = time.perf_counter()
    r = subprocess.run(["ccx", "-i", job], cwd=workdir, capture_output=True, text=True, env=env,
                       timeout=timeout)
    wall = time.perf_counter() - t0
    dat = workdir / f"{job}.dat"
    text = dat.read_text() if dat.exists() else ""
    if r.returncode != 0 or "*ERROR" in r.stdout or not text:
        tail = "\n".join((r.stdout + r.stderr).splitlines()[-20:])
        raise RuntimeError(f"ccx failed in {workdir} (rc {r.returncode}):\n{tail}")
    return wall, text


_FLOAT = r"[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?"


def _blocks(dat: str, title: str):
    """(time, rows of floats) for each .dat block whose header starts with ``title``."""
    out = []
    pat = re.compile(rf"^\s*{re.escape(title)}.*?time\s+({_FLOAT})\s*$", re.M)
    heads = list(pat.finditer(dat))
    for n, m in enumerate(heads):
        end = heads[n + 1].start() if n + 1 < len(heads) else len(dat)
        rows = []
        for line in dat[m.end():end].splitlines():
            vals = re.findall(_FLOAT, line)
            if line.strip() and vals and not re.search(r"[a-df-zA-DF-Z]", line):
                rows.append([float(v) for v in vals])
            elif rows:
                break
        out.append((float(m.group(1)), rows))
    return out


def parse_buckling_factors(dat: str) -> list[float]:
    m = re.search(r"B U C K L I N G\s+F A C T O R\s+O U T P U T(.*?)(?:\n\s*\n\s*\n|\Z)", dat,
                  re.S)
    if not m:
        raise ValueError("no buckling factors in the .dat file")
    factors = []
    for line in m.group(1).splitlines():
        vals = line.split()
        if len(vals) == 2 and vals[0].isdigit():
            factors.append(float(vals[1]))
    return factors


def parse_reactions(dat: str) -> list[tuple[float, float]]:
    """(step time, total x reaction) for each printed increment."""
    return [(t, rows[0][0]) for t, rows in _blocks(dat, "total force (fx,fy,fz)") if rows]


def parse_displacements(dat: str) -> list[tuple[float, list[float]]]:
    """(step time, [ux, uy, uz]) of the first node of each displacement block."""
    return [(t, rows[0][1:4]) for t, rows in _blocks(dat, "displacements (vx,vy,vz)") if rows]


def buckling_load(nx: int, ny: int, threads: int = 1) -> dict:
    with tempfile.TemporaryDirectory(prefix="ccx_buckle_") as d:
        wall, dat = run_ccx(buckle_deck(nx, ny), Path(d), "buckle", threads)
    load = parse_buckling_factors(dat)[0]  # unit reference load: the factor is the load
    return {"mesh": f"{nx}x{ny}", "nx": nx, "ny": ny, "buckling_load_N": load,
            "error": load / P_EULER - 1.0, "wall_s": wall}


def static_run(nx: int, ny: int, threads: int = 1, keep: Path | None = None, **kw) -> dict:
    """The NLGEOM deck through ccx: wall time, path (shortening, force, mid-span deflection)."""
    d = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="ccx_static_"))
    d.mkdir(parents=True, exist_ok=True)
    try:
        wall, dat = run_ccx(static_deck(nx, ny, **kw), d, "static", threads)
    finally:
        if keep is None:
            shutil.rmtree(d, ignore_errors=True)
    f = parse_reactions(dat)
    u = parse_displacements(dat)
    shortening = kw.get("shortening", SHORTENING)
    path = [(t * shortening, -rf, uz[2]) for (t, rf), (_, uz) in zip(f, u)]
    if not path or abs(path[-1][0] - shortening) > 1e-6 * shortening:
        raise RuntimeError(f"ccx static run stopped at {path[-1][0] if path else 0:g} mm")
    if shortening == SHORTENING and abs(path[-1][1] / ELASTICA_60 - 1.0) > 0.1:
        raise RuntimeError(f"ccx ended on the wrong branch: {path[-1][1]:.6g} N at 60 mm "
                           f"(elastica {ELASTICA_60:g} N); use a smaller max_increment")
    row = {"mesh": f"{nx}x{ny}", "wall_s": wall, "increments": len(path),
           "force_at_end_N": path[-1][1], "midspan_deflection_at_end_mm": path[-1][2],
           "critical_load_fit_N": None, "path": path}
    try:  # the fit sphshell applies to its own explicit path, when sphshell is importable
        from sphshell.verification import critical_load_from_postbuckling
        w = [abs(p[2]) for p in path]
        row["critical_load_fit_N"] = critical_load_from_postbuckling(
            w, [p[1] for p in path], L, kw.get("w0", W0))[0]
    except (ImportError, ValueError):
        pass
    return row


def choose_mesh(tolerance: float, candidates=CANDIDATES, threads: int = 1):
    """Coarsest candidate whose |buckling load error| <= tolerance, else the most accurate one;
    all *BUCKLE rows tried. S8R converges to slightly below 4 pi^2 EI / L^2 (shear: -0.14 % at
    100 x 5, +0.03 % at 50 x 5), so an error of sphshell's below that (-0.02 % measured in
    session 12) has no CalculiX mesh to match: the run then uses the closest (until session 12
    this raised, and the benchmark's CalculiX row failed wherever ccx was installed)."""
    tried = []
    for nx, ny in candidates:
        row = buckling_load(nx, ny, threads)
        tried.append(row)
        if abs(row["error"]) <= tolerance:
            return row, tried
    return min(tried, key=lambda r: abs(r["error"])), tried


def sphshell_run(case: Path = SPHSHELL_CASE) -> dict:
    """sphshell end to end in a fresh process (as benchmarks/paper_cases.py times it)."""
    wall, summary = run_with_summary(case)
    crit = summary.get("critical_load") or {}
    err = crit.get("error") if crit.get("value") is not None else None  # else a message
    return {"wall_s": wall, "solver_s": summary.get("wall_time_s"),
            "critical_load_N": crit.get("value"), "critical_load_error": err}


def calculix_row(sphshell: dict | None = None, mesh: tuple[int, int] | None = None,
                 threads: int = 1, max_increment: float = MAX_INCREMENT) -> dict | None:
    """The whole comparison as one dict; None when ccx is not installed.

    ``sphshell``: a result of sphshell_run, or None to run sphshell here (twice: the first run
    fills the Numba cache, the second is timed). The CalculiX mesh is chosen from sphshell's
    critical-load error unless ``mesh`` is given.
    """
    if not ccx_available():
        return None
    if sphshell is None:
        sphshell_run()
        sphshell = sphshell_run()
    err = sphshell.get("critical_load_error")
    tolerance = abs(err) if err is not None else SPHSHELL_CRITICAL_ERROR
    if mesh is None:
        chosen, tried = choose_mesh(tolerance, threads=threads)
    else:
        chosen = buckling_load(*mesh, threads)
        tried = [chosen]
    st = static_run(chosen["nx"], chosen["ny"], threads, max_increment=max_increment)
    sph_wall = sphshell.get("wall_s")
    fit = st["critical_load_fit_N"]
    return {"ccx_version": ccx_version(), "threads": threads, "element": "S8R",
            "tolerance": tolerance, "tolerance_reached": abs(chosen["error"]) <= tolerance,
            "tolerance_source": "sphshell run" if err is not None
            else "SPHSHELL_CRITICAL_ERROR (sphshell's 50x5 value, not measured here)",
            "buckle_meshes": tried, "mesh": chosen["mesh"],
            "buckling_load_N": chosen["buckling_load_N"], "buckling_error": chosen["error"],
            "buckle_wall_s": chosen["wall_s"], "max_increment": max_increment,
            "static_wall_s": st["wall_s"], "static_increments": st["increments"],
            "critical_load_fit_N": fit,
            "critical_load_fit_error": fit / P_EULER - 1.0 if fit else None,
            "force_at_60_N": st["force_at_end_N"],
            "midspan_deflection_at_60_mm": st["midspan_deflection_at_end_mm"],
            "sphshell": sphshell, "sphshell_wall_s": sph_wall,
            "ratio_ccx_over_sphshell": st["wall_s"] / sph_wall if sph_wall else None}


def ccx_version() -> str | None:
    if not ccx_available():
        return None
    r = subprocess.run(["ccx", "-v"], capture_output=True, text=True)
    m = re.search(r"Version\s+(\S+)", r.stdout + r.stderr)
    return m.group(1) if m else None


def _f(v, fmt, width):
    return format(v, fmt) if v is not None else "-".rjust(width)


def format_row(r: dict) -> str:
    s = r["sphshell"]
    lines = [f"CalculiX {r['ccx_version']} ({r['threads']} thread), S8R; Euler load "
             f"{P_EULER:.1f} N; mesh = coarsest with |*BUCKLE error| <= "
             f"{100 * r['tolerance']:.2f} % (sphshell's critical-load error: "
             f"{r['tolerance_source']})" + ("" if r.get("tolerance_reached", True) else
                                            "; no candidate reaches it: the closest is used"),
             f"{'*BUCKLE mesh':>13s} {'P_cr (N)':>10s} {'error':>8s} {'wall (s)':>9s}"]
    for b in r["buckle_meshes"]:
        lines.append(f"{b['mesh']:>13s} {b['buckling_load_N']:10.1f} {100 * b['error']:+7.2f}% "
                     f"{b['wall_s']:9.2f}")
    err = s.get("critical_load_error")
    lines += ["",
              f"{'solver':34s} {'P_cr (N)':>10s} {'error':>8s} {'fit (N)':>9s} {'wall (s)':>9s}"
              f" {'F(60) (N)':>10s} {'ratio':>6s}",
              f"{'ccx ' + r['mesh'] + ' NLGEOM, ' + str(r['static_increments']) + ' incr':34s} "
              f"{r['buckling_load_N']:10.1f} {100 * r['buckling_error']:+7.2f}% "
              f"{_f(r['critical_load_fit_N'], '9.0f', 9)} {r['static_wall_s']:9.2f} "
              f"{r['force_at_60_N']:10.1f} {_f(r['ratio_ccx_over_sphshell'], '6.3f', 6)}",
              f"{'sphshell 50x5 explicit (end to end)':34s} "
              f"{_f(s.get('critical_load_N'), '10.1f', 10)} "
              f"{_f(100 * err if err is not None else None, '+7.2f', 7)}{'%' if err else ' '} "
              f"{'':>9s} "
              f"{_f(s.get('wall_s'), '9.2f', 9)}",
              "P_cr: ccx *BUCKLE of the mesh, sphshell's detected critical load; fit: the same "
              "post-buckling fit on the ccx path;",
              f"ratio = ccx NLGEOM wall / sphshell wall (warm); clamped elastica at 60 mm: "
              f"{ELASTICA_60:.0f} N"]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--mesh", help="skip the mesh choice, e.g. 12x2")
    ap.add_argument("--threads", type=int, default=1, help="ccx threads (default 1)")
    ap.add_argument("--max-increment", type=float, default=MAX_INCREMENT,
                    help="largest NLGEOM increment, fraction of the 60 mm step")
    ap.add_argument("--no-sphshell", action="store_true",
                    help="do not run sphshell (tolerance 1.38 %%, no ratio)")
    a = ap.parse_args(argv)
    if not ccx_available():
        print("ccx (CalculiX) not installed: CalculiX row skipped")
        return 0
    mesh = tuple(int(v) for v in a.mesh.lower().split("x")) if a.mesh else None
    sph = ({"wall_s": None, "solver_s": None, "critical_load_N": None,
            "critical_load_error": None} if a.no_sphshell else None)
    r = calculix_row(sph, mesh, a.threads, a.max_increment)
    print(json.dumps(r, indent=2) if a.json else format_row(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
