"""The benchmark script runs (tiny size); performance itself is measured by the benchmark."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_step_cost_benchmark_runs_on_a_tiny_size():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "step_cost.py"), "--tiny",
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert "ns_per_pair_1thread" in data and "speedup_2threads" in data
    assert {r["shape"] for r in data["sizes"]} == {"plate", "cylinder"}
    assert data["reference_shape"] == "plate" and data["curved"]["reference_shape"] == "cylinder"


def test_arch_static_variant_is_a_valid_static_case(tmp_path):
    """paper_cases.py's static variants of the arch ladder parse as static analyses."""
    import importlib.util
    from sphshell.case import load_case
    spec = importlib.util.spec_from_file_location("paper_cases",
                                                  ROOT / "benchmarks" / "paper_cases.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    for size in mod.ARCH_LADDER:
        src = ROOT / "examples" / "semicircular_arch" / f"arch_{size}.toml"
        case = load_case(mod.static_variant(src, tmp_path))
        assert case.analysis == "static" and case.name.endswith("_static")
        assert (ROOT / "examples" / "semicircular_arch" / f"arch_{size}_30ms.toml").exists()


def test_hourglass_normal_scaling_study_reproduces_the_tangent(tmp_path):
    """benchmarks/hourglass_normal_scaling.py on a coarse roof: its pair-by-pair hourglass map
    reproduces the tangent's hourglass part, beta = 1 is sphshell's own linear answer with the
    isotropic penalty and beta = t^2/12r^2 the one with hourglass_normal = "bending" (the
    solver's compiled penalty and tangent against the study's independent linear algebra)."""
    import numpy as np
    import pytest

    from sphshell.build import build_case
    from sphshell.case import load_case
    from sphshell.runner import run_analysis
    root = Path(__file__).resolve().parents[1]
    text = (root / "examples" / "scordelis_lo_roof.toml").read_text()
    case = tmp_path / "roof.toml"
    case.write_text(text.replace("n_arc = 41", "n_arc = 9").replace("n_axial = 49", "n_axial = 11"))
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "hourglass_normal_scaling.py"),
                        str(case), "--probe", "free_edge_middle:ux", "--scale", "-1000",
                        "--beta", "1", "0", "bending"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert float(lines[0].split("reproduced to ")[1]) < 1e-10
    beta1, beta0, bending = (float(line.split("= ")[-1]) for line in lines[1:4])
    for normal, expected in (("membrane", beta1), ("bending", bending)):
        variant = tmp_path / f"roof_{normal}.toml"
        variant.write_text(case.read_text().replace(
            "gradient_order = 2\n", f'gradient_order = 2\nhourglass_normal = "{normal}"\n'))
        run_analysis(build_case(load_case(variant), variant), tmp_path / normal, progress=False)
        h = np.genfromtxt(tmp_path / normal / "history.csv", delimiter=",", names=True)
        assert expected == pytest.approx(float(h["free_edge_deflection"][-1]), rel=1e-3)
    assert abs(bending / beta1 - 1) > 0.01 and abs(bending / beta0 - 1) > 1e-4
