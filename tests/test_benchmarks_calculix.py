"""The CalculiX deck writer of benchmarks/calculix_column.py (no ccx needed), and, where ccx is
installed, a short real run (slow)."""

import importlib.util
import math
import re
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("calculix_column",
                                               ROOT / "benchmarks" / "calculix_column.py")
cc = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("calculix_column", cc)
_spec.loader.exec_module(cc)


def _section(deck: str, keyword: str) -> list[str]:
    """Data lines after the first line starting with ``keyword`` up to the next keyword."""
    lines = deck.splitlines()
    i = next(n for n, s in enumerate(lines) if s.upper().startswith(keyword))
    out = []
    for s in lines[i + 1:]:
        if s.startswith("*"):
            break
        out.append(s)
    return out


def _ids(lines):
    return [int(v) for s in lines for v in s.split(",") if v.strip()]


@pytest.mark.parametrize("nx, ny", [(12, 2), (5, 3)])
def test_static_deck_counts_sets_and_steps(nx, ny):
    deck = cc.static_deck(nx, ny)
    nodes = _section(deck, "*NODE, NSET=NALL")
    elems = _section(deck, "*ELEMENT, TYPE=S8R")
    n_expected = (2 * nx + 1) * (2 * ny + 1) - nx * ny
    assert len(nodes) == n_expected and len(elems) == nx * ny
    ids = {int(s.split(",")[0]) for s in nodes}
    for s in elems:
        conn = [int(v) for v in s.split(",")[1:]]
        assert len(conn) == 8 and set(conn) <= ids
    coords = {int(s.split(",")[0]): [float(v) for v in s.split(",")[1:]] for s in nodes}
    fixed, loaded = _ids(_section(deck, "*NSET, NSET=FIXED")), _ids(
        _section(deck, "*NSET, NSET=LOADED"))
    assert len(fixed) == len(loaded) == 2 * ny + 1
    assert all(abs(coords[k][0]) < 1e-12 for k in fixed)
    assert all(abs(coords[k][0] - cc.L) < 1e-9 for k in loaded)
    # imperfection: 0 at the ends, w0 = L/1000 at mid-span
    zmax = max(c[2] for c in coords.values())
    assert math.isclose(zmax, cc.L / 1000.0, rel_tol=1e-9)
    assert all(abs(coords[k][2]) < 1e-12 for k in fixed + loaded)
    # one step, NLGEOM static, clamped ends, 60 mm along -x on the loaded edge
    assert deck.count("*STEP") == 1 and deck.count("*END STEP") == 1
    assert deck.index("*STEP") < deck.index("*END STEP")
    assert re.search(r"^\*STEP, NLGEOM", deck, re.M) and "*STATIC" in deck
    assert "FIXED, 1, 6" in deck and "LOADED, 2, 6" in deck and "LOADED, 1, 1, -60" in deck
    assert "*SHELL SECTION, ELSET=EALL, MATERIAL=STEEL\n5\n" in deck
    assert "*ELASTIC\n210000, 0.3\n" in deck


def test_buckle_deck_unit_edge_load():
    nx, ny = 10, 2
    deck = cc.buckle_deck(nx, ny)
    assert "*BUCKLE" in deck and "NLGEOM" not in deck and deck.count("*END STEP") == 1
    assert max(abs(float(s.split(",")[3])) for s in _section(deck, "*NODE, NSET=NALL")) == 0.0
    loads = [s.split(",") for s in _section(deck, "*CLOAD")]
    assert len(loads) == 2 * ny + 1 and all(int(d) == 1 for _, d, _ in loads)
    assert math.isclose(sum(float(v) for _, _, v in loads), -1.0, rel_tol=1e-12)


def test_dat_parsers_on_a_sample():
    dat = """
 total force (fx,fy,fz) for set LOADED and time  0.5000000E+00

       -2.000000E+04  1.0E-10 -2.0E-09

 displacements (vx,vy,vz) for set MIDSPAN and time  0.5000000E+00

        32 -1.000000E+00  0.000000E+00  3.500000E+01

     B U C K L I N G   F A C T O R   O U T P U T

 MODE NO       BUCKLING
                FACTOR

      1   0.2183450E+05
      2   0.4400000E+05

"""
    assert cc.parse_reactions(dat) == [(0.5, -20000.0)]
    assert cc.parse_displacements(dat) == [(0.5, [-1.0, 0.0, 35.0])]
    assert cc.parse_buckling_factors(dat) == [21834.5, 44000.0]


def test_script_skips_without_ccx(monkeypatch, capsys):
    monkeypatch.setattr(cc.shutil, "which", lambda name: None)
    assert cc.main([]) == 0
    assert "skipped" in capsys.readouterr().out
    assert cc.calculix_row() is None


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX (ccx) not installed")
def test_ccx_runs_buckle_and_nlgeom_on_the_chosen_mesh():
    b = cc.buckling_load(12, 2)
    assert abs(b["error"]) < 0.015  # 21 834.5 N, +1.13 % with CalculiX 2.20
    st = cc.static_run(12, 2)
    assert st["increments"] > 20
    assert abs(st["force_at_end_N"] / cc.ELASTICA_60 - 1.0) < 0.02  # 25 524 N
    assert st["midspan_deflection_at_end_mm"] > 50.0


def _dynamic_module():
    spec = importlib.util.spec_from_file_location(
        "calculix_column_dynamic", ROOT / "benchmarks" / "calculix_column_dynamic.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_dynamic_deck_has_mass_damping_and_the_smooth_ramp():
    dyn = _dynamic_module()
    deck = dyn.dynamic_deck(10, 2, 1e-4, 1043.0, points=61)
    assert "*DENSITY\n7.85e-09" in deck and "*DAMPING, ALPHA=1043, BETA=0" in deck
    assert "*DYNAMIC, DIRECT\n0.0001, 0.03" in deck and "*STEP, NLGEOM" in deck
    ramp = [float(v) for s in _section(deck, "*AMPLITUDE") for v in s.split(",")]
    t, a = ramp[0::2], ramp[1::2]
    assert len(t) == 61 and t[-1] == pytest.approx(0.03) and a[-1] == pytest.approx(1.0)
    assert a[30] == pytest.approx(0.5)  # the quintic is symmetric about mid-ramp
    assert "*DAMPING" not in dyn.dynamic_deck(10, 2, 1e-4, 0.0, points=61)


@pytest.mark.skipif(shutil.which("ccx") is None, reason="ccx (calculix-ccx) not installed")
def test_dynamic_column_overshoots_in_calculix_too(tmp_path):
    """A coarse, quick version of the reference run: the FE column overshoots the static
    critical load by more than 50 % at the 30 ms ramp, as the SPH run does (34 kN)."""
    dyn = _dynamic_module()
    assert dyn.main(["--nx", "10", "--ny", "2", "--dt", "1e-4", "--points", "61",
                     "--out", str(tmp_path)]) == 0
    import numpy as np
    d = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    assert d[-1, 1] == pytest.approx(60.0, rel=1e-6)
    assert d[:, 2].max() > 1.5 * cc.P_EULER
    assert d[np.argmax(d[:, 2]), 1] < 1.0  # at the first buckling, below 1 mm


def test_scordelis_lo_decks_carry_the_whole_weight(tmp_path):
    """benchmarks/calculix_scordelis_lo.py: the consistent nodal forces of its cload deck add up
    to the roof's weight 90 R (80 deg) L / 4 on the quarter model (no ccx needed)."""
    import subprocess
    script = ROOT / "benchmarks" / "calculix_scordelis_lo.py"
    for load in ("grav", "cload"):
        r = subprocess.run([sys.executable, str(script), "quarter", "S8R", "4", load],
                           cwd=tmp_path, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    grav = (tmp_path / "sl_quarter_S8R_4.inp").read_text()
    assert "GRAV" in grav.upper()
    cload = (tmp_path / "sl_quarter_S8R_4_cload.inp").read_text()
    forces = [float(s.split(",")[2]) for s in _section(cload, "*CLOAD") if s.strip()]
    total = 90.0 * 25.0 * math.radians(80.0) * 50.0 / 4.0
    # the quadratic elements' mid-surface is a little shorter than the arc: -1e-6 at N = 4
    assert abs(sum(forces)) == pytest.approx(total, rel=1e-5)


def test_pinched_hemisphere_deck_has_the_four_quarter_loads(tmp_path):
    """benchmarks/calculix_pinched_hemisphere.py writes a quarter deck with the halved loads
    (+1 along x at (R, 0, 0), -1 along y at (0, R, 0)) and the symmetry constraints."""
    import subprocess
    script = ROOT / "benchmarks" / "calculix_pinched_hemisphere.py"
    r = subprocess.run([sys.executable, str(script), "S8R", "4", "quarter"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    deck = r.stdout
    loads = [s.replace(" ", "").split(",") for s in _section(deck, "*CLOAD") if s.strip()]
    assert sorted((int(d), float(v)) for _, d, v in loads) == [(1, 1.0), (2, -1.0)]
    assert "*BOUNDARY" in deck.upper()


@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX (ccx) not installed")
def test_hinged_roof_calculix_run_passes_the_limit_point(tmp_path):
    """benchmarks/calculix_hinged_roof.py on 4 x 4 S8R to 14 mm (0.2 s): displacement control
    passes the limit point (measured 2276 N at 10 mm on this mesh; 64 x 64: 2216.1 N at
    10.86 mm, the reference) and the hinge reactions balance the load."""
    import subprocess
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "calculix_hinged_roof.py"),
                        "--mesh", "4", "--w-end", "14", "--inc", "1", "--json"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import json
    row = json.loads(r.stdout)[0]
    assert 2200.0 < row["limit_load_N"] < 2300.0 and 9.0 < row["limit_w_mm"] < 12.0
    assert row["equilibrium_error"] < 1e-5 and row["asymmetry_mm"] < 1e-6


def _load_module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("quadratic", [True, False])
def test_plate_buckling_edge_loads_are_the_unit_tractions(quadratic):
    """benchmarks/calculix_plate_buckling.py: the consistent nodal forces of each edge add up
    to 1 MPa x t x b = 100 N (compression: x edges only, pushing in; shear: all four edges,
    no net force), also on a graded mesh (no ccx needed)."""
    import numpy as np
    pb = _load_module("calculix_plate_buckling")
    for grade in (0.0, 0.9):
        comp = np.array(list(pb.loads("compression", 4, quadratic, grade=grade).values()))
        assert np.abs(comp[:, 0]).sum() == pytest.approx(200.0) and np.allclose(comp[:, 1], 0)
        assert comp[:, 0].sum() == pytest.approx(0.0, abs=1e-9)
        shear = np.array(list(pb.loads("shear", 4, quadratic, grade=grade).values()))
        assert shear.sum(axis=0) == pytest.approx([0.0, 0.0], abs=1e-9)
        assert np.abs(shear).sum() == pytest.approx(400.0)


@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX (ccx) not installed")
def test_plate_buckling_calculix_run_gives_the_soft_support_value():
    """10 x 10 S8R, simply supported (w = 0 only): k = 3.9635 (converged 3.9653, 0.87 % under
    the Kirchhoff 4: the soft support of a Reissner-Mindlin plate)."""
    pb = _load_module("calculix_plate_buckling")
    row = pb.run("ss_compression", 10)
    assert row["k"][0] == pytest.approx(3.9635, rel=1e-3)


def test_nonlinear_hemisphere_deck_has_the_halved_quarter_loads():
    """benchmarks/calculix_hemisphere_nonlinear.py: the quarter deck carries P_MAX / 2 = 200
    outward along x and inward along y, under NLGEOM (no ccx needed)."""
    hn = _load_module("calculix_hemisphere_nonlinear")
    deck = hn.deck(2)
    loads = [s.replace(" ", "").split(",") for s in _section(deck, "*CLOAD") if s.strip()]
    assert sorted((int(d), float(v)) for _, d, v in loads) == [(1, 200.0), (2, -200.0)]
    assert "NLGEOM" in deck.upper()


def test_mesh_choice_falls_back_to_the_closest_candidate(monkeypatch):
    """S8R converges to slightly below the Euler load (shear), so a sphshell error smaller than
    that has no mesh to match: the closest candidate is chosen (it raised until session 12)."""
    errors = {(4, 2): 0.07, (8, 2): 0.02, (50, 5): 3e-4, (100, 5): -1.4e-3}
    monkeypatch.setattr(cc, "buckling_load", lambda nx, ny, threads=1: {
        "mesh": f"{nx}x{ny}", "nx": nx, "ny": ny, "error": errors[(nx, ny)]})
    chosen, tried = cc.choose_mesh(2e-4, candidates=list(errors))
    assert chosen["mesh"] == "50x5" and len(tried) == 4
    chosen, tried = cc.choose_mesh(0.03, candidates=list(errors))
    assert chosen["mesh"] == "8x2" and len(tried) == 2
