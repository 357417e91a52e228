"""Case files: a TOML description of a shell problem, validated with pydantic.

A case names its geometry (a generator or a mesh file), section, material, named particle
sets, supports, prescribed motions, loads, imperfections, the solver controls and the outputs.
``load_case(path)`` reads and validates it; every problem is reported as a :class:`CaseError`
whose message names the file, the key path (e.g. ``supports[2].set``) and what was expected.
``case_json_schema()`` exports the JSON Schema for editors. Units are the user's, consistent
(the examples use mm, N, MPa, t/mm^3, s).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class CaseError(ValueError):
    """A problem in a case file, already formatted for the user (one line)."""

    def __init__(self, file, key: str, message: str):
        self.file, self.key = str(file), key
        super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Positive = Annotated[float, Field(gt=0)]


# ---------------------------------------------------------------------------- geometry
class PlateGeometry(Strict):
    type: Literal["plate"]
    length: Positive
    width: Positive
    nx: Annotated[int, Field(ge=2)]
    ny: Annotated[int, Field(ge=2)]
    origin: Vec3 = [0.0, 0.0, 0.0]


class CylindricalPanelGeometry(Strict):
    type: Literal["cylindrical_panel"]
    radius: Positive
    length: Positive
    angle: Positive  # radians
    n_arc: Annotated[int, Field(ge=2)]
    n_axial: Annotated[int, Field(ge=2)]
    axis: Literal["x", "y", "z"] = "z"


class ArchGeometry(Strict):
    type: Literal["arch"]
    radius: Positive
    angle: Positive  # opening angle, radians (pi: semicircle)
    width: Positive
    n_arc: Annotated[int, Field(ge=2)]
    n_width: Annotated[int, Field(ge=2)]


class AnnulusGeometry(Strict):
    type: Literal["annulus"]
    r_inner: Positive
    r_outer: Positive
    n_radial: Annotated[int, Field(ge=2)]
    n_circ: Annotated[int, Field(ge=3)]
    slit: bool = False

    @model_validator(mode="after")
    def _radii(self):
        if self.r_outer <= self.r_inner:
            raise ValueError("r_outer must be larger than r_inner")
        return self


class SphericalCapGeometry(Strict):
    type: Literal["spherical_cap"]
    radius: Positive
    polar_angle: Positive  # radians (pi/2: hemisphere)
    n_meridian: Annotated[int, Field(ge=2)]
    n_circ: Annotated[int, Field(ge=3)]
    hole_angle: Annotated[float, Field(ge=0)] = 0.0
    uniform: bool = True


class MeshGeometry(Strict):
    type: Literal["mesh"]
    file: str  # relative to the case file


Geometry = Annotated[Union[PlateGeometry, CylindricalPanelGeometry, ArchGeometry,
                           AnnulusGeometry, SphericalCapGeometry, MeshGeometry],
                     Field(discriminator="type")]


class Section(Strict):
    thickness: Positive


class Material(Strict):
    E: Positive
    nu: Annotated[float, Field(gt=-1.0, lt=0.5)]
    rho: Positive
    shear_factor: Positive = 5.0 / 6.0


class Discretisation(Strict):
    h_factor: Annotated[float, Field(gt=0.5, le=4.0)] = 1.3
    gradient_order: Literal[1, 2] = 1
    # gradient weights that pass the patch test (integration constraint); false: Eqs. (4)-(5)
    integration_correction: bool = True
    # hourglass penalty across the surface: as stiff as in-plane ("membrane"), scaled by the
    # bending rigidity, t^2 / 12 r^2 of it ("bending"), or the chord's mismatch with the mean
    # director ("director"); "auto": director with gradient_order = 2, membrane with first
    # order (README, hourglass control across the surface)
    hourglass_normal: Literal["auto", "membrane", "bending", "director"] = "auto"


# ---------------------------------------------------------------------------- sets
class EdgeSet(Strict):
    type: Literal["edge", "mesh"]  # a generator's named edge, or a mesh file's named set
    name: str


class BoxSet(Strict):
    type: Literal["box"]
    min: Vec3
    max: Vec3


class BandSet(Strict):
    """Particles whose cylindrical (r, theta, z about an axis) or spherical (r, theta, phi)
    coordinate lies in [min, max]."""

    type: Literal["cylinder_band", "sphere_band"]
    coordinate: Literal["r", "theta", "z", "phi"]
    min: float
    max: float
    center: Vec3 = [0.0, 0.0, 0.0]
    axis: Vec3 = [0.0, 0.0, 1.0]


class NearestSet(Strict):
    type: Literal["nearest"]
    point: Vec3


class CombinedSet(Strict):
    type: Literal["union", "intersection", "difference"]
    of: Annotated[list[str], Field(min_length=1)]


ParticleSet = Annotated[Union[EdgeSet, BoxSet, BandSet, NearestSet, CombinedSet],
                        Field(discriminator="type")]


# ---------------------------------------------------------------------------- amplitudes
class AmplitudeSpec(Strict):
    type: Literal["ramp", "smooth_step", "tabular", "constant"]
    duration: Positive | None = None  # ramp / smooth_step: 0 -> 1 over [0, duration]
    times: list[float] | None = None  # tabular
    values: list[float] | None = None
    smooth: bool = False  # tabular: smooth-step between points

    @model_validator(mode="after")
    def _complete(self):
        if self.type in ("ramp", "smooth_step") and self.duration is None:
            raise ValueError(f"a {self.type} amplitude needs 'duration'")
        if self.type == "tabular":
            if not self.times or not self.values or len(self.times) != len(self.values):
                raise ValueError("a tabular amplitude needs 'times' and 'values' of equal length")
            if any(b <= a for a, b in zip(self.times, self.times[1:])):
                raise ValueError("tabular amplitude times must increase strictly")
        return self


# ---------------------------------------------------------------------------- conditions
DOF = Literal["ux", "uy", "uz", "r1", "r2", "rx", "ry", "rz", "clamped", "encastre", "pinned",
              "xsymm", "ysymm", "zsymm"]


class SupportSpec(Strict):
    set: str
    dofs: Annotated[list[DOF], Field(min_length=1)]


class DisplacementSpec(Strict):
    set: str
    ux: float | None = None
    uy: float | None = None
    uz: float | None = None
    rotation: Vec3 | None = None  # total rotation vector (global axes)
    amplitude: str = "constant"

    @model_validator(mode="after")
    def _something(self):
        if self.ux is None and self.uy is None and self.uz is None and self.rotation is None:
            raise ValueError("give at least one of ux, uy, uz, rotation")
        return self


class LoadSpec(Strict):
    set: str
    force: Vec3
    distributed: bool = True  # total force spread over the set by area; false: on each particle
    amplitude: str = "constant"


class ImperfectionSpec(Strict):
    """A geometric perturbation of the reference surface (stress-free)."""

    type: Literal["analytic", "file", "random", "mode"]
    amplitude: float = 1.0
    expression: str | None = None  # analytic: function of x, y, z, r, theta (numpy syntax)
    # file: CSV of dx, dy, dz per particle (a mesh's: in the file's node order); mode: a buckle
    # results dir
    file: str | None = None
    mode: Annotated[int, Field(ge=1)] = 1  # mode: which buckling mode (1 = lowest)
    seed: int = 0  # random
    direction: Literal["normal", "x", "y", "z"] = "normal"

    @model_validator(mode="after")
    def _complete(self):
        if self.type == "analytic" and not self.expression:
            raise ValueError("an analytic imperfection needs 'expression'")
        if self.type in ("file", "mode") and not self.file:
            raise ValueError(f"a {self.type} imperfection needs 'file'")
        return self


class StaticSpec(Strict):
    """Static analysis: lambda scales all loads and prescribed motions (amplitudes ignored)."""

    method: Literal["arc_length", "newton"] = "arc_length"
    lpf_max: Positive = 1.0
    initial_increment: Positive = 0.02
    max_increments: Annotated[int, Field(ge=1)] = 400
    max_iterations: Annotated[int, Field(ge=2)] = 12
    newton: Literal["modified", "full"] = "modified"
    # modified Newton: Anderson acceleration of the corrections over this many past iterates
    # (0: plain modified Newton)
    acceleration: Annotated[int, Field(ge=0, le=20)] = 4
    force_tolerance: Positive = 1e-6
    detect_bifurcation: bool = True
    branch_switch: bool = True
    # step control near an extremum of the limit-load (else lambda) curve: the error of the
    # sampled extremum, relative (0: the iteration count alone sets the steps)
    response_tolerance: Annotated[float, Field(ge=0)] = 1e-3


class BuckleSpec(Strict):
    """Linear buckling: (K0 + lambda K_sigma) phi = 0 about the linear state at amplitude 1."""

    modes: Annotated[int, Field(ge=1, le=50)] = 5


class SolverSpec(Strict):
    duration: Positive
    safety_factor: Positive = 0.8
    viscosity: Annotated[float, Field(ge=0)] = 1.0
    hourglass: Annotated[float, Field(ge=0)] = 0.05
    normal_filter: Annotated[float, Field(ge=0, le=1)] = 0.01
    damping: Annotated[float, Field(ge=0)] = 0.0
    mass_scaling: Positive = 1.0
    rotary_inertia_scaling: Literal["auto"] | Positive = "auto"
    dynamic_relaxation: bool = False
    threads: Annotated[int, Field(ge=0)] = 0  # 0: automatic
    time_step: Literal["global", "wave_speed"] = "global"  # which estimate sets dt


# ---------------------------------------------------------------------------- outputs
class HistorySpec(Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]
    type: Literal["displacement", "rotation", "reaction", "reaction_moment", "energy"]
    set: str | None = None
    component: Literal["x", "y", "z", "magnitude", "all"] = "all"
    mode: Literal["mean", "particle", "sum"] = "mean"
    particle: int = 0  # index within the set for mode = "particle"
    scale: float = 1.0  # e.g. -1 to report a shortening or a compressive force as positive

    @model_validator(mode="after")
    def _needs_set(self):
        if self.type != "energy" and self.set is None:
            raise ValueError(f"a {self.type} history request needs 'set'")
        return self


class PlotSpec(Strict):
    x: str
    y: str


class CriticalLoadSpec(Strict):
    """Bifurcation load from a load-displacement history pair."""

    load: str
    displacement: str
    method: Literal["bilinear", "clamped_column_elastica"] = "bilinear"
    deflection: str | None = None  # clamped_column_elastica: mid-span deflection history
    length: float | None = None  # clamped_column_elastica: column length
    imperfection: float = 0.0
    reference: float | None = None  # a reference value to compare with (printed, in summary)
    reference_source: str = ""


class LimitLoadSpec(Strict):
    load: str
    displacement: str
    reference: float | None = None
    reference_source: str = ""


class OutputSpec(Strict):
    history_interval: Positive | None = None
    field_interval: Positive | None = None
    history: list[HistorySpec] = []
    plots: list[PlotSpec] = []
    critical_load: CriticalLoadSpec | None = None
    limit_load: LimitLoadSpec | None = None

    @field_validator("history")
    @classmethod
    def _unique(cls, v):
        names = [h.name for h in v]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"history names must be unique, repeated: {', '.join(sorted(dup))}")
        return v


class Case(Strict):
    name: str = "case"
    units: str = "mm, N, MPa, t/mm^3, s"
    analysis: Literal["explicit", "static", "buckle"] = "explicit"
    geometry: Geometry
    section: Section
    material: Material
    discretisation: Discretisation = Discretisation()
    sets: dict[str, ParticleSet] = {}
    amplitudes: dict[str, AmplitudeSpec] = {}
    supports: list[SupportSpec] = []
    displacements: list[DisplacementSpec] = []
    loads: list[LoadSpec] = []
    imperfections: list[ImperfectionSpec] = []
    solver: SolverSpec | None = None
    static: StaticSpec = StaticSpec()
    buckle: BuckleSpec = BuckleSpec()
    output: OutputSpec = OutputSpec()

    @model_validator(mode="after")
    def _solver_for_explicit(self):
        if self.analysis == "explicit" and self.solver is None:
            raise ValueError("solver: an explicit analysis needs a [solver] block with "
                             "'duration'")
        return self

    @model_validator(mode="after")
    def _intervals(self):
        if self.solver is None or self.analysis != "explicit":
            return self
        for key in ("history_interval", "field_interval"):
            v = getattr(self.output, key)
            if v is not None and v > self.solver.duration:
                raise ValueError(f"output.{key}: {v:g} is longer than the run "
                                 f"(solver.duration = {self.solver.duration:g})")
        return self

    @model_validator(mode="after")
    def _references(self):
        known_amps = set(self.amplitudes) | {"constant"}
        for group in ("displacements", "loads"):
            for i, c in enumerate(getattr(self, group)):
                if c.amplitude not in known_amps:
                    raise ValueError(f"{group}[{i}].amplitude: unknown amplitude "
                                     f"'{c.amplitude}' (defined: {', '.join(sorted(known_amps))})")
        hist = set(history_columns(self.output.history))
        for i, p in enumerate(self.output.plots):
            for ax in ("x", "y"):  # the first column, time (static: lambda), may be drawn too
                if getattr(p, ax) not in hist | {"time"}:
                    raise ValueError(f"output.plots[{i}].{ax}: no history column named "
                                     f"'{getattr(p, ax)}' (columns: {', '.join(sorted(hist))})")
        for key in ("critical_load", "limit_load"):
            spec = getattr(self.output, key)
            if spec is None:
                continue
            for f in ("load", "displacement", "deflection"):
                v = getattr(spec, f, None)
                if v is not None and v not in hist:
                    raise ValueError(f"output.{key}.{f}: no history column named '{v}'")
        return self


def history_columns(requests) -> list[str]:
    """Column names of history.csv after ``time``: <name> or <name>_<component>."""
    from .explicit import ENERGY_NAMES
    cols = []
    for h in requests:
        if h.type == "energy":
            cols += [f"{h.name}_{e}" for e in ENERGY_NAMES]
        elif h.component == "all":
            cols += [f"{h.name}_{c}" for c in "xyz"]
        else:
            cols.append(h.name)
    return cols


def _key_path(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in ("plate", "cylindrical_panel", "arch", "annulus", "spherical_cap", "mesh",
                      "edge", "box", "cylinder_band", "sphere_band", "nearest", "union",
                      "intersection", "difference", "function-after[_complete(), AmplitudeSpec]"):
            continue  # discriminator tags added by pydantic
        elif str(part).startswith("function-") or str(part).startswith("literal["):
            continue
        else:
            out += ("." if out else "") + str(part)
    return out


def validate_case(data: dict, file="case") -> Case:
    """Validate a parsed case dictionary; raises CaseError (one line, with the key path)."""
    try:
        return Case.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = _key_path(err["loc"])
        msg = err["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
            if ": " in msg and not key and msg.split(": ", 1)[0].replace("[", ".").split(".")[0] \
                    in Case.model_fields:
                key, msg = msg.split(": ", 1)
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see the JSON schema)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        elif "input" in err and err["type"] not in ("value_error",) and not isinstance(
                err["input"], dict):
            msg += f" (got {err['input']!r})"
        raise CaseError(file, key, msg) from None


def load_case(path) -> Case:
    """Read and validate a TOML case file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CaseError(path, "", f"cannot read the file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(path, "", f"not valid TOML: {exc}") from None
    return validate_case(data, path)


def case_json_schema() -> str:
    """The JSON Schema of case files (for editor completion)."""
    return json.dumps(Case.model_json_schema(), indent=2)
