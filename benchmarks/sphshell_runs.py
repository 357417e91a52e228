"""One sphshell run of a case file in a fresh Python process, timed end to end (shared by the
benchmark scripts, so that every row times the same thing: start-up, JIT or cache load, model
set-up, solver and output)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_description() -> dict:
    """The CPU the figures come from: model name, cores, vector extensions (Linux /proc/cpuinfo;
    elsewhere what platform tells). The same code's step cost differed 1.5-1.7x between two
    machines of this project (session 12), so every benchmark output names its CPU."""
    import platform
    info = {"model": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "vector": None, "family_model": None, "mhz": None}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    info["model"] = fields.get("model name", info["model"])
    # family / model numbers and clock: a virtual machine may name only the vendor ("AMD EPYC";
    # family 23, model 49 is Zen 2)
    info["family_model"] = f"{fields.get('cpu family', '?')}/{fields.get('model', '?')}"
    info["mhz"] = float(fields["cpu MHz"]) if "cpu MHz" in fields else None
    flags = set(fields.get("flags", "").split())
    info["vector"] = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), None)
    return info


def cpu_line(cpu: dict) -> str:
    """cpu_description() as the benchmarks print it."""
    return (f"CPU {cpu['model']} (family/model {cpu['family_model']}, {cpu['mhz']} MHz, "
            f"{cpu['cores']} cores, {cpu['vector']})")


def run_with_summary(case: Path):
    """(wall time in s, summary.json as a dict) of ``sphshell run CASE --quiet``, with this
    checkout's src/ first on the path; a failed run stops the benchmark with its stderr."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "src"), env.get("PYTHONPATH"))
                                        if p)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "sphshell.cli", "run", str(case), "--out", out,
                            "--quiet"], capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"{case} failed:\n{r.stderr}")
        return wall, json.loads((Path(out) / "summary.json").read_text())
