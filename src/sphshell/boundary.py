"""Boundary conditions and loads on particle sets, and their time amplitudes.

Degrees of freedom per particle: three translations ux, uy, uz (global axes) and two rotations
r1, r2 about the particle's local in-plane axes t1, t2 (Eq. 13; they turn with the particle).
A rotation about a fixed global axis can also be constrained: rx, ry, rz. Keywords:

* ``clamped``: all translations and rotations fixed;
* ``pinned``: all translations fixed, rotations free;
* ``xsymm`` / ``ysymm`` / ``zsymm``: symmetry about the plane normal to x / y / z (the normal
  translation and the rotations about the two in-plane axes of that plane fixed).

Prescribed displacements set translation components to value * amplitude(t); prescribed
rotations set the total rotation of a particle to the rotation vector value * amplitude(t).
Forces are either per particle or a total force distributed over a set in proportion to the
particle areas. Reactions are the forces the supports exert on the structure.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TRANSLATIONS = {"ux": 0, "uy": 1, "uz": 2}
LOCAL_ROTATIONS = {"r1": 0, "r2": 1}
GLOBAL_ROTATIONS = {"rx": 0, "ry": 1, "rz": 2}
KEYWORDS = {
    "clamped": ("ux", "uy", "uz", "r1", "r2"),
    "encastre": ("ux", "uy", "uz", "r1", "r2"),
    "pinned": ("ux", "uy", "uz"),
    "xsymm": ("ux", "ry", "rz"),
    "ysymm": ("uy", "rx", "rz"),
    "zsymm": ("uz", "rx", "ry"),
}
ALL_DOFS = tuple(TRANSLATIONS) + tuple(LOCAL_ROTATIONS) + tuple(GLOBAL_ROTATIONS)


@dataclass(frozen=True)
class Amplitude:
    """Time history a(t): piecewise linear or smooth-step (C2 quintic) between table points.

    Constant at the first value before the first time and at the last value after the last.
    """

    times: tuple
    values: tuple
    smooth: bool = False

    def __post_init__(self):
        t = np.asarray(self.times, float)
        if len(t) < 1 or len(t) != len(self.values):
            raise ValueError("an amplitude needs as many values as times (at least one)")
        if np.any(np.diff(t) <= 0):
            raise ValueError("amplitude times must increase strictly")

    def __call__(self, t):
        t = np.asarray(t, float)
        tt = np.asarray(self.times, float)
        vv = np.asarray(self.values, float)
        if len(tt) == 1:
            return np.full_like(t, vv[0])
        j = np.clip(np.searchsorted(tt, t) - 1, 0, len(tt) - 2)
        s = np.clip((t - tt[j]) / (tt[j + 1] - tt[j]), 0.0, 1.0)
        if self.smooth:
            s = s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)
        return vv[j] + (vv[j + 1] - vv[j]) * s


def ramp(duration: float) -> Amplitude:
    """Linear ramp from 0 at t = 0 to 1 at t = duration."""
    return Amplitude((0.0, float(duration)), (0.0, 1.0))


def smooth_step(duration: float) -> Amplitude:
    """Smooth step 0 -> 1 over [0, duration], zero velocity and acceleration at both ends."""
    return Amplitude((0.0, float(duration)), (0.0, 1.0), smooth=True)


CONSTANT = Amplitude((0.0,), (1.0,))


@dataclass
class Support:
    """Fix degrees of freedom (names of ALL_DOFS or a keyword) of a particle set."""

    particles: np.ndarray
    dofs: tuple

    def expanded(self) -> tuple:
        out = []
        for dof in self.dofs:
            names = KEYWORDS.get(dof, (dof,))
            for name in names:
                if name not in ALL_DOFS:
                    raise ValueError(f"unknown degree of freedom '{dof}' (expected one of "
                                     f"{', '.join(ALL_DOFS + tuple(KEYWORDS))})")
                out.append(name)
        return tuple(dict.fromkeys(out))


@dataclass
class PrescribedDisplacement:
    """u_k(t) = value_k * amplitude(t) for the given translation components of a set."""

    particles: np.ndarray
    components: dict  # {"ux": value, ...}
    amplitude: Amplitude = CONSTANT


@dataclass
class PrescribedRotation:
    """Total rotation vector value * amplitude(t) (global axes) imposed on a set."""

    particles: np.ndarray
    vector: tuple
    amplitude: Amplitude = CONSTANT


@dataclass
class Force:
    """A force vector on a set: on each particle, or a total spread in proportion to area."""

    particles: np.ndarray
    vector: tuple
    amplitude: Amplitude = CONSTANT
    distributed: bool = False


@dataclass
class BoundaryArrays:
    """Flat arrays of all conditions, as the compiled time loop reads them."""

    trans_mode: np.ndarray  # (n, 3) int8: 0 free, 1 fixed, 2 prescribed
    pt_p: np.ndarray
    pt_c: np.ndarray
    pt_val: np.ndarray
    pt_amp: np.ndarray
    rot_mode: np.ndarray  # (n,) int8: 0 free, 1 axes fixed, 2 all fixed, 3 prescribed
    # rotations about fixed axes (rot_mode 1), one row per such particle (few: edges):
    rot_p: np.ndarray  # (m,) int64 the particles with rot_mode 1, increasing
    rot_axes: np.ndarray  # (m, 3, 3) reference axes of their fixed rotations
    rot_naxes: np.ndarray  # (m,) number of fixed axes
    rot_material: np.ndarray  # (m, 3) bool: the axis turns with the particle (r1, r2)
    pr_p: np.ndarray
    pr_vec: np.ndarray
    pr_amp: np.ndarray
    ld_p: np.ndarray
    ld_vec: np.ndarray
    ld_amp: np.ndarray
    amp_kind: np.ndarray
    amp_ptr: np.ndarray
    amp_t: np.ndarray
    amp_v: np.ndarray
    amplitudes: list = field(default_factory=list)

    def as_tuple(self):
        return (self.trans_mode, self.pt_p, self.pt_c, self.pt_val, self.pt_amp, self.rot_mode,
                self.rot_p, self.rot_axes, self.rot_naxes, self.rot_material, self.pr_p,
                self.pr_vec, self.pr_amp, self.ld_p, self.ld_vec, self.ld_amp, self.amp_kind,
                self.amp_ptr, self.amp_t, self.amp_v)

    @property
    def constrained_translations(self) -> np.ndarray:
        return self.trans_mode > 0

    def fixed_axes(self, a: int) -> list:
        """[(axis, material), ...] of a particle with rot_mode 1: its fixed rotation axes in the
        reference state and whether each turns with the particle."""
        j = int(np.searchsorted(self.rot_p, a))
        if j == len(self.rot_p) or self.rot_p[j] != a:
            return []
        return [(self.rot_axes[j, i], bool(self.rot_material[j, i]))
                for i in range(int(self.rot_naxes[j]))]


class BoundaryError(ValueError):
    """Conflicting or invalid boundary conditions."""


def compile_boundary(model, conditions) -> BoundaryArrays:
    """Turn a list of Support / Prescribed* / Force into the arrays of the time loop."""
    n = model.n
    t1 = model.tangent1

    def local_axis(i, k):  # t1 (r1) or t2 = n x t1 (r2) of particle i (Model.frames)
        return t1[i].copy() if k == 0 else np.cross(model.normals[i], t1[i])
    trans_mode = np.zeros((n, 3), np.int8)
    rot_fix: dict[int, set] = {}  # names of fixed rotational dofs of the particles that have any
    amplitudes: list[Amplitude] = []

    def amp_id(a: Amplitude) -> int:
        for i, b in enumerate(amplitudes):
            if b is a or b == a:
                return i
        amplitudes.append(a)
        return len(amplitudes) - 1

    pt, pr, ld = [], [], []
    for c in conditions:
        p = np.asarray(c.particles, dtype=np.int64)
        if p.size == 0:
            raise BoundaryError(f"{type(c).__name__}: the particle set is empty")
        if isinstance(c, Support):
            for name in c.expanded():
                if name in TRANSLATIONS:
                    k = TRANSLATIONS[name]
                    if np.any(trans_mode[p, k] == 2):
                        raise BoundaryError(f"{name} is both fixed and prescribed")
                    trans_mode[p, k] = 1
                else:
                    for i in p.tolist():
                        rot_fix.setdefault(i, set()).add(name)
        elif isinstance(c, PrescribedDisplacement):
            for name, value in c.components.items():
                if name not in TRANSLATIONS:
                    raise BoundaryError(f"prescribed displacement: unknown component '{name}'")
                k = TRANSLATIONS[name]
                if np.any(trans_mode[p, k] == 1):
                    raise BoundaryError(f"{name} is both fixed and prescribed")
                trans_mode[p, k] = 2
                for i in p:
                    pt.append((i, k, float(value), amp_id(c.amplitude)))
        elif isinstance(c, PrescribedRotation):
            for i in p.tolist():
                rot_fix.setdefault(i, set()).add("prescribed")
                pr.append((i, tuple(map(float, c.vector)), amp_id(c.amplitude)))
        elif isinstance(c, Force):
            vec = np.asarray(c.vector, float)
            share = model.areas[p] / model.areas[p].sum() if c.distributed else np.ones(len(p))
            for i, s in zip(p, share):
                ld.append((i, tuple(vec * s), amp_id(c.amplitude)))
        else:
            raise BoundaryError(f"unknown condition {c!r}")
    rot_mode = np.zeros(n, np.int8)
    rot_rows = []  # (particle, [(axis, material), ...]) of rot_mode 1
    for i in sorted(rot_fix):
        names = rot_fix[i]
        if "prescribed" in names:
            if len(names) > 1:
                raise BoundaryError(f"particle {i}: a rotation is both fixed and prescribed")
            rot_mode[i] = 3
            continue
        local = sorted(names & set(LOCAL_ROTATIONS))
        glob = sorted(names & set(GLOBAL_ROTATIONS))
        if len(local) == 2:
            rot_mode[i] = 2
            continue
        # fixed axes: local ones turn with the particle; the time loop removes the angular
        # velocity along each (Gram-Schmidt against the director, so a drilling axis is inert)
        axes = [(local_axis(i, LOCAL_ROTATIONS[nm]), True) for nm in local]
        axes += [(np.eye(3)[GLOBAL_ROTATIONS[nm]], False) for nm in glob]
        rot_mode[i] = 1
        rot_rows.append((i, axes))
    m = len(rot_rows)
    rot_p = np.array([i for i, _ in rot_rows], np.int64)
    rot_axes = np.zeros((m, 3, 3))
    rot_naxes = np.zeros(m, np.int64)
    rot_material = np.zeros((m, 3), np.bool_)
    for k, (_, axes) in enumerate(rot_rows):
        rot_naxes[k] = len(axes)
        for j, (axis, material) in enumerate(axes):
            rot_axes[k, j] = axis
            rot_material[k, j] = material
    kinds = np.array([1 if a.smooth else 0 for a in amplitudes] or [0], np.int64)
    ptr = np.zeros(max(len(amplitudes), 1) + 1, np.int64)
    tt, vv = [], []
    for i, a in enumerate(amplitudes):
        tt.extend(a.times)
        vv.extend(a.values)
        ptr[i + 1] = len(tt)
    if not amplitudes:
        tt, vv = [0.0], [1.0]
        ptr[1] = 1

    def cols(rows, width):
        if not rows:
            return [np.zeros((0,) + ((3,) if w == 3 else ()), dtype=dt)
                    for w, dt in width]
        out = []
        for j, (w, dt) in enumerate(width):
            out.append(np.array([r[j] for r in rows], dtype=dt))
        return out

    pt_p, pt_c, pt_val, pt_amp = cols(pt, [(1, np.int64), (1, np.int64), (1, float),
                                           (1, np.int64)])
    pr_p, pr_vec, pr_amp = cols(pr, [(1, np.int64), (3, float), (1, np.int64)])
    ld_p, ld_vec, ld_amp = cols(ld, [(1, np.int64), (3, float), (1, np.int64)])
    return BoundaryArrays(trans_mode, pt_p, pt_c, pt_val, pt_amp, rot_mode, rot_p, rot_axes,
                          rot_naxes, rot_material, pr_p, pr_vec.reshape(-1, 3), pr_amp, ld_p,
                          ld_vec.reshape(-1, 3), ld_amp, kinds, ptr, np.array(tt, float),
                          np.array(vv, float), amplitudes)
