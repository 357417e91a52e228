"""Command line: ``sphshell run CASE [--out DIR]``, ``check CASE``, ``plot DIR``, ``schema``.

Bad input is one line on stderr naming the file, the key and what was expected, exit code 2,
and nothing written to DIR.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
from pathlib import Path

from . import __version__
from .boundary import BoundaryError
from .case import CaseError, case_json_schema, load_case
from .model import ModelError


def _build(path: Path, case=None):
    from .build import build_case
    case = case if case is not None else load_case(path)
    try:
        built = build_case(case, path)
    except (ModelError, BoundaryError) as exc:
        raise CaseError(path, "", str(exc)) from None
    for w in built.warnings:
        print(f"warning: {path}: {w}", file=sys.stderr)
    return built


def cmd_run(args) -> int:
    from .checkpoint import CheckpointError
    from .jit import start_early
    from .runner import RunDiverged, format_summary, run_analysis
    case = load_case(args.case)
    start_early(case)  # first run after an install: compile beside the model's set-up
    built = _build(args.case, case)
    out = args.resume or args.out or Path("results") / args.case.stem
    try:
        summary = run_analysis(built, out, progress=not args.quiet, resume=args.resume is not None,
                           checkpoint_every=args.checkpoint_every)
    except RunDiverged as exc:
        print(f"error: {args.case}: {exc}", file=sys.stderr)
        print(f"the last good state is in {out}/ (history.csv, fields.pvd, checkpoint.npz)",
              file=sys.stderr)
        return 3
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write the results in {out}: {exc.strerror or exc} "
              f"({exc.filename or ''}); the last checkpoint stays usable", file=sys.stderr)
        return 4
    print(format_summary(summary))
    print(f"results in {out}/ (history.csv, summary.json, fields.pvd, plots/)")
    return 130 if summary["status"] == "interrupted" else 0


def cmd_check(args) -> int:
    from .explicit import ExplicitSettings, ExplicitSolver
    from .runner import model_summary
    built = _build(args.case)
    settings = built.settings or ExplicitSettings(duration=1.0)
    explicit = built.case.analysis == "explicit"
    # the global time-step estimate (Lanczos on the internal force) only for what is printed
    solver = ExplicitSolver(built.model, built.conditions, settings, global_estimate=explicit)
    s = model_summary(built, solver)
    print(f"{args.case}: valid ({built.case.name}, {built.case.analysis})")
    print(f"  particles            {s['particles']}")
    print(f"  neighbours/particle  min {s['neighbours_min']}, mean {s['neighbours_mean']:.1f}, "
          f"max {s['neighbours_max']}")
    if explicit:
        _print_explicit_estimates(s)
    print(f"  memory               {s['memory_bytes'] / 1e6:.1f} MB")
    if not explicit:  # a static or buckle run has no time step; its cost is not estimated
        print(f"  (a {built.case.analysis} analysis: no time step; run it to see its cost)")
    print("  sets                 " + ", ".join(f"{k} ({len(v)})" for k, v in built.sets.items()))
    return 0


def _print_explicit_estimates(s: dict):
    print(f"  time step            {s['dt']:.4g} (safety {s['safety_factor']}, governed by "
          f"{s['dt_governing']}: membrane {s['dt_membrane']:.3g}, shear {s['dt_shear']:.3g}, "
          f"rotation {s['dt_rotation']:.3g}, global {s['dt_global']:.3g} with damping ratio "
          f"{s['dt_damping_ratio']:.2g})")
    print(f"  steps                {s['steps']}")
    print(f"  run time estimate    {s['run_time_estimate_s']:.0f} s on {s['threads']} thread(s)")


def cmd_plot(args) -> int:
    from .results import make_plots, read_history
    d = args.dir
    try:
        header, data = read_history(d / "history.csv")
        summary = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        print(f"{d}: not a sphshell results directory ({exc})", file=sys.stderr)
        return 2
    for f in make_plots(d, header, data, summary.get("plots", []), summary.get("case", "")):
        print(f)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sphshell", description="SPH shell buckling solver")
    ap.add_argument("--version", action="version", version=f"sphshell {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a case file")
    p.add_argument("case", type=Path)
    p.add_argument("--out", type=Path, default=None, help="results directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run whose results (and checkpoint) are in DIR")
    p.add_argument("--checkpoint-every", type=float, default=30.0, metavar="SECONDS",
                   help="wall time between checkpoints (default 30)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("check", help="validate a case and print the model summary")
    p.add_argument("case", type=Path)
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("plot", help="redraw the plots of a results directory")
    p.add_argument("dir", type=Path)
    p.set_defaults(func=cmd_plot)
    p = sub.add_parser("schema", help="print the JSON Schema of case files")
    p.set_defaults(func=lambda a: print(case_json_schema()) or 0)
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except CaseError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def console_main() -> None:
    """The ``sphshell`` command: :func:`main`, then, once it has returned, what the interpreter's
    exit does that matters (wait for the threads that are not daemons, such as a field file
    still being written; flush the logs and the streams), and the process ends without the
    interpreter's teardown of the compiled kernels' modules, which costs about 0.4 s after a
    run. An exception leaves the usual way (traceback, teardown)."""
    code = main()
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(code or 0))


if __name__ == "__main__":
    console_main()
