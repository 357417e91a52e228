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
