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
