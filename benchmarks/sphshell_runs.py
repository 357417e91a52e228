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
