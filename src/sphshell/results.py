"""Results: history requests, and the files of the results contract.

DIR/history.csv      first column ``time``, then one column per request, ``<name>`` or
                     ``<name>_<component>``; whole rows appended and flushed (valid at any instant)
DIR/summary.json     case, version, particles, steps, dt, wall time, final energies, extremes of
                     each column, critical_load / limit_load where requested (atomic rename)
DIR/fields.pvd       ParaView collection of DIR/fields/*.vtu: displacement, rotation, normal,
                     N, M, T, von Mises stress at the top and bottom surfaces, on the surface cells
DIR/plots/*.png      each requested load-displacement pair, and the energies against time
DIR/case.toml        a copy of the input
"""

from __future__ import annotations

import csv
import json
import os
import threading
from pathlib import Path

import numpy as np

from . import kernels
from .case import history_columns  # noqa: F401  (re-exported)
from .explicit import ENERGY_NAMES

def rotation_vectors(R: np.ndarray) -> np.ndarray:
    return np.array([kernels.rotation_vector(r) for r in R])


def _reduce(values: np.ndarray, h):
    if h.mode == "particle":
        v = values[h.particle]
    elif h.mode == "sum" or h.type in ("reaction", "reaction_moment"):
        v = values.sum(axis=0)
    else:
        v = values.mean(axis=0)
    if h.component == "all":
        return list(h.scale * v)
    if h.component == "magnitude":
        return [h.scale * float(np.linalg.norm(v))]
    return [h.scale * float(v["xyz".index(h.component)])]


def evaluate_history(solver, requests, sets) -> list[float]:
    """One row of history values (without time) for the solver's current state."""
    st, ws, model = solver.state, solver.ws, solver.model
    row = []
    energies = None
    for h in requests:
        if h.type == "energy":
            energies = energies or solver.energies.as_dict()
            row += [h.scale * energies[e] for e in ENERGY_NAMES]
            continue
        p = sets[h.set]
        if h.type == "displacement":
            values = st.x[p] - model.positions[p]
        elif h.type == "rotation":
            values = rotation_vectors(st.R[p])
        elif h.type == "reaction":
            values = ws.reaction_forces(p)
        else:
            values = ws.reaction_moments(p)
        row += _reduce(values, h)
    return [float(v) for v in row]


class HistoryWriter:
    """Appends whole rows to history.csv and flushes them."""

    def __init__(self, path: Path, columns, append: bool = False):
        self.path = path
        self.fh = open(path, "a" if append else "w", newline="", encoding="utf-8")
        self.writer = csv.writer(self.fh)
        if not append:
            self.writer.writerow(["time", *columns])
        self.fh.flush()

    def append(self, t: float, values):
        row = [float(t), *values]
        self.writer.writerow([repr(v) for v in row])
        self.fh.flush()

    def close(self):
        self.fh.close()


def write_json_atomic(path: Path, data: dict):
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2, default=float)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def von_mises_surfaces(resultants: np.ndarray, thickness: np.ndarray):
    """Plane-stress von Mises stress at the top and bottom surfaces: s = N/t +- 6 M/t^2."""
    t = thickness[:, None]
    out = []
    for sign in (1.0, -1.0):
        s = resultants[:, 0:3] / t + sign * 6.0 * resultants[:, 3:6] / t ** 2
        out.append(np.sqrt(s[:, 0] ** 2 - s[:, 0] * s[:, 1] + s[:, 1] ** 2 + 3 * s[:, 2] ** 2))
    return out


class FieldWriter:
    """VTU files of the particle fields and the ParaView .pvd collection listing them.

    Off the solver's path: ``write`` copies the fields of the current state and hands the file
    to a writer thread (meshio; 24 ms per file for the 13 x 139 arch, which the solver's kernels,
    releasing the GIL, overlap), one file at a time and in order. ``entries`` lists every field
    handed over; the .pvd lists those on disk. ``wait`` returns once the files handed over are
    written (checkpoints call it, so that a checkpoint lists no file in flight), ``close`` at the
    end of a run; a failed write is raised by the next call."""

    def __init__(self, directory: Path, model, entries=None):
        self.dir = directory
        (directory / "fields").mkdir(parents=True, exist_ok=True)
        self.model = model
        self.entries: list[tuple[float, str]] = list(entries or [])
        self._writer: threading.Thread | None = None
        self._error: BaseException | None = None

    def write(self, solver):
        self.wait()
        m, st, ws = self.model, solver.state, solver.ws
        res = ws.resultants if len(ws.resultants) == m.n else solver.resultants()
        top, bottom = von_mises_surfaces(res, m.thickness)
        cells = [(ct, np.asarray(c)) for ct, c in m.cells] or [
            ("vertex", np.arange(m.n)[:, None])]
        point_data = {
            "displacement": st.x - m.positions, "rotation": rotation_vectors(st.R),
            "normal": st.d.copy(), "N": res[:, 0:3].copy(),
            "M": res[:, 3:6].copy(), "T": res[:, 6:8].copy(),
            "von_mises_top": top, "von_mises_bottom": bottom,
            "reaction_force": ws.reaction_forces(),
        }
        name = f"fields/step_{len(self.entries):05d}.vtu"
        self.entries.append((float(st.t), name))
        written = list(self.entries)
        # meshio is imported (0.4 s, the first time) and its mesh formed in the writer thread
        self._writer = threading.Thread(target=self._write_file,
                                        args=(st.x.copy(), cells, point_data, name, written),
                                        name="sphshell-fields")
        self._writer.start()

    def _write_file(self, points, cells, point_data, name, entries):
        try:
            import meshio
            tmp = self.dir / (name + ".tmp.vtu")
            meshio.write(tmp, meshio.Mesh(points, cells, point_data=point_data))
            os.replace(tmp, self.dir / name)
            write_pvd(self.dir, entries)
        except BaseException as exc:  # raised in the solver's thread by wait()
            self._error = exc

    def wait(self):
        if self._writer is not None:
            self._writer.join()
            self._writer = None
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    close = wait


def write_pvd(directory: Path, entries):
    """DIR/fields.pvd listing (time or mode number, file) entries, written atomically."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    lines += [f'    <DataSet timestep="{t:.9g}" group="" part="0" file="{f}"/>'
              for t, f in entries]
    lines += ["  </Collection>", "</VTKFile>", ""]
    tmp = directory / "fields.pvd.tmp"
    tmp.write_text("\n".join(lines), encoding="utf-8")
    os.replace(tmp, directory / "fields.pvd")


def history_extremes(columns, data) -> dict:
    """Smallest and largest value of each history column (after ``time``)."""
    if not len(data):
        return {}
    return {c: {"min": float(np.min(data[:, i + 1])), "max": float(np.max(data[:, i + 1]))}
            for i, c in enumerate(columns)}


def read_history(path: Path):
    """history.csv as (column names, (rows, columns) array)."""
    with open(path, encoding="utf-8") as fh:
        header = next(csv.reader(fh))
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return header, data.reshape(-1, len(header))


def limit_load(displacement, load, drop: float = 0.02, significant: float = 0.5,
               interpolate: bool = False):
    """Maximum load before the load first falls ``drop`` (relative) below its running max.

    Dips are only considered once the running maximum exceeds ``significant`` times the
    largest load of the whole history, so early dynamic wiggles are not taken for a limit.
    With ``interpolate`` (sparse histories: the converged increments of a static path) the
    maximum is the vertex of the parabola P(D) through the largest sample and its two
    neighbours, when the three are evenly enough spaced (ratio <= 3), the parabola is concave and
    its vertex lies between the neighbours, less than half the larger drop above the sample.
    """
    P = np.asarray(load, float)
    D = np.asarray(displacement, float)
    if P.size == 0 or np.max(P) <= 0:
        return None
    run = np.maximum.accumulate(P)
    after = np.flatnonzero((P < (1.0 - drop) * run) & (run >= significant * np.max(P)))
    if after.size == 0:
        return None
    i = int(np.argmax(P[: after[0] + 1]))
    value, at = float(P[i]), float(D[i])
    if interpolate and 0 < i < len(P) - 1:
        d3, p3 = D[i - 1:i + 2], P[i - 1:i + 2]
        steps = np.abs(np.diff(d3))
        monotone = np.all(np.diff(d3) > 0) or np.all(np.diff(d3) < 0)
        if monotone and max(steps) <= 3.0 * min(steps):  # evenly enough spaced samples
            c2, c1, _ = np.polyfit(d3 - d3[1], p3, 2)
            if c2 < 0:
                dv = -c1 / (2.0 * c2)
                peak = float(np.polyval([c2, c1, p3[1]], dv))
                # a smooth maximum rises less than half the larger drop above the largest sample
                # (the smaller one vanishes when the peak lies between two near-equal samples)
                bound = p3[1] + 0.5 * max(p3[1] - p3[0], p3[1] - p3[2])
                if min(d3 - d3[1]) <= dv <= max(d3 - d3[1]) and peak <= bound:
                    value = max(value, peak)
                    at = float(d3[1] + dv)
    return {"value": value, "displacement": at, "index": i}


def _import_postprocessing():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401

    from . import verification  # noqa: F401  (scipy.integrate, scipy.special)


def preload_postprocessing() -> threading.Thread:
    """Import matplotlib and the verification module in a background thread.

    They are needed only after the run (plots, critical loads) and take about 1.5 s to
    import; the compiled kernels release the GIL, so the import runs on an idle core while
    the solver runs instead of after it.
    """
    t = threading.Thread(target=_import_postprocessing, name="sphshell-preload", daemon=True)
    t.start()
    return t


def make_plots(directory: Path, header, data, plots, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = directory / "plots"
    out.mkdir(exist_ok=True)
    col = {name: i for i, name in enumerate(header)}
    written = []
    for p in plots:
        if p["x"] not in col or p["y"] not in col:
            continue
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        ax.plot(data[:, col[p["x"]]], data[:, col[p["y"]]], lw=1.5)
        ax.set_xlabel(p["x"])
        ax.set_ylabel(p["y"])
        ax.set_title(title)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        f = out / f"{p['y']}_vs_{p['x']}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        written.append(f)
    energy_cols = [c for c in header if any(c.endswith("_" + e) for e in ENERGY_NAMES)]
    if energy_cols:
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for c in energy_cols:
            ax.plot(data[:, 0], data[:, col[c]], label=c)
        ax.set_xlabel("time")
        ax.set_ylabel("energy")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        f = out / "energies.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        written.append(f)
    return written
