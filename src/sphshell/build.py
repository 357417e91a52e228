"""From a validated case to what the solver takes: geometry, imperfections, model, particle
sets, boundary conditions, solver settings and history requests.

Data flows one way: case -> geometry -> model (particles, neighbours, sets) -> solver.
Errors are :class:`~sphshell.case.CaseError` naming the key of the case that caused them.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import geometry as geo
from .boundary import (CONSTANT, Amplitude, Force, PrescribedDisplacement, PrescribedRotation,
                       Support, ramp, smooth_step)
from .case import Case, CaseError
from .explicit import ExplicitSettings
from .material import ElasticMaterial
from .model import Model, ModelError, model_from_geometry


@dataclass
class BuiltCase:
    """A case built for its run. The geometry is not kept: the model holds what the run needs
    (its normals and tangents would be 48 bytes per particle more for the whole run)."""

    case: Case
    file: Path
    model: Model
    sets: dict  # name -> particle indices
    conditions: list
    settings: ExplicitSettings
    warnings: list


THIN_SPACING_RATIO = 2.0  # spacing / thickness above which first-order gradients are warned of


def physical_warnings(case: Case, model: Model) -> list[str]:
    """Things that are allowed but that the user should know about."""
    out = []
    if case.solver is not None and case.solver.safety_factor > 1.0:
        out.append(f"solver.safety_factor = {case.solver.safety_factor:g} > 1: the time step "
                   f"exceeds the estimated stability limit; expect divergence")
    t = float(np.max(model.thickness))
    s = float(np.min(model.spacing))
    if t > 4.0 * s:
        out.append(f"section.thickness = {t:g} is {t / s:.1f} x the particle spacing: a shell "
                   f"model assumes the thickness small compared to the in-plane size; refining "
                   f"the particles beyond the thickness does not add accuracy")
    ratio = float(np.median(model.spacing / model.thickness))
    if case.discretisation.gradient_order == 1 and ratio > THIN_SPACING_RATIO:
        out.append(f"the particle spacing is {ratio:.1f} x the thickness: with first-order "
                   f"gradients the hourglass penalty stiffens the bending of so thin a shell "
                   f"(measured: +5.4 % end moment of a strip at 2.5 t, 0.75 of the pinched "
                   f"hemisphere's deflection at 12 t); consider [discretisation] "
                   f"gradient_order = 2 (with its director-based penalty: 0.967 of the "
                   f"hemisphere's reference) or finer particles (README, hourglass control "
                   f"across the surface)")
    elif model.hourglass_normal == "membrane" and ratio > THIN_SPACING_RATIO:
        out.append(f"the particle spacing is {ratio:.1f} x the thickness: "
                   f"hourglass_normal = \"membrane\" stiffens the bending of so thin a shell "
                   f"(0.949 of the pinched hemisphere's reference at 12 t, against 0.967 with "
                   f"\"director\", the default of gradient_order = 2)")
    D = model.normal_grad_ref
    curv = np.sqrt(np.max(np.sum(D ** 2, axis=(1, 2))) / 2.0)
    if curv > 0 and t * curv > 0.2:
        out.append(f"section.thickness = {t:g} is {t * curv:.2f} x the smallest radius of "
                   f"curvature: Reissner-Mindlin shell theory assumes t/R << 1")
    return out


def build_geometry(case: Case, file: Path) -> geo.SurfaceGeometry:
    g = case.geometry
    try:
        if g.type == "plate":
            return geo.rectangular_plate(g.length, g.width, g.nx, g.ny, tuple(g.origin))
        if g.type == "cylindrical_panel":
            return geo.cylindrical_panel(g.radius, g.length, g.angle, g.n_arc, g.n_axial, g.axis)
        if g.type == "arch":
            return geo.arch_strip(g.radius, g.angle, g.width, g.n_arc, g.n_width)
        if g.type == "annulus":
            return geo.annular_plate(g.r_inner, g.r_outer, g.n_radial, g.n_circ, g.slit)
        if g.type == "spherical_cap":
            return geo.spherical_cap(g.radius, g.polar_angle, g.n_meridian, g.n_circ,
                                     g.hole_angle, uniform=g.uniform)
        from .mesh import read_surface_mesh
        path = (file.parent / g.file) if not Path(g.file).is_absolute() else Path(g.file)
        try:
            return read_surface_mesh(path)
        except FileNotFoundError:
            raise CaseError(file, "geometry.file", f"mesh file not found: {path}") from None
    except CaseError:
        raise
    except ValueError as exc:
        raise CaseError(file, "geometry", str(exc)) from None


_ALLOWED_FUNCS = {name: getattr(np, name) for name in (
    "sin", "cos", "tan", "exp", "log", "sqrt", "abs", "arctan2", "arcsin", "arccos", "arctan",
    "sinh", "cosh", "tanh", "where", "minimum", "maximum")}


def evaluate_expression(expr: str, variables: dict, file, key) -> np.ndarray:
    """Evaluate an arithmetic expression of named arrays (numpy functions only, no names
    beyond the variables, those functions and pi)."""
    try:
        tree = ast.parse(expr, mode="eval")
    except SyntaxError as exc:
        raise CaseError(file, key, f"not a valid expression: {exc.msg}") from None
    names = dict(_ALLOWED_FUNCS, pi=np.pi, **variables)
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and node.id not in names:
            raise CaseError(file, key, f"unknown name '{node.id}' (allowed: "
                            f"{', '.join(sorted(names))})")
        if isinstance(node, (ast.Attribute, ast.Subscript, ast.Lambda, ast.Call)) and not (
                isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
            raise CaseError(file, key, "only arithmetic and the listed functions are allowed")
    try:
        with np.errstate(all="raise"):
            value = eval(compile(tree, "<expression>", "eval"), {"__builtins__": {}}, names)
    except Exception as exc:  # noqa: BLE001 - any evaluation problem is the user's expression
        raise CaseError(file, key, f"cannot evaluate the expression: {exc}") from None
    value = np.broadcast_to(np.asarray(value, dtype=float), variables["x"].shape)
    if not np.all(np.isfinite(value)):
        raise CaseError(file, key, "the expression is not finite at every particle")
    return value


def apply_imperfections(case: Case, g: geo.SurfaceGeometry, file: Path):
    """Perturb the reference geometry (stress-free); normals are rotated with the surface."""
    if not case.imperfections:
        return g
    X = g.positions
    total = np.zeros_like(X)
    for i, imp in enumerate(case.imperfections):
        key = f"imperfections[{i}]"
        if imp.type == "file":
            path = file.parent / imp.file
            try:
                shape = np.loadtxt(path, delimiter=",", ndmin=2, comments="#")
            except (OSError, ValueError) as exc:
                raise CaseError(file, key + ".file", f"cannot read {path}: {exc}") from None
            if shape.shape != (len(X), 3):
                raise CaseError(file, key + ".file", f"expected {len(X)} rows of dx, dy, dz, "
                                f"got an array of shape {shape.shape}")
            if g.file_order is not None:  # rows in the mesh file's node order
                shape = shape[g.file_order]
            total += imp.amplitude * shape
            continue
        if imp.type == "mode":
            total += imp.amplitude * _buckling_mode(file, key, imp, len(X))
            continue
        if imp.type == "analytic":
            r = np.hypot(X[:, 0], X[:, 1])
            variables = {"x": X[:, 0], "y": X[:, 1], "z": X[:, 2], "r": r,
                         "theta": np.arctan2(X[:, 1], X[:, 0])}
            s = evaluate_expression(imp.expression, variables, file, key + ".expression")
        else:
            s = np.random.default_rng(imp.seed).uniform(-1.0, 1.0, len(X))
        direction = g.normals if imp.direction == "normal" else np.eye(3)[
            "xyz".index(imp.direction)][None, :]
        total += imp.amplitude * s[:, None] * direction
    new = X + total
    normals = _normals_after(g, new)
    return geo.SurfaceGeometry(new, normals, g.areas, g.tangents, g.cells, g.sets, g.spacing,
                               g.file_order)


def _buckling_mode(file, key, imp, n):
    """Mode imp.mode of a buckle run (DIR/modes.npz), scaled to a largest translation of 1."""
    path = file.parent / imp.file
    if path.is_dir():
        path = path / "modes.npz"
    try:
        with np.load(path) as z:
            modes = z["displacements"]
    except (OSError, KeyError, ValueError) as exc:
        raise CaseError(file, key + ".file", f"cannot read buckling modes from {path} "
                        f"({exc}); run the case with analysis = \"buckle\" first") from None
    if modes.shape[1] != n:
        raise CaseError(file, key + ".file", f"the modes in {path} have {modes.shape[1]} "
                        f"particles, this model has {n}")
    if imp.mode > len(modes):
        raise CaseError(file, key + ".mode", f"{path} holds {len(modes)} modes")
    m = modes[imp.mode - 1]
    return m / np.max(np.abs(m))


def _normals_after(g: geo.SurfaceGeometry, points: np.ndarray) -> np.ndarray:
    """Normals of the perturbed surface: area-weighted cell normals, oriented like before."""
    acc = np.zeros_like(points)
    for _, conn in g.cells:
        c = np.asarray(conn)
        p = points[c]
        if c.shape[1] == 3:
            nv = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        else:
            nv = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
        for k in range(c.shape[1]):
            np.add.at(acc, c[:, k], nv)
    norm = np.linalg.norm(acc, axis=1)
    if not g.cells or np.any(norm == 0):
        return g.normals
    n = acc / norm[:, None]
    flip = np.sum(n * g.normals, axis=1) < 0
    n[flip] *= -1
    return n


def select_sets(case: Case, g: geo.SurfaceGeometry, file: Path) -> dict:
    """Evaluate the named particle sets (generator edges and mesh sets are predefined)."""
    X = g.positions
    sets = {name: np.asarray(v, dtype=np.int64) for name, v in g.sets.items()}
    pending = dict(case.sets)
    while pending:
        progressed = False
        for name, spec in list(pending.items()):
            key = f"sets.{name}"
            if spec.type in ("union", "intersection", "difference"):
                missing = [s for s in spec.of if s not in sets]
                if any(s not in sets and s not in pending for s in missing):
                    bad = [s for s in missing if s not in pending][0]
                    raise CaseError(file, key + ".of", f"unknown set '{bad}' (known: "
                                    f"{', '.join(sorted(set(sets) | set(case.sets)))})")
                if missing:
                    continue
                parts = [set(sets[s].tolist()) for s in spec.of]
                if spec.type == "union":
                    sel = set.union(*parts)
                elif spec.type == "intersection":
                    sel = set.intersection(*parts)
                else:
                    sel = parts[0].difference(*parts[1:])
                idx = np.array(sorted(sel), dtype=np.int64)
            elif spec.type in ("edge", "mesh"):
                if spec.name not in g.sets:
                    raise CaseError(file, key + ".name", f"the geometry has no set "
                                    f"'{spec.name}' (it has: {', '.join(sorted(g.sets)) or 'none'})")
                idx = np.asarray(g.sets[spec.name], dtype=np.int64)
            elif spec.type == "box":
                lo, hi = np.asarray(spec.min), np.asarray(spec.max)
                tol = 1e-9 * max(1.0, float(np.ptp(X)))
                idx = np.flatnonzero(np.all((X >= lo - tol) & (X <= hi + tol), axis=1))
            elif spec.type == "nearest":
                idx = np.array([int(np.argmin(np.linalg.norm(X - np.asarray(spec.point), axis=1)))])
            else:
                idx = _band(X, spec)
            if idx.size == 0:
                raise CaseError(file, key, "the set selects no particle")
            sets[name] = idx
            del pending[name]
            progressed = True
        if not progressed:
            raise CaseError(file, "sets", f"circular set definitions: {', '.join(pending)}")
    return sets


def _band(X, spec):
    c = np.asarray(spec.center, float)
    a = np.asarray(spec.axis, float)
    a = a / np.linalg.norm(a)
    d = X - c
    z = d @ a
    radial = d - np.outer(z, a)
    e1 = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = e1 - (e1 @ a) * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    theta = np.arctan2(radial @ e2, radial @ e1)
    if spec.type == "cylinder_band":
        value = {"r": np.linalg.norm(radial, axis=1), "theta": theta, "z": z,
                 "phi": theta}[spec.coordinate]
    else:
        r = np.linalg.norm(d, axis=1)
        value = {"r": r, "theta": np.arccos(np.clip(z / np.maximum(r, 1e-300), -1, 1)),
                 "phi": theta, "z": z}[spec.coordinate]
    tol = 1e-9 * max(1.0, abs(spec.max), abs(spec.min))
    return np.flatnonzero((value >= spec.min - tol) & (value <= spec.max + tol))


def build_amplitude(spec) -> Amplitude:
    if spec.type == "constant":
        return CONSTANT
    if spec.type == "ramp":
        return ramp(spec.duration)
    if spec.type == "smooth_step":
        return smooth_step(spec.duration)
    return Amplitude(tuple(spec.times), tuple(spec.values), smooth=spec.smooth)


def build_conditions(case: Case, sets: dict, file: Path) -> list:
    amps = {name: build_amplitude(a) for name, a in case.amplitudes.items()}
    amps["constant"] = CONSTANT

    def members(key, name):
        if name not in sets:
            raise CaseError(file, key, f"unknown set '{name}' (known: {', '.join(sorted(sets))})")
        return sets[name]

    out = []
    fixed: dict[tuple[int, str], str] = {}
    for i, s in enumerate(case.supports):
        p = members(f"supports[{i}].set", s.set)
        sup = Support(p, tuple(s.dofs))
        for dof in sup.expanded():
            for a in p:
                fixed[(int(a), dof)] = f"supports[{i}]"
        out.append(sup)
    for i, d in enumerate(case.displacements):
        key = f"displacements[{i}]"
        p = members(key + ".set", d.set)
        comps = {c: getattr(d, c) for c in ("ux", "uy", "uz") if getattr(d, c) is not None}
        for c in comps:
            clash = [fixed[(int(a), c)] for a in p if (int(a), c) in fixed]
            if clash:
                raise CaseError(file, key + "." + c, f"this degree of freedom is also fixed by "
                                f"{clash[0]} (a degree of freedom is either fixed or prescribed)")
        if comps:
            out.append(PrescribedDisplacement(p, comps, amps[d.amplitude]))
        if d.rotation is not None:
            out.append(PrescribedRotation(p, tuple(d.rotation), amps[d.amplitude]))
    for i, ld in enumerate(case.loads):
        p = members(f"loads[{i}].set", ld.set)
        out.append(Force(p, tuple(ld.force), amps[ld.amplitude], ld.distributed))
    return out


def build_settings(case: Case) -> ExplicitSettings | None:
    s, o = case.solver, case.output
    if s is None:
        return None
    return ExplicitSettings(
        duration=s.duration, safety_factor=s.safety_factor, viscosity=s.viscosity,
        hourglass=s.hourglass, normal_filter=s.normal_filter, damping=s.damping,
        mass_scaling=s.mass_scaling, rotary_inertia_scaling=s.rotary_inertia_scaling,
        dynamic_relaxation=s.dynamic_relaxation, output_interval=o.history_interval,
        field_interval=o.field_interval, threads=s.threads or None,
        time_step=s.time_step)


def build_case(case: Case, file) -> BuiltCase:
    """Everything the solver needs, from a validated case."""
    file = Path(file)
    g = build_geometry(case, file)
    sets = select_sets(case, g, file)
    g = apply_imperfections(case, g, file)
    mat = ElasticMaterial(case.material.E, case.material.nu, case.material.rho,
                          case.material.shear_factor)
    disc = case.discretisation
    try:
        model = model_from_geometry(g, case.section.thickness, mat, h_factor=disc.h_factor,
                                    gradient_order=disc.gradient_order,
                                    integration_correction=disc.integration_correction,
                                    hourglass_normal=disc.hourglass_normal,
                                    source=str(file))
    except ModelError as exc:
        raise CaseError(file, "geometry", str(exc).split(": ", 1)[-1]) from None
    model.sets.update(sets)
    conditions = build_conditions(case, sets, file)
    for i, h in enumerate(case.output.history):
        if h.set is not None and h.set not in sets:
            raise CaseError(file, f"output.history[{i}].set", f"unknown set '{h.set}'")
        if h.mode == "particle" and h.set is not None and not 0 <= h.particle < len(sets[h.set]):
            raise CaseError(file, f"output.history[{i}].particle",
                            f"index out of range for set '{h.set}' ({len(sets[h.set])} particles)")
    return BuiltCase(case, file, model, sets, conditions, build_settings(case),
                     physical_warnings(case, model))
