"""Run a built case and write its results (the contract of :mod:`sphshell.results`).

The history is appended row by row while the solver runs; fields are written at their interval;
Ctrl-C (KeyboardInterrupt) stops cleanly after the current chunk of steps and writes what was
computed so far, with ``"status": "interrupted"`` in summary.json.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from . import __version__
from .build import BuiltCase
from .case import HistorySpec
from .checkpoint import case_digest, load_checkpoint, restore, save_checkpoint
from .explicit import DivergenceError, ExplicitSolver
from .results import (FieldWriter, HistoryWriter, evaluate_history, history_columns, limit_load,
                      make_plots, read_history, write_json_atomic)
from .verification import critical_load_bilinear, critical_load_from_postbuckling


def history_requests(case):
    req = list(case.output.history)
    if not any(h.type == "energy" for h in req):
        req.append(HistorySpec(name="energy", type="energy"))
    return req


def model_summary(built: BuiltCase, solver: ExplicitSolver) -> dict:
    m = built.model
    counts = m.neighbours.counts
    nbytes = sum(getattr(m, f).nbytes for f in ("positions", "grad_weights", "pair_coords",
                                                "pair_kernel", "basis_ref")) \
        + m.neighbours.idx.nbytes * 3 + sum(a.nbytes for a in solver.ws.as_tuple())
    ts = solver.time_step
    return {
        "particles": m.n, "neighbours_min": int(counts.min()),
        "neighbours_mean": float(counts.mean()), "neighbours_max": int(counts.max()),
        "dt": ts.dt, "dt_governing": ts.governing, "dt_membrane": ts.membrane,
        "dt_shear": ts.shear, "dt_rotation": ts.rotation,
        "dt_power_iteration": ts.power_iteration, "safety_factor": ts.safety_factor,
        "rotary_inertia_scale": ts.rotary_inertia_scale, "steps": solver.nsteps,
        "threads": solver.threads, "memory_bytes": int(nbytes),
        # ~65 ns per particle-neighbour pair and step measured on one core (benchmarks/)
        "run_time_estimate_s": float(solver.nsteps * counts.sum() * 65e-9 / solver.threads),
    }


def _ke_ratio(header, data):
    """Largest kinetic/internal energy ratio once the internal energy is 1 % of its maximum."""
    if "energy_kinetic" not in header or len(data) == 0:
        return None
    ke = data[:, header.index("energy_kinetic")]
    ie = data[:, header.index("energy_internal")]
    sel = ie > 0.01 * ie.max() if ie.max() > 0 else slice(None)
    return float(np.max(ke[sel] / np.maximum(ie[sel], 1e-300))) if ie.max() > 0 else None


def _detect_loads(case, header, data) -> dict:
    out = {}
    col = {n: i for i, n in enumerate(header)}
    spec = case.output.critical_load
    if spec is not None:
        D, P = data[:, col[spec.displacement]], data[:, col[spec.load]]
        try:
            if spec.method == "clamped_column_elastica":
                w = data[:, col[spec.deflection]]
                Pc, npts = critical_load_from_postbuckling(np.abs(w), P, spec.length,
                                                           spec.imperfection)
                i = int(np.argmin(np.abs(np.abs(w) - 0.05 * spec.length)))
                out["critical_load"] = {"value": Pc, "method": spec.method, "points": npts,
                                        "displacement": float(D[i])}
            else:
                Pc, Dc = critical_load_bilinear(D, P)
                out["critical_load"] = {"value": float(Pc), "displacement": float(Dc),
                                        "method": spec.method}
        except (ValueError, IndexError) as exc:
            out["critical_load"] = {"value": None, "method": spec.method, "error": str(exc)}
    spec = case.output.limit_load
    if spec is not None:
        res = limit_load(data[:, col[spec.displacement]], data[:, col[spec.load]])
        out["limit_load"] = ({"value": res["value"], "displacement": res["displacement"],
                              "time": float(data[res["index"], 0])} if res else
                             {"value": None, "error": "no drop of the load detected"})
    for key in ("critical_load", "limit_load"):
        spec = getattr(case.output, key)
        if key in out and spec.reference and out[key].get("value") is not None:
            out[key]["reference"] = spec.reference
            out[key]["reference_source"] = spec.reference_source
            out[key]["error"] = out[key]["value"] / spec.reference - 1.0
    return out


class RunDiverged(RuntimeError):
    """Raised by run_case after the results up to the last good state are written."""


def _truncate_history(path: Path, rows: int):
    """Keep the header and the first ``rows`` data rows (drops a half-written last line)."""
    with open(path, "rb") as fh:
        lines = fh.read().split(b"\n")
    with open(path, "wb") as fh:
        fh.write(b"\n".join(lines[: rows + 1]) + b"\n")
        fh.flush()


def run_case(built: BuiltCase, out: Path, progress: bool = True, resume: bool = False,
             checkpoint_every: float = 30.0) -> dict:
    """Run the explicit analysis of a built case and write all results to ``out``.

    A checkpoint is written every ``checkpoint_every`` seconds of wall time, at Ctrl-C and on
    divergence (the last good state); ``resume=True`` continues from ``out``'s checkpoint.
    """
    case = built.case
    case_text = built.file.read_text(encoding="utf-8")
    digest = case_digest(case_text)
    solver = ExplicitSolver(built.model, built.conditions, built.settings)
    requests = history_requests(case)
    columns = history_columns(requests)
    s = built.settings
    f_interval = s.field_interval or s.duration / 20.0
    book = {"case_digest": digest, "history_rows": 0, "fields": [], "next_field": 0.0}
    if resume:
        data, book = load_checkpoint(out, digest)
        restore(solver, data)
        _truncate_history(out / "history.csv", book["history_rows"])
    else:
        out.mkdir(parents=True, exist_ok=True)
        (out / "case.toml").write_text(case_text, encoding="utf-8")
    hist = HistoryWriter(out / "history.csv", columns, append=resume)
    fields = FieldWriter(out, built.model, [tuple(e) for e in book["fields"]])
    summary = {"case": case.name, "sphshell_version": __version__, "analysis": case.analysis,
               "units": case.units, **model_summary(built, solver)}
    live = next((i for i, h in enumerate(requests) if h.type == "reaction"), 0)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=solver.nsteps, initial=solver.step_count, unit="step",
                   dynamic_ncols=True, mininterval=0.5)
    good = {"snapshot": solver.snapshot(), "book": dict(book)}
    last_checkpoint = [time.perf_counter()]

    def checkpoint(snapshot=None, bk=None):
        if snapshot is not None:
            restore(solver, snapshot)
        save_checkpoint(out, solver, bk or book)
        last_checkpoint[0] = time.perf_counter()

    def monitor(sv):
        problem = sv.diagnose()
        if problem is not None:
            raise problem
        row = evaluate_history(sv, requests, built.sets)
        hist.append(sv.state.t, row)
        book["history_rows"] += 1
        if sv.state.t >= book["next_field"] - 1e-12 * s.duration:
            fields.write(sv)
            book["fields"] = [list(e) for e in fields.entries]
            book["next_field"] += f_interval
        good["snapshot"], good["book"] = sv.snapshot(), dict(book)
        if time.perf_counter() - last_checkpoint[0] > checkpoint_every:
            checkpoint()
        if bar is not None:
            bar.set_postfix_str(f"t={sv.state.t:.4g} {columns[live]}={row[live]:.5g}",
                                refresh=False)
            bar.update(sv.step_count - bar.n)

    status, failure = "completed", None
    t0 = time.perf_counter()
    try:
        solver.run(monitor, initial_output=not resume)
    except KeyboardInterrupt:
        status = "interrupted"
    except DivergenceError as exc:
        status, failure = "diverged", exc
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if status != "completed":
        # back to the last state that passed the checks; keep it resumable
        checkpoint(good["snapshot"], good["book"])
        book = good["book"]
    if not fields.entries or fields.entries[-1][0] < solver.state.t:
        fields.write(solver)
    hist.close()
    header, data = read_history(out / "history.csv")
    e = solver.energies
    summary.update({
        "status": status, "steps_done": solver.step_count, "time_reached": solver.state.t,
        "wall_time_s": wall, "energies": e.as_dict(),
        "energy_balance_error": e.relative_balance_error,
        "kinetic_to_internal_max": _ke_ratio(header, data),
        "history": {c: {"min": float(np.min(data[:, i + 1])), "max": float(np.max(data[:, i + 1]))}
                    for i, c in enumerate(columns)} if len(data) else {},
        "plots": [p.model_dump() for p in case.output.plots],
    })
    if failure is not None:
        summary["divergence"] = {"step": failure.step, "time": failure.time,
                                 "particle": failure.particle, "quantity": failure.quantity,
                                 "cause": failure.cause, "remedy": failure.remedy,
                                 "message": str(failure)}
    if len(data) > 2:
        summary.update(_detect_loads(case, header, data))
    write_json_atomic(out / "summary.json", summary)
    if len(data) > 1:
        make_plots(out, header, data, summary["plots"], case.name)
    if failure is not None:
        raise RunDiverged(str(failure))
    return summary


def format_summary(summary: dict) -> str:
    lines = [f"{summary['case']}: {summary['status']}, {summary['steps_done']} steps, "
             f"t = {summary['time_reached']:.6g}, wall time {summary['wall_time_s']:.1f} s, "
             f"energy balance error {100 * summary['energy_balance_error']:.3f} %"]
    for key in ("critical_load", "limit_load"):
        v = summary.get(key)
        if v and v.get("value") is not None:
            ref = (f"; reference {v['reference']:.6g} ({v['reference_source']}), error "
                   f"{100 * v['error']:+.2f} %") if "reference" in v else ""
            lines.append(f"{key}: {v['value']:.6g} at displacement {v['displacement']:.6g}{ref}")
        elif v:
            lines.append(f"{key}: not found ({v.get('error')})")
    if summary.get("kinetic_to_internal_max") is not None and math.isfinite(
            summary["kinetic_to_internal_max"]):
        lines.append(f"max kinetic/internal energy: {summary['kinetic_to_internal_max']:.3g}")
    return "\n".join(lines)
