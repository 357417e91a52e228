"""Run a built case and write its results (the contract of :mod:`sphshell.results`).

The history is appended row by row while the solver runs; fields are written at their interval;
Ctrl-C (KeyboardInterrupt) stops cleanly after the current chunk of steps and writes what was
computed so far, with ``"status": "interrupted"`` in summary.json.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .build import BuiltCase
from .case import HistorySpec
from .checkpoint import (CheckpointError, case_digest, load_checkpoint, restore, save_checkpoint,
                         save_static_checkpoint)
from .explicit import DivergenceError, ExplicitSolver, solver_threads
from .jit import explicit_kernels_cold, precompile_explicit
from .results import (FieldWriter, HistoryWriter, evaluate_history, history_columns,
                      history_extremes, limit_load, make_plots, preload_postprocessing,
                      read_history, write_json_atomic,
                      write_pvd)


def history_requests(case):
    req = list(case.output.history)
    if not any(h.type == "energy" for h in req):
        req.append(HistorySpec(name="energy", type="energy"))
    return req


def model_summary(built: BuiltCase, solver: ExplicitSolver) -> dict:
    m = built.model
    counts = m.neighbours.counts
    mech, st = solver.mech, solver.state
    # each array once: the step loop's scratch shares force arrays (Workspace.allocate)
    workspace = {id(a): a for a in solver.ws.as_tuple()}.values()
    nbytes = (m.nbytes + sum(a.nbytes for a in workspace)
              + sum(a.nbytes for a in (mech.mass, mech.inertia))
              + sum(a.nbytes for a in (st.x, st.v, st.R, st.d, st.omega)))
    ts = solver.time_step
    return {
        "particles": m.n, "hourglass_normal": m.hourglass_normal,
        "neighbours_min": int(counts.min()),
        "neighbours_mean": float(counts.mean()), "neighbours_max": int(counts.max()),
        "dt": ts.dt, "dt_governing": ts.governing, "dt_membrane": ts.membrane,
        "dt_shear": ts.shear, "dt_rotation": ts.rotation,
        "dt_global": ts.global_estimate, "dt_damping_ratio": ts.damping_ratio,
        "safety_factor": ts.safety_factor,
        "rotary_inertia_scale": ts.rotary_inertia_scale, "steps": solver.nsteps,
        "threads": solver.threads, "memory_bytes": int(nbytes),
        # ~40 ns per particle-neighbour pair and step on one core, 31-40 ns measured by
        # benchmarks/step_cost.py (session 9), with a margin for the outputs
        "run_time_estimate_s": float(solver.nsteps * counts.sum() * 40e-9 / solver.threads),
    }


HOURGLASS_SHARE_WARNING = 0.10  # hourglass / stored energy above which the run is flagged


def hourglass_share(energies) -> float | None:
    """The hourglass control's share of the stored energy, E_hg / (E_strain + E_hg): the
    counterpart of Abaqus's artificial-to-internal energy ratio (ALLAE / ALLIE), for which a few
    per cent is the usual limit. Large values mean the penalty carries load: the particles are
    too coarse for the deformation and the answer is too stiff. None without stored energy."""
    stored = energies.internal + energies.hourglass
    return energies.hourglass / stored if stored > 0 else None


def _ke_ratio(header, data):
    """Largest kinetic/internal energy ratio once the internal energy is 1 % of its maximum."""
    if "energy_kinetic" not in header or len(data) == 0:
        return None
    ke = data[:, header.index("energy_kinetic")]
    ie = data[:, header.index("energy_internal")]
    sel = ie > 0.01 * ie.max() if ie.max() > 0 else slice(None)
    return float(np.max(ke[sel] / np.maximum(ie[sel], 1e-300))) if ie.max() > 0 else None


def _detect_loads(case, header, data) -> dict:
    from .verification import critical_load_bilinear, critical_load_from_postbuckling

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
        res = limit_load(data[:, col[spec.displacement]], data[:, col[spec.load]],
                         interpolate=case.analysis == "static")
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
    threads = solver_threads(built.settings, built.model.n)
    if explicit_kernels_cold(threads):  # first run after an install or upgrade
        if progress:
            print("compiling the solver's kernels (first run only; cached afterwards) ...",
                  file=sys.stderr, flush=True)
        precompile_explicit(threads)
    solver = ExplicitSolver(built.model, built.conditions, built.settings)
    preload_postprocessing()  # after the solver's set-up (its eigensolver holds the GIL)
    requests = history_requests(case)
    columns = history_columns(requests)
    s = built.settings
    f_interval = s.field_interval or s.duration / 20.0
    book = {"case_digest": digest, "history_rows": 0, "fields": [], "next_field": 0.0}
    if resume:
        data, book = load_checkpoint(out, digest)
        if book.get("analysis") == "static":
            raise CheckpointError(f"{out}: the checkpoint is a static run's")
        restore(solver, data)
        solver.step_changes = list(book.get("time_step_changes", []))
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
        fields.wait()  # the checkpoint lists no field file still being written
        save_checkpoint(out, solver, bk or book)
        last_checkpoint[0] = time.perf_counter()

    def monitor(sv):
        problem = sv.diagnose()
        if problem is not None:
            raise problem
        row = evaluate_history(sv, requests, built.sets)
        hist.append(sv.state.t, row)
        book["history_rows"] += 1
        book["time_step_changes"] = list(sv.step_changes)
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
            bar.total = sv.nsteps  # a re-check may have shortened the step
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
    fields.close()
    hist.close()
    if status != "completed":  # an interrupt may have cut a row short: keep the good rows
        _truncate_history(out / "history.csv", book["history_rows"])
    header, data = read_history(out / "history.csv")
    e = solver.energies
    summary.update({
        "status": status, "steps_done": solver.step_count, "time_reached": solver.state.t,
        "wall_time_s": wall, "dt_final": solver.dt, "time_step_changes": solver.step_changes,
        "energies": e.as_dict(),
        "energy_balance_error": e.relative_balance_error,
        "hourglass_share": hourglass_share(e),
        "kinetic_to_internal_max": _ke_ratio(header, data),
        "history": history_extremes(columns, data),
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
    if summary.get("analysis") == "buckle":
        lines = [f"{summary['case']}: linear buckling, {len(summary['buckling_factors'])} modes, "
                 f"wall time {summary['wall_time_s']:.1f} s",
                 "buckling factors: " + ", ".join(f"{f:.6g}" for f in summary["buckling_factors"])]
        if summary.get("buckling_loads"):
            lines.append(f"buckling loads ({summary['buckling_load_reference']}): "
                         + ", ".join(f"{f:.6g}" for f in summary["buckling_loads"]))
        if "buckling_load_error" in summary:
            lines.append(f"first buckling load vs reference: "
                         f"{100 * summary['buckling_load_error']:+.2f} %")
        return "\n".join(lines)
    if summary.get("analysis") == "static":
        lines = [f"{summary['case']}: static, {summary['status']}, {summary['increments']} "
                 f"increments, lambda = {summary['lpf_reached']:.6g}, wall time "
                 f"{summary['wall_time_s']:.1f} s"]
        for c in summary.get("critical_points", []):
            lines.append(f"{c['kind']} point at lambda = {c['lpf']:.6g}")
    else:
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
    share = summary.get("hourglass_share")
    if share is not None:
        lines.append(f"hourglass energy: {100 * share:.1f} % of the stored energy")
        if share > HOURGLASS_SHARE_WARNING:
            lines.append(f"warning: the hourglass control holds more than "
                         f"{100 * HOURGLASS_SHARE_WARNING:.0f} % of the stored energy: the "
                         f"particles are too coarse for this deformation and the answer is too "
                         f"stiff (refine them)")
    return "\n".join(lines)


def _hourglass(case) -> float:
    return case.solver.hourglass if case.solver is not None else 0.05


def _response(case, sets):
    """The history value whose curve a static run's steps resolve: the load of the case's
    limit-load request, else that of its critical-load request, else None (lambda)."""
    spec = case.output.limit_load or case.output.critical_load
    if spec is None:
        return None
    for h in history_requests(case):
        cols = history_columns([h])
        if spec.load in cols:
            k = cols.index(spec.load)
            return lambda sv: evaluate_history(sv, [h], sets)[k]
    return None


def run_static_case(built: BuiltCase, out: Path, progress: bool = True, resume: bool = False,
                    checkpoint_every: float = 30.0) -> dict:
    """Static path (Newton or arc length); history rows are converged increments and the
    ``time`` column is the load proportionality factor lambda.

    The loop's state after the last converged increment is written to a checkpoint at most
    every ``checkpoint_every`` seconds and at Ctrl-C; ``resume=True`` continues from ``out``'s
    checkpoint with the increments an uninterrupted run would take."""
    from .static import PathState, StaticSettings, StaticSolver
    case = built.case
    sp = case.static
    settings = StaticSettings(lpf_max=sp.lpf_max, method=sp.method,
                              initial_increment=sp.initial_increment,
                              max_increments=sp.max_increments, max_iterations=sp.max_iterations,
                              newton=sp.newton, acceleration=sp.acceleration,
                              force_tolerance=sp.force_tolerance,
                              detect_bifurcation=sp.detect_bifurcation,
                              branch_switch=sp.branch_switch, hourglass=_hourglass(case),
                              response=_response(case, built.sets),
                              response_tolerance=sp.response_tolerance)
    from .case import CaseError
    from .static import UnderSupportedError
    try:
        solver = StaticSolver(built.model, built.conditions, settings)
    except UnderSupportedError as exc:
        raise CaseError(built.file, "supports", str(exc)) from None
    preload_postprocessing()  # while the path is followed (its kernels release the GIL)
    case_text = built.file.read_text(encoding="utf-8")
    digest = case_digest(case_text)
    start = None
    book = {"case_digest": digest, "history_rows": 0, "fields": [], "next_field": 0.0}
    if resume:
        data, book = load_checkpoint(out, digest)
        if book.get("analysis") != "static":
            raise CheckpointError(f"{out}: the checkpoint is not a static run's")
        start = PathState.from_saved(data, book.pop("path_scalars"))
        _truncate_history(out / "history.csv", book["history_rows"])
    else:
        out.mkdir(parents=True, exist_ok=True)
        (out / "case.toml").write_text(case_text, encoding="utf-8")
    requests = history_requests(case)
    columns = history_columns(requests)
    hist = HistoryWriter(out / "history.csv", columns, append=resume)
    fields = FieldWriter(out, built.model, [tuple(e) for e in book["fields"]])
    f_every = case.output.field_interval or sp.lpf_max / 20.0
    nxt = [book["next_field"]]
    rows = [book["history_rows"] if resume else 0]  # data rows written (the header not counted)
    latest = [None]  # the last converged increment's checkpoint, serialised
    saved_at = [time.perf_counter()]

    def write_checkpoint():
        if latest[0] is not None:
            arrays, scalars, meta = latest[0]
            fields.wait()  # the checkpoint lists no field file still being written
            save_static_checkpoint(out, arrays, scalars, meta)
            saved_at[0] = time.perf_counter()

    def keep(path_state):
        latest[0] = (path_state.arrays(), path_state.scalars(),
                     {"case_digest": digest, "history_rows": rows[0],
                      "fields": [list(e) for e in fields.entries], "next_field": nxt[0]})
        if time.perf_counter() - saved_at[0] >= checkpoint_every:
            write_checkpoint()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sp.lpf_max, unit="lpf", dynamic_ncols=True, mininterval=0.5,
                   bar_format="{l_bar}{bar}| lambda {n:.4g}/{total:.4g} [{elapsed}<{remaining}{postfix}]")

    def monitor(sv):
        row = evaluate_history(sv, requests, built.sets)
        hist.append(sv.lpf, row)
        rows[0] += 1
        if sv.lpf >= nxt[0] - 1e-12:
            fields.write(sv)
            nxt[0] += f_every
        if bar is not None:
            bar.set_postfix_str(f"increment {sv.step_count} {columns[0]}={row[0]:.5g}",
                                refresh=False)
            bar.update(max(sv.lpf, 0.0) - bar.n)

    t0 = time.perf_counter()
    status = "completed"
    try:
        res = solver.run(monitor, checkpoint=keep, resume=start)
        if not res.converged:
            status = "not converged"
    except KeyboardInterrupt:
        res, status = None, "interrupted"
        write_checkpoint()  # resumable from the last converged increment
        hist.close()  # an interrupt may have cut a row short: keep the checkpoint's rows
        if latest[0] is not None:
            _truncate_history(out / "history.csv", latest[0][2]["history_rows"])
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    fields.close()
    hist.close()
    header, data = read_history(out / "history.csv")
    summary = {"case": case.name, "sphshell_version": __version__, "analysis": "static",
               "units": case.units, "particles": built.model.n,
               "hourglass_normal": built.model.hourglass_normal, "status": status,
               "time_column": "load proportionality factor lambda",
               "increments": solver.step_count, "lpf_reached": solver.lpf, "wall_time_s": wall,
               "energies": solver.energies.as_dict(),
               "hourglass_share": hourglass_share(solver.energies),
               "plots": [p.model_dump() for p in case.output.plots],
               "history": history_extremes(columns, data)}
    if res is not None:
        summary["message"] = res.message
        summary["critical_points"] = [vars(c) for c in res.critical_points]
        summary["iterations"] = res.iterations
    if len(data) > 2:
        summary.update(_detect_loads(case, header, data))
    write_json_atomic(out / "summary.json", summary)
    if len(data) > 1:
        make_plots(out, header, data, summary["plots"], case.name)
    return summary


class _ReferenceState:
    """What the history requests read, for the linear reference state of a buckle run."""

    def __init__(self, model, result):
        from .explicit import Energies, State, Workspace
        from .tangent import rodrigues_array
        self.model = model
        self.state = State.reference(model)
        self.state.x = model.positions + result.reference_displacement
        self.state.R = rodrigues_array(result.reference_rotation)
        self.ws = Workspace.allocate(model.n)
        self.ws.reaction_force[:] = result.reaction_force
        self.ws.reaction_moment[:] = result.reaction_moment
        self.energies = Energies(0, 0, 0, 0, 0, 0, 0, 0)


def run_buckle_case(built: BuiltCase, out: Path, progress: bool = True) -> dict:
    """Linear buckling: factors, loads (factor x the case's load/reaction history request at
    the reference state), and mode shapes as VTU fields and modes.npz."""
    import meshio
    from .buckling import linear_buckling
    from .explicit import Mechanics
    case = built.case
    m = built.model
    mech = Mechanics(m, m.mass, m.rotary_inertia, _hourglass(case), 0.0)
    from .case import CaseError
    from .static import StaticSettings, StaticSolver, UnderSupportedError
    try:
        StaticSolver(m, built.conditions, StaticSettings(hourglass=_hourglass(case)))
    except UnderSupportedError as exc:
        raise CaseError(built.file, "supports", str(exc)) from None
    t0 = time.perf_counter()
    res = linear_buckling(mech, built.conditions, k=case.buckle.modes)
    wall = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    (out / "case.toml").write_text(built.file.read_text(encoding="utf-8"), encoding="utf-8")
    np.savez(out / "modes.npz", factors=res.factors, displacements=res.displacements,
             rotations=res.rotations)
    (out / "fields").mkdir(exist_ok=True)
    cells = [(ct, np.asarray(c)) for ct, c in m.cells] or [("vertex", np.arange(m.n)[:, None])]
    entries = []
    for i, (u, r) in enumerate(zip(res.displacements, res.rotations)):
        name = f"fields/mode_{i + 1:02d}.vtu"
        meshio.write(out / name, meshio.Mesh(m.positions, cells, point_data={
            "displacement": u, "rotation": r, "normal": m.normals}))
        entries.append((i + 1, name))
    write_pvd(out, entries)
    requests = [h for h in case.output.history if h.type != "energy"]
    ref = _ReferenceState(m, res)
    values = evaluate_history(ref, requests, built.sets)
    cols = history_columns(requests)
    reference = dict(zip(cols, values))
    spec = case.output.critical_load or case.output.limit_load
    load_name = spec.load if spec is not None else next(
        (c for c, h in zip(cols, requests) if h.type == "reaction"), None)
    with open(out / "history.csv", "w", encoding="utf-8") as fh:
        fh.write("time," + ",".join(["buckling_factor"] + (["buckling_load"] if load_name else []))
                 + "\n")
        for i, f in enumerate(res.factors):
            row = [i + 1, f] + ([f * reference[load_name]] if load_name else [])
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    summary = {"case": case.name, "sphshell_version": __version__, "analysis": "buckle",
               "units": case.units, "particles": m.n, "hourglass_normal": m.hourglass_normal,
               "status": "completed", "time_column": "mode number", "wall_time_s": wall,
               "buckling_factors": [float(f) for f in res.factors],
               "reference_values": reference, "buckling_load_reference": load_name,
               "buckling_loads": ([float(f * reference[load_name]) for f in res.factors]
                                  if load_name else None)}
    if case.output.critical_load and case.output.critical_load.reference and load_name:
        summary["buckling_load_error"] = (summary["buckling_loads"][0]
                                          / case.output.critical_load.reference - 1.0)
    write_json_atomic(out / "summary.json", summary)
    return summary


def run_analysis(built: BuiltCase, out: Path, progress: bool = True, resume: bool = False,
                 checkpoint_every: float = 30.0) -> dict:
    a = built.case.analysis
    if a == "static":
        return run_static_case(built, out, progress, resume, checkpoint_every)
    if a == "buckle":
        return run_buckle_case(built, out, progress)
    return run_case(built, out, progress, resume, checkpoint_every)
