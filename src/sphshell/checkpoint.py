"""Checkpoints of an explicit run (the state, the energy accumulators and the output positions)
and of a static run (the path-following loop's state after a converged increment, and the
output positions), written atomically (temporary file, fsync, rename) so that a run killed at
any moment can be resumed from the last complete checkpoint and reproduce the uninterrupted
history.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

CHECKPOINT = "checkpoint.npz"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or belongs to another case."""


def case_digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def save_checkpoint(directory: Path, solver, meta: dict) -> Path:
    """Write DIR/checkpoint.npz atomically; ``meta`` holds the output bookkeeping."""
    st = solver.state
    path = directory / CHECKPOINT
    tmp = directory / (CHECKPOINT + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, t=np.array(st.t), x=st.x, v=st.v, R=st.R, d=st.d, omega=st.omega,
                 acc=solver.ws.acc, step_count=np.array(solver.step_count),
                 dt=np.array(solver.dt),
                 meta=np.array(json.dumps(meta)))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def save_static_checkpoint(directory: Path, arrays: dict, scalars: dict, meta: dict) -> Path:
    """Write DIR/checkpoint.npz atomically for a static run: the arrays and the JSON-able
    scalars of a static.PathState, and the output bookkeeping ``meta``."""
    path = directory / CHECKPOINT
    tmp = directory / (CHECKPOINT + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays, path_scalars=np.array(json.dumps(scalars)),
                 meta=np.array(json.dumps({**meta, "analysis": "static"})))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(directory: Path, digest: str):
    """Read DIR/checkpoint.npz; returns (arrays dict, meta dict)."""
    path = directory / CHECKPOINT
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no checkpoint to resume from") from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint ({exc})") from None
    meta = json.loads(str(data.pop("meta")))
    if "path_scalars" in data:
        meta["path_scalars"] = json.loads(str(data.pop("path_scalars")))
    if meta.get("case_digest") != digest:
        raise CheckpointError(f"{path}: the checkpoint belongs to a different case file; "
                              f"resume with the case that started the run")
    return data, meta


def restore(solver, data) -> None:
    st = solver.state
    st.t = float(data["t"])
    for name in ("x", "v", "R", "d", "omega"):
        getattr(st, name)[...] = data[name]
    solver.ws.acc[...] = data["acc"]
    solver.step_count = int(data["step_count"])
    if "dt" in data:  # a step shortened during the run stays short (also on a roll-back)
        solver.set_time_step(min(float(data["dt"]), solver.dt))
    solver.refresh_forces()
