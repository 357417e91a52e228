"""Compiled hot loops: internal forces of the SPH shell and the explicit time-step loop (and,
for the set-up, the integration correction's constraint pass, :func:`constraint_pass`).

Discrete form. The internal forces are the exact derivatives of the discrete strain energy

    Pi = sum_a A_a w_a(grad x_a, grad d_a, d_a),   w = 1/2 (N:eps + M:kappa + T.gamma),

with the corrected gradients grad f_a = sum_b (f_b - f_a) G_ab (Eq. 4). This is the
variationally consistent counterpart of the symmetric sum of Eq. (10): with
P_a = dPi/d(grad x_a) (the nominal stress resultant, Eq. 20 integrated over the particle area),

    f_b = - sum_{c in N(b)} P_c G_cb + P_b sum_c G_bc          (translations, Eq. 21)
    m_b = - d_b x [ dPi/dd_b ]                                  (rotations, Eqs. 22-23)

We use it rather than Eq. (10) because (i) forces and energy can never disagree, so the energy
balance is a real check; (ii) linear and angular momentum are conserved exactly for any
corrected kernel (Pi is invariant under rigid motions), which Eq. (10) with corrected kernels
is not; (iii) its tangent is the symmetric Hessian of Pi, needed for linear buckling.

Hourglass control (zero-energy modes of the collocated corrected gradient): a penalty energy
in the spirit of Ganzenmueller (CMAME 2015) and Wu, Zhang & Hu (JCP 2024) on the mismatch between
the actual separation of two particles and the one predicted by the mean of their deformation
gradients, e_ab = (x_b - x_a) - 1/2 (F_a + F_b)(X_b - X_a). The mean makes e vanish for any
field quadratic in the reference coordinates (pure bending) as well as for rigid motions, so the
penalty acts on the checkerboard modes only. Its energy is stored (reported as hourglass energy).

Artificial viscosity: the pairwise Monaghan-type term of Eq. (8), Pi_0ab of Eq. (10), acting
along the current line between particles (momentum conserving, dissipative).

The per-particle loops are gathers over symmetric neighbour lists, except the hourglass pass,
which visits each pair once, from its lower particle, and adds to both ends (its e_ab, k_ab and
viscous force are antisymmetric or symmetric in a and b, so the reverse pair's share is a sign
change: half the pair arithmetic of the gather form). It runs in parallel over the chunks of
NeighbourList.chunks, the even ones and then the odd ones, so that no two threads write to the
same particle; the chunks depend on the lists only, so all loops give results independent of
the number of threads. In the time loop the three force passes run fused, chunk by chunk (pass 1
on chunk c, pass 2 on chunk c - 1, pass 3 on chunk c - 2), in bands of chunks that run in
parallel (:func:`_internal_forces_py`), so that what one pass writes is still in the cache when
the next one reads it instead of going to memory and back (the N = 25 000 plate's whole step on
one thread: 57 -> 49 ns per pair, 250 000: 58 -> 53; the 2 500 one, which fits in the cache,
is unchanged).

Performance notes. Each per-particle loop exists twice from the same code: with
``parallel=True`` (prange) and as a serial twin (prange runs as range), and so does everything
that calls the loops (``advance``, ``hourglass_and_viscosity``; :func:`_variants`). Calls are
kept one level deep where they can be: the force pass's three phases are prange loops of one
function, the step loop calls the per-particle loops themselves, and the single-pass entry
points are the loops, hourglass_and_viscosity excepted (it zeroes and then runs the two
colours). numba links each callee's code into every caller's module, which optimises and
compiles it again, so each level was one more copy to compile. The
step loop receives the force pass of its chain as a first-class function rather than linking
it in (:func:`advance_entry`), so that the two compile independently. The
Python entry points run the serial chain when numba runs on one thread: no parallel region is
started (a few microseconds each, six to eight per step, noticeable in small models), and a
one-thread run compiles serial code only (the parallel chain more than doubled the cold-start
compilation of the paper's column). The arithmetic of a particle is identical in both, so the
state does not depend on the thread count (tested bit for bit); the energy sums of a step are prange
reductions, whose order (hence last bits) does, and with them the kinetic-damping restarts of
dynamic relaxation, which compare two kinetic energies. Pair and neighbour indices are
converted to unsigned integers before they index an array, so that numba emits no
negative-index wraparound code in the inner loops. In large models (PREFETCH_FROM, set from
this machine's last-level cache) the gathers prefetch the reverse-pair weights G_cb of a
particle a few places ahead (:func:`_prefetch`): reads scattered over the neighbours' lists,
which the hardware prefetchers do not predict, while they do predict the passes' sequential
streams (prefetching those too made the step slower). In the hourglass pass the factors 2
and 1/2
of the force and the energy are applied once per particle instead of once per pair (scaling by
a power of two is exact, so the sums are unchanged), and the viscosity tests the sign of the
approach velocity before it takes a square root. The rotation updates (Rodrigues' formula, the
normal filter's arcsine) use Taylor series exact to rounding at the small angles of a time step
instead of sqrt, sin, cos and asin. Rotations are composed with scalar 3x3
products (no temporary arrays, no BLAS call per particle) and the constraint step uses scratch
arrays allocated once per ``advance`` call. The per-particle loops are compiled with one
"fast math" flag only, ``contract`` (FP_FLAGS): a * b + c may become a fused multiply-add, one
rounding instead of two (as C compilers do by default), which made the step about 20 % faster
(25 000 particles: 44 -> 34 ns per pair) and moves results by about 1e-11 relative. Nothing
else: no reassociation, so the inner reductions keep their order and are not vectorised, and no
assumption of finite values, so a diverging state still shows as NaN or inf. Memory: neighbour
indices are int32, and the hourglass pass forms the reference pair coordinates (X_b - X_a in
the bases [A1 A2 N] of a and of b) from the positions and the per-particle inverse bases
instead of reading a stored (npairs, 3) array and its reverse-pair entry; it also forms the
hourglass pair stiffness k_ab = C_m A_a A_b W_ab / r_ab^2 from the stored kernel value (a
division per pair, hidden behind the rest of the pair's work) and, for approaching pairs
only, the kernel slope dW/dr of the viscosity (a square root; one division gives both 1/r and
1/h_ab). The kernel values W_ab stay stored: forming them in the normal filter too (a square
root and a division per pair) made the step about 15 % slower. Per particle, the hourglass
pass leaves its force in f_cons, which the gather pass completes (no separate pair-force
array); the filtered directors use v_new (free once copied to v); the loads are added to
v_new load by load (no (n, 3) load array); grad_d, the strains and the resultants are written
only when the caller passes arrays with rows.
"""

import inspect
import math
import types

import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange, types as nbtypes
from numba.core import cgutils
from numba.extending import intrinsic

from .kernel import SIGMA_2D, cubic_spline
from .kinematics import (bending_strain, membrane_strain, shear_strain, to_contravariant_tensor,
                         to_local_tensor)
from .material import (bending_stiffness, membrane_stiffness, plane_stress_resultant,
                       shear_to_membrane_rigidity,
                       transverse_shear_resultant)

_U = np.uint64  # unsigned indices: no negative-index wraparound code in the inner loops
# fused multiply-add (one rounding for a * b + c) and nothing else of "fast math": no
# reassociation, no assumption of finite values (module doc, performance notes)
FP_FLAGS = {"contract"}
# below these squared angles the rotation kernels use Taylor series exact to rounding
SERIES_THETA2_MAX = 1e-2  # Rodrigues: th < 0.1
ASIN_SERIES_S2_MAX = 1e-4  # the normal filter's arcsine: sin < 0.01
BLOCK = 256  # particles per iteration of the per-particle prange loops of the passes
# bands of the fused force pass (band_count): at least BAND_MIN_CHUNKS chunks each, about
# BAND_CHUNKS where there are enough, at most MAX_BANDS
BAND_MIN_CHUNKS = 4
BAND_CHUNKS = 8
MAX_BANDS = 64
# from this many particles the gathers of pass 3 prefetch the reverse-pair weights G_cb of the
# particle PREFETCH_AHEAD ahead (_gather_range): scattered reads, which the hardware does not
# predict, of models that no longer fit the last-level cache (this machine: plates of 250 000
# and 10^6 particles 4-6 % faster on one thread; 25 000 unchanged; 2 500, in the cache, 6 %
# slower, hence the threshold)
PREFETCH_FROM = 20_000
PREFETCH_AHEAD = 4


def _twins(loop):
    """(parallel, serial) compilations of one per-particle loop written with prange.

    The serial twin is a copy of the Python function under another name (its own cache entry)
    compiled without parallel=True, where prange is a plain range.
    """
    twin = types.FunctionType(loop.__code__, loop.__globals__, loop.__name__ + "_serial",
                              loop.__defaults__, loop.__closure__)
    twin.__qualname__ = loop.__qualname__ + "_serial"
    twin.__module__ = loop.__module__
    twin.__doc__ = loop.__doc__
    return (njit(cache=True, parallel=True, nogil=True, fastmath=FP_FLAGS)(loop),
            njit(cache=True, nogil=True, fastmath=FP_FLAGS)(twin))


def _variants(func, **calls):
    """(parallel, serial) compilations of a function that calls per-particle loops or other
    variant pairs: each copy sees, under the names given, the parallel or the serial member of
    each pair (a copy of the module namespace with those names rebound), so a serial run
    compiles serial code only and never pays for the parallel regions (nor their compilation).
    Each copy has its own name, hence its own cache entry.
    """
    out = []
    for k, suffix in enumerate(("_parallel", "_serial")):
        namespace = dict(func.__globals__)
        namespace.update({name: pair[k] for name, pair in calls.items()})
        copy = types.FunctionType(func.__code__, namespace, func.__name__ + suffix,
                                  func.__defaults__, func.__closure__)
        copy.__qualname__ = func.__qualname__ + suffix
        copy.__module__ = func.__module__
        copy.__doc__ = func.__doc__
        out.append(njit(cache=True, nogil=True)(copy))
    return tuple(out)


def _by_threads(pair, name, doc):
    """Python entry point that runs the serial member of a variant pair on one numba thread."""
    parallel, serial = pair

    def entry(*args):
        return (serial if numba.get_num_threads() == 1 else parallel)(*args)

    entry.__name__ = entry.__qualname__ = name
    entry.__doc__ = doc
    entry.parallel, entry.serial = parallel, serial
    return entry


# --------------------------------------------------------------------------------------------
# internal forces
# --------------------------------------------------------------------------------------------
@intrinsic
def _prefetch(typingctx, arr, index):
    """Hint that element ``index`` of the C-contiguous arr (flat position) will be read soon
    (LLVM's llvm.prefetch: read, high locality, data cache). A hint only: it changes no result
    and does not fault on any address (compiles with numba 0.59 / LLVM 14 to 0.68 / LLVM 22)."""
    if (not isinstance(arr, nbtypes.Array) or arr.layout != "C"
            or not isinstance(index, nbtypes.Integer)):
        return None

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        address = builder.gep(data, [args[1]])
        i32 = ir.IntType(32)
        hint = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [address.type, i32, i32, i32]),
            "llvm.prefetch.p0")
        builder.call(hint, [address, ir.Constant(i32, 0), ir.Constant(i32, 3),
                            ir.Constant(i32, 1)])
        return context.get_dummy_value()
    return nbtypes.void(arr, index), codegen


@njit(cache=True)
def _store_gradient(out, a, g1x, g1y, g1z, g2x, g2y, g2z):
    """out[a] = [g_1 g_2] (3 x 2): a gradient of Eq. (4), columns along the reference axes."""
    out[a, 0, 0] = g1x
    out[a, 1, 0] = g1y
    out[a, 2, 0] = g1z
    out[a, 0, 1] = g2x
    out[a, 1, 1] = g2y
    out[a, 2, 1] = g2z


@njit(cache=True)
def _store_row8(out, a, v0, v1, v2, v3, v4, v5, v6, v7):
    """out[a, :] = (v0, ..., v7): a row of resultants or strains (local frame)."""
    out[a, 0] = v0
    out[a, 1] = v1
    out[a, 2] = v2
    out[a, 3] = v3
    out[a, 4] = v4
    out[a, 5] = v5
    out[a, 6] = v6
    out[a, 7] = v7


@njit(cache=True, nogil=True, fastmath=FP_FLAGS)
def _strains_range(lo, hi, x, d, ptr, idx, G, K, metric_ref, curv_ref, shear_ref, area, thick, E,
                   nu, kshear, grad_x, grad_d, P, Q, S, res, strain, energy):
    """Pass 1 on the particles lo <= a < hi (:func:`strains_and_resultants`)."""
    n = x.shape[0]
    keep_grad_d = grad_d.shape[0] == n  # optional outputs: empty arrays skip them
    keep_strain = strain.shape[0] == n
    keep_res = res.shape[0] == n
    keep_forces = P.shape[0] == n  # no rows: resultants (or strains) of a state only
    for a in range(lo, hi):
        xa0, xa1, xa2 = x[a, 0], x[a, 1], x[a, 2]
        da0, da1, da2 = d[a, 0], d[a, 1], d[a, 2]
        a1x = a1y = a1z = a2x = a2y = a2z = 0.0
        d1x = d1y = d1z = d2x = d2y = d2z = 0.0
        for p in range(_U(ptr[a]), _U(ptr[a + 1])):  # Eq. (4): grad f_a = sum_b (f_b - f_a) G_ab
            b = _U(idx[p])
            g0 = G[p, 0]
            g1 = G[p, 1]
            dx0 = x[b, 0] - xa0
            dx1 = x[b, 1] - xa1
            dx2 = x[b, 2] - xa2
            dd0 = d[b, 0] - da0
            dd1 = d[b, 1] - da1
            dd2 = d[b, 2] - da2
            a1x += dx0 * g0
            a1y += dx1 * g0
            a1z += dx2 * g0
            a2x += dx0 * g1
            a2y += dx1 * g1
            a2z += dx2 * g1
            d1x += dd0 * g0
            d1y += dd1 * g0
            d1z += dd2 * g0
            d2x += dd0 * g1
            d2y += dd1 * g1
            d2z += dd2 * g1
        if keep_forces:
            _store_gradient(grad_x, a, a1x, a1y, a1z, a2x, a2y, a2z)
        if keep_grad_d:
            _store_gradient(grad_d, a, d1x, d1y, d1z, d2x, d2y, d2z)
        e00, e11, e01 = membrane_strain(a1x, a1y, a1z, a2x, a2y, a2z,
                                        metric_ref[a, 0], metric_ref[a, 1],
                                        metric_ref[a, 2])
        k00, k11, k01 = bending_strain(a1x, a1y, a1z, a2x, a2y, a2z, d1x, d1y, d1z,
                                       d2x, d2y, d2z, curv_ref[a, 0], curv_ref[a, 1],
                                       curv_ref[a, 2])
        c0, c1 = shear_strain(a1x, a1y, a1z, a2x, a2y, a2z, da0, da1, da2,
                              shear_ref[a, 0], shear_ref[a, 1])
        K00, K01, K10, K11 = K[a, 0, 0], K[a, 0, 1], K[a, 1, 0], K[a, 1, 1]
        le00, le11, le01 = to_local_tensor(K00, K01, K10, K11, e00, e11, e01)  # Eq. (18)
        lk00, lk11, lk01 = to_local_tensor(K00, K01, K10, K11, k00, k11, k01)
        lg0 = K00 * c0 + K10 * c1
        lg1 = K01 * c0 + K11 * c1
        t = thick[a]
        N00, N11, N01 = plane_stress_resultant(membrane_stiffness(E, nu, t), nu, le00, le11, le01)
        M00, M11, M01 = plane_stress_resultant(bending_stiffness(E, nu, t), nu, lk00, lk11, lk01)
        T0, T1 = transverse_shear_resultant(E, nu, t, kshear, lg0, lg1)
        if keep_res:
            _store_row8(res, a, N00, N11, N01, M00, M11, M01, T0, T1)
        if keep_strain:
            _store_row8(strain, a, le00, le11, le01, lk00, lk11, lk01, lg0, lg1)
        if not keep_forces:
            continue
        A = area[a]
        energy[a] = 0.5 * A * (N00 * le00 + N11 * le11 + 2.0 * N01 * le01
                               + M00 * lk00 + M11 * lk11 + 2.0 * M01 * lk01
                               + T0 * lg0 + T1 * lg1)
        n00, n11, n01 = to_contravariant_tensor(K00, K01, K10, K11, N00, N11, N01)
        m00, m11, m01 = to_contravariant_tensor(K00, K01, K10, K11, M00, M11, M01)
        s0 = K00 * T0 + K01 * T1
        s1 = K10 * T0 + K11 * T1
        # dPi/d a_g = A (N^gb a_b + M^gb d_b + T^g d)   dPi/d d_g = A M^ag a_a   dPi/dd = A T^a a_a
        P[a, 0, 0] = A * (n00 * a1x + n01 * a2x + m00 * d1x + m01 * d2x + s0 * da0)
        P[a, 1, 0] = A * (n00 * a1y + n01 * a2y + m00 * d1y + m01 * d2y + s0 * da1)
        P[a, 2, 0] = A * (n00 * a1z + n01 * a2z + m00 * d1z + m01 * d2z + s0 * da2)
        P[a, 0, 1] = A * (n01 * a1x + n11 * a2x + m01 * d1x + m11 * d2x + s1 * da0)
        P[a, 1, 1] = A * (n01 * a1y + n11 * a2y + m01 * d1y + m11 * d2y + s1 * da1)
        P[a, 2, 1] = A * (n01 * a1z + n11 * a2z + m01 * d1z + m11 * d2z + s1 * da2)
        Q[a, 0, 0] = A * (m00 * a1x + m01 * a2x)
        Q[a, 1, 0] = A * (m00 * a1y + m01 * a2y)
        Q[a, 2, 0] = A * (m00 * a1z + m01 * a2z)
        Q[a, 0, 1] = A * (m01 * a1x + m11 * a2x)
        Q[a, 1, 1] = A * (m01 * a1y + m11 * a2y)
        Q[a, 2, 1] = A * (m01 * a1z + m11 * a2z)
        S[a, 0] = A * (s0 * a1x + s1 * a2x)
        S[a, 1] = A * (s0 * a1y + s1 * a2y)
        S[a, 2] = A * (s0 * a1z + s1 * a2z)


def _strains_loop(x, d, ptr, idx, G, K, metric_ref, curv_ref, shear_ref, area, thick, E, nu,
                  kshear, grad_x, grad_d, P, Q, S, res, strain, energy):
    """Pass 1: corrected gradients, strains (Eqs. 14-18), resultants (Eq. 19), dPi/d(grad).

    grad_d (n, 3, 2), strain (n, 8) and res (n, 8) are outputs only (for the tangent and the
    user): passed with no rows, they are not written (the explicit time loop does not keep
    them). Passed with P of no rows, grad_x, P, Q, S and energy are not written either: the
    resultants (and strains) of a state alone, which the explicit field output forms on demand."""
    n = x.shape[0]
    for j in prange((n + BLOCK - 1) // BLOCK):
        _strains_range(j * BLOCK, min(n, (j + 1) * BLOCK), x, d, ptr, idx, G, K, metric_ref,
                       curv_ref, shear_ref, area, thick, E, nu, kshear, grad_x, grad_d, P, Q, S,
                       res, strain, energy)


# the loops themselves are the entry points (no function that calls them: each level of call
# is one more copy of the callee's code to compile, _internal_forces_py)
_strains_and_resultants = _twins(_strains_loop)
strains_and_resultants = _by_threads(_strains_and_resultants, "strains_and_resultants",
                                     _strains_loop.__doc__)


@njit(cache=True)
def _spline_slope(q, inv_h):
    """dW/dr of Eq. (2) from q = r/h and 1/h (no division): sigma/h (3 (1 - q)_+^2 -
    3/4 (2 - q)_+^2), sigma = 10 / (7 pi h^2), the two pieces of Eq. (2) without branches."""
    a = max(2.0 - q, 0.0)
    b = max(1.0 - q, 0.0)
    return SIGMA_2D * inv_h * inv_h * inv_h * (3.0 * b * b - 0.75 * a * a)


@njit(cache=True)
def normal_mismatch_weight(mode, t, rr):
    """g of the hourglass penalty's normal part 1/2 k g (e.m)^2 taken off |e|^2: mode 1
    ("bending") g = 1 - min(1, t^2 / 12 r^2), the part left being the bending rigidity's share;
    mode 2 ("director") g = 1, all of it (the chord term replaces it)."""
    return 1.0 - min(1.0, t * t / (12.0 * rr)) if mode == 1 else 1.0


@njit(cache=True, nogil=True)
def _hourglass_zero_range(lo, hi, f_cons, f_visc, e_hg):
    """f_cons, f_visc, e_hg = 0 on the particles lo <= a < hi (before the pass adds to them)."""
    for a in range(lo, hi):
        f_cons[a, 0] = f_cons[a, 1] = f_cons[a, 2] = 0.0
        f_visc[a, 0] = f_visc[a, 1] = f_visc[a, 2] = 0.0
        e_hg[a] = 0.0


def _hourglass_zero_loop(f_cons, f_visc, e_hg):
    n = f_cons.shape[0]
    for j in prange((n + BLOCK - 1) // BLOCK):
        _hourglass_zero_range(j * BLOCK, min(n, (j + 1) * BLOCK), f_cons, f_visc, e_hg)


@njit(cache=True, nogil=True, fastmath=FP_FLAGS)
def _hourglass_chunk(c, chunks, x, v, d, X, N0, ptr, idx, basis_inv, wk, h, c_hg, hg_normal,
                     area, thick, E, nu, kshear, rho, mu_visc, c_sound, grad_x, P, S, f_cons,
                     f_visc, e_hg):
    """Pass 2 on the pairs (a, b > a) of the particles a of chunk c (:func:`
    hourglass_and_viscosity`): adds to a and to b, which is in chunk c or c + 1."""
    cm_per_t = membrane_stiffness(E, nu, 1.0)  # C_m = E t / (1 - nu^2) per unit thickness
    shear_ratio = shear_to_membrane_rigidity(kshear, nu)  # the chord penalty's rigidity
    for a in range(_U(chunks[c]), _U(chunks[c + 1])):
        fx = fy = fz = 0.0
        vx = vy = vz = 0.0
        p00 = p10 = p20 = p01 = p11 = p21 = 0.0
        s0 = s1 = s2 = 0.0
        energy = 0.0
        xa0, xa1, xa2 = x[a, 0], x[a, 1], x[a, 2]
        da0, da1, da2 = d[a, 0], d[a, 1], d[a, 2]
        va0, va1, va2 = v[a, 0], v[a, 1], v[a, 2]
        ta = thick[a]
        ha = h[a]
        Aa = area[a]
        a1x, a1y, a1z = grad_x[a, 0, 0], grad_x[a, 1, 0], grad_x[a, 2, 0]
        a2x, a2y, a2z = grad_x[a, 0, 1], grad_x[a, 1, 1], grad_x[a, 2, 1]
        Xa0, Xa1, Xa2 = X[a, 0], X[a, 1], X[a, 2]
        Ba00, Ba01, Ba02 = basis_inv[a, 0, 0], basis_inv[a, 0, 1], basis_inv[a, 0, 2]
        Ba10, Ba11, Ba12 = basis_inv[a, 1, 0], basis_inv[a, 1, 1], basis_inv[a, 1, 2]
        Ba20, Ba21, Ba22 = basis_inv[a, 2, 0], basis_inv[a, 2, 1], basis_inv[a, 2, 2]
        p0 = _U(ptr[a])
        p1 = _U(ptr[a + 1])
        while p0 < p1 and _U(idx[p0]) < a:  # the list is sorted: pairs b > a from p0 on
            p0 += _U(1)
        for p in range(p0, p1):
            b = _U(idx[p])
            dx0 = x[b, 0] - xa0
            dx1 = x[b, 1] - xa1
            dx2 = x[b, 2] - xa2
            # reference separation X_b - X_a: the pair coordinates, the hourglass stiffness
            # and the kernel slope are formed from it (and the stored kernel W_ab)
            DX0 = X[b, 0] - Xa0
            DX1 = X[b, 1] - Xa1
            DX2 = X[b, 2] - Xa2
            rr_ref = DX0 * DX0 + DX1 * DX1 + DX2 * DX2
            tab = 0.5 * (ta + thick[b])
            if c_hg > 0.0:
                # reference separation in the bases [A1 A2 N] of a (c) and of b (r): c is
                # the pair's coordinates, -r those of the reverse pair (Model.pair_coords)
                c0 = Ba00 * DX0 + Ba01 * DX1 + Ba02 * DX2
                c1 = Ba10 * DX0 + Ba11 * DX1 + Ba12 * DX2
                c2 = Ba20 * DX0 + Ba21 * DX1 + Ba22 * DX2
                r0 = (basis_inv[b, 0, 0] * DX0 + basis_inv[b, 0, 1] * DX1
                      + basis_inv[b, 0, 2] * DX2)
                r1 = (basis_inv[b, 1, 0] * DX0 + basis_inv[b, 1, 1] * DX1
                      + basis_inv[b, 1, 2] * DX2)
                r2 = (basis_inv[b, 2, 0] * DX0 + basis_inv[b, 2, 1] * DX1
                      + basis_inv[b, 2, 2] * DX2)
                # e_ab = (x_b - x_a) - 1/2 (F_a + F_b)(X_b - X_a), F dX = c1 a1 + c2 a2 + c3 d;
                # e_ba = -e_ab (c and r swap and change sign)
                e0 = dx0 - 0.5 * (c0 * a1x + c1 * a2x + c2 * da0
                                  + r0 * grad_x[b, 0, 0] + r1 * grad_x[b, 0, 1] + r2 * d[b, 0])
                e1 = dx1 - 0.5 * (c0 * a1y + c1 * a2y + c2 * da1
                                  + r0 * grad_x[b, 1, 0] + r1 * grad_x[b, 1, 1] + r2 * d[b, 1])
                e2 = dx2 - 0.5 * (c0 * a1z + c1 * a2z + c2 * da2
                                  + r0 * grad_x[b, 2, 0] + r1 * grad_x[b, 2, 1] + r2 * d[b, 2])
                # k_ab = C_m(t_ab) A_a A_b W_ab / r_ab^2 (hourglass_pair_stiffness)
                k = c_hg * (cm_per_t * tab * Aa * area[b] * wk[p] / rr_ref)
                q0 = q1 = q2 = 0.0  # dPi/dd, the part common to both ends
                u0 = u1 = u2 = 0.0  # force on a (x 2), -force on b (x 2): chord part
                qe = 0.0  # twice the pair's energy share of each end: chord part
                if hg_normal > 0.0:
                    # normal part of e along m = (d_a + d_b)/2: scaled by the bending
                    # rigidity, 1/2 k (|e|^2 - g (e.m)^2), g = 1 - min(1, t^2 / 12 r^2)
                    # ("bending"), or removed (g = 1) and replaced by the chord's mismatch
                    # with the directors, c = (x_b - x_a).m - (X_b - X_a).M, 1/2 k_n c^2 with
                    # the shear rigidity ("director", hourglass_normal_energy); k e becomes
                    # k (e - g s m), s = e.m, and m adds -k g s e to dPi/dd of both ends
                    g = normal_mismatch_weight(hg_normal, tab, rr_ref)
                    m0 = 0.5 * (da0 + d[b, 0])
                    m1 = 0.5 * (da1 + d[b, 1])
                    m2 = 0.5 * (da2 + d[b, 2])
                    gs = g * (e0 * m0 + e1 * m1 + e2 * m2)
                    q0 = -k * gs * e0
                    q1 = -k * gs * e1
                    q2 = -k * gs * e2
                    ke0 = k * (e0 - gs * m0)
                    ke1 = k * (e1 - gs * m1)
                    ke2 = k * (e2 - gs * m2)
                    if hg_normal == 2.0:
                        kn = k * shear_ratio
                        cn = (dx0 * m0 + dx1 * m1 + dx2 * m2) - 0.5 * (
                            DX0 * (N0[a, 0] + N0[b, 0]) + DX1 * (N0[a, 1] + N0[b, 1])
                            + DX2 * (N0[a, 2] + N0[b, 2]))
                        knc = kn * cn
                        u0 = knc * m0  # force on a (x 2 below): k_n c m; on b: -k_n c m
                        u1 = knc * m1
                        u2 = knc * m2
                        q0 += knc * dx0  # dPi/dd of either end: k_n c (x_b - x_a)
                        q1 += knc * dx1
                        q2 += knc * dx2
                        qe = knc * cn
                else:
                    ke0 = k * e0
                    ke1 = k * e1
                    ke2 = k * e2
                # energy 1/2 k e.(e - g s m), half to each end; force 2 k (e - g s m) on a
                # and its opposite on b (the factors 2 and 1/2 of a's sums are applied after
                # the loop: scaling by a power of two is exact)
                qe += ke0 * e0 + ke1 * e1 + ke2 * e2
                u0 += ke0
                u1 += ke1
                u2 += ke2
                energy += qe
                fx += u0
                fy += u1
                fz += u2
                p00 -= ke0 * c0
                p10 -= ke1 * c0
                p20 -= ke2 * c0
                p01 -= ke0 * c1
                p11 -= ke1 * c1
                p21 -= ke2 * c1
                s0 += q0 - ke0 * c2
                s1 += q1 - ke1 * c2
                s2 += q2 - ke2 * c2
                # the reverse pair (b, a): its coordinates are -r, its e and k e are -e, -k e
                e_hg[b] += 0.5 * qe
                f_cons[b, 0] -= u0 + u0
                f_cons[b, 1] -= u1 + u1
                f_cons[b, 2] -= u2 + u2
                P[b, 0, 0] -= ke0 * r0
                P[b, 1, 0] -= ke1 * r0
                P[b, 2, 0] -= ke2 * r0
                P[b, 0, 1] -= ke0 * r1
                P[b, 1, 1] -= ke1 * r1
                P[b, 2, 1] -= ke2 * r1
                S[b, 0] += q0 - ke0 * r2
                S[b, 1] += q1 - ke1 * r2
                S[b, 2] += q2 - ke2 * r2
            if mu_visc > 0.0:
                w0 = va0 - v[b, 0]
                w1 = va1 - v[b, 1]
                w2 = va2 - v[b, 2]
                # Eq. (8): theta_ab = v_ab . x_ab / |x_ab|, with x_ab = x_a - x_b = -dx; only
                # approaching pairs (theta < 0, i.e. wd > 0) are damped: tested before the
                # sqrt
                wd = w0 * dx0 + w1 * dx1 + w2 * dx2
                if wd > 0.0:
                    r = math.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
                    hab = 0.5 * (ha + h[b])
                    u = 1.0 / (r * hab)  # one division gives 1/r and 1/h_ab
                    inv_r = u * hab
                    inv_h = u * r
                    th = -wd * inv_r
                    pi_ab = mu_visc * (-c_sound * th + 2.0 * th * th)  # rho0 Pi_0ab, Eq. (10)
                    dw = _spline_slope(math.sqrt(rr_ref) * inv_h, inv_h)  # dW/dr, reference
                    coefv = rho * tab * Aa * area[b] * pi_ab * (-dw) * inv_r
                    vx -= coefv * dx0  # pushes a away from b, and b away from a
                    vy -= coefv * dx1
                    vz -= coefv * dx2
                    f_visc[b, 0] += coefv * dx0
                    f_visc[b, 1] += coefv * dx1
                    f_visc[b, 2] += coefv * dx2
        f_cons[a, 0] += 2.0 * fx  # hourglass part; the gather pass subtracts dPi/dx
        f_cons[a, 1] += 2.0 * fy
        f_cons[a, 2] += 2.0 * fz
        f_visc[a, 0] += vx
        f_visc[a, 1] += vy
        f_visc[a, 2] += vz
        e_hg[a] += 0.5 * energy
        P[a, 0, 0] += p00
        P[a, 1, 0] += p10
        P[a, 2, 0] += p20
        P[a, 0, 1] += p01
        P[a, 1, 1] += p11
        P[a, 2, 1] += p21
        S[a, 0] += s0
        S[a, 1] += s1
        S[a, 2] += s2


def _hourglass_chunks_loop(parity, chunks, x, v, d, X, N0, ptr, idx, basis_inv, wk, h, c_hg,
                           hg_normal, area, thick, E, nu, kshear, rho, mu_visc, c_sound, grad_x,
                           P, S, f_cons, f_visc, e_hg):
    # the chunks of one colour (parity): none writes to a particle another one writes to
    for jc in prange((chunks.shape[0] - 1 - parity + 1) // 2):
        _hourglass_chunk(2 * jc + parity, chunks, x, v, d, X, N0, ptr, idx, basis_inv, wk, h,
                         c_hg, hg_normal, area, thick, E, nu, kshear, rho, mu_visc, c_sound,
                         grad_x, P, S, f_cons, f_visc, e_hg)


_hourglass_zero_parallel, _hourglass_zero_serial = _twins(_hourglass_zero_loop)
_hourglass_parallel, _hourglass_serial = _twins(_hourglass_chunks_loop)
_hourglass_zero = _hourglass_zero_serial  # the loops a pass calls; rebound per chain by _variants
_hourglass_pass = _hourglass_serial


def _hourglass_and_viscosity_py(x, v, d, X, N0, ptr, idx, chunks, basis_inv, wk, h, c_hg,
                                hg_normal, area, thick, E, nu, kshear, rho, mu_visc, c_sound,
                                grad_x, P, S, f_cons, f_visc, e_hg):
    """Pass 2: hourglass penalty (energy-based) and artificial viscosity (Eq. 8), pairwise.

    Each pair is visited once, from its lower particle, and adds to both ends; the chunks of
    NeighbourList.chunks run in parallel one colour at a time (the even ones, then the odd
    ones), after f_cons, f_visc and e_hg are zeroed; P and S receive their hourglass parts on
    top of the strain pass's. The pair stiffness k_ab = C_m A_a A_b W_ab / r_ab^2 and the
    kernel slope dW/dr of the viscosity are formed pair by pair from the reference positions,
    the smoothing lengths and the stored kernel values wk (one division per pair, none per
    approaching pair beyond the viscosity's own), not read from per-pair arrays."""
    _hourglass_zero(f_cons, f_visc, e_hg)
    for parity in range(2):
        _hourglass_pass(parity, chunks, x, v, d, X, N0, ptr, idx, basis_inv, wk, h, c_hg,
                        hg_normal, area, thick, E, nu, kshear, rho, mu_visc, c_sound, grad_x, P,
                        S, f_cons, f_visc, e_hg)


_hourglass_and_viscosity = _variants(_hourglass_and_viscosity_py,
                                     _hourglass_zero=(_hourglass_zero_parallel,
                                                      _hourglass_zero_serial),
                                     _hourglass_pass=(_hourglass_parallel, _hourglass_serial))
hourglass_and_viscosity = _by_threads(_hourglass_and_viscosity, "hourglass_and_viscosity",
                                      _hourglass_and_viscosity_py.__doc__)


@njit(cache=True, nogil=True, fastmath=FP_FLAGS)
def _gather_range(lo, hi, d, ptr, idx, rev, G, gsum, P, Q, S, f_cons, tau):
    """Pass 3 on the particles lo <= b < hi (:func:`gather_forces`)."""
    n = d.shape[0]
    prefetch = n >= PREFETCH_FROM
    for b in range(lo, hi):
        ahead = b + PREFETCH_AHEAD
        if prefetch and ahead < n:  # the G_cb that the particle ahead will read (PREFETCH_FROM)
            for p in range(_U(ptr[ahead]), _U(ptr[ahead + 1])):
                _prefetch(G, _U(rev[p]) * _U(2))
        g0 = -(P[b, 0, 0] * gsum[b, 0] + P[b, 0, 1] * gsum[b, 1])
        g1 = -(P[b, 1, 0] * gsum[b, 0] + P[b, 1, 1] * gsum[b, 1])
        g2 = -(P[b, 2, 0] * gsum[b, 0] + P[b, 2, 1] * gsum[b, 1])
        h0 = S[b, 0] - (Q[b, 0, 0] * gsum[b, 0] + Q[b, 0, 1] * gsum[b, 1])
        h1 = S[b, 1] - (Q[b, 1, 0] * gsum[b, 0] + Q[b, 1, 1] * gsum[b, 1])
        h2 = S[b, 2] - (Q[b, 2, 0] * gsum[b, 0] + Q[b, 2, 1] * gsum[b, 1])
        for p in range(_U(ptr[b]), _U(ptr[b + 1])):
            c = _U(idx[p])
            q = _U(rev[p])  # pair (c, b): G_cb
            w0 = G[q, 0]
            w1 = G[q, 1]
            g0 += P[c, 0, 0] * w0 + P[c, 0, 1] * w1
            g1 += P[c, 1, 0] * w0 + P[c, 1, 1] * w1
            g2 += P[c, 2, 0] * w0 + P[c, 2, 1] * w1
            h0 += Q[c, 0, 0] * w0 + Q[c, 0, 1] * w1
            h1 += Q[c, 1, 0] * w0 + Q[c, 1, 1] * w1
            h2 += Q[c, 2, 0] * w0 + Q[c, 2, 1] * w1
        f_cons[b, 0] -= g0  # on the hourglass force of pass 2
        f_cons[b, 1] -= g1
        f_cons[b, 2] -= g2
        # m = -d x dPi/dd
        tau[b, 0] = -(d[b, 1] * h2 - d[b, 2] * h1)
        tau[b, 1] = -(d[b, 2] * h0 - d[b, 0] * h2)
        tau[b, 2] = -(d[b, 0] * h1 - d[b, 1] * h0)


def _gather_loop(d, ptr, idx, rev, G, gsum, P, Q, S, f_cons, tau):
    """Pass 3: f_b = -dPi/dx_b (Eq. 21), added to the hourglass force that pass 2 left in f_cons,
    and the director moment m_b = -d_b x dPi/dd_b (Eq. 23)."""
    n = d.shape[0]
    for j in prange((n + BLOCK - 1) // BLOCK):
        _gather_range(j * BLOCK, min(n, (j + 1) * BLOCK), d, ptr, idx, rev, G, gsum, P, Q, S,
                      f_cons, tau)


_gather_forces = _twins(_gather_loop)
gather_forces = _by_threads(_gather_forces, "gather_forces", _gather_loop.__doc__)


# --------------------------------------------------------------------------------------------
# rotations (Eqs. 24-25)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _rodrigues_entries(t0, t1, t2):
    """Entries R00, R01, R02, R10, ..., R22 of the rotation of vector t (Eq. 25, Rodrigues).

    sin(th)/th and (1 - cos th)/th^2 come from their Taylor series in th^2 below th = 0.1,
    where the first omitted terms (th^10 / 11! and th^10 / 12!, below 2.5e-18 relative) are
    under the rounding of a double: the rotation increment of a time step is far below that,
    and the series costs a few multiply-adds where sqrt, sin and cos cost about a hundred
    cycles per particle and step."""
    th2 = t0 * t0 + t1 * t1 + t2 * t2
    if th2 < SERIES_THETA2_MAX:
        s = 1.0 + th2 * (-1.0 / 6.0 + th2 * (1.0 / 120.0 + th2 * (-1.0 / 5040.0
                                                               + th2 * (1.0 / 362880.0))))
        c = 0.5 + th2 * (-1.0 / 24.0 + th2 * (1.0 / 720.0 + th2 * (-1.0 / 40320.0
                                                               + th2 * (1.0 / 3628800.0))))
    else:
        th = math.sqrt(th2)
        s = math.sin(th) / th
        hs = math.sin(0.5 * th)
        c = 2.0 * hs * hs / th2  # (1 - cos th) / th^2 without the cancellation of 1 - cos
    return (1.0 - c * (t1 * t1 + t2 * t2), -s * t2 + c * t0 * t1, s * t1 + c * t0 * t2,
            s * t2 + c * t0 * t1, 1.0 - c * (t0 * t0 + t2 * t2), -s * t0 + c * t1 * t2,
            -s * t1 + c * t0 * t2, s * t0 + c * t1 * t2, 1.0 - c * (t0 * t0 + t1 * t1))


@njit(cache=True)
def asin_ratio(s2):
    """asin(s) / s of s = sqrt(s2), s clipped to 1: its Taylor series in s^2 below s = 0.01
    (the first omitted term, 63 s^10 / 2816, is below 1e-21 relative), else asin itself."""
    if s2 < ASIN_SERIES_S2_MAX:
        return 1.0 + s2 * (1.0 / 6.0 + s2 * (3.0 / 40.0 + s2 * (5.0 / 112.0
                                                             + s2 * (35.0 / 1152.0))))
    sn = math.sqrt(s2)
    return math.asin(min(1.0, sn)) / sn


@njit(cache=True)
def rodrigues(t0, t1, t2):
    """Rotation matrix of the rotation vector t (Eq. 25, Rodrigues' formula)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rodrigues_entries(t0, t1, t2)
    R = np.empty((3, 3))
    R[0, 0] = r00
    R[0, 1] = r01
    R[0, 2] = r02
    R[1, 0] = r10
    R[1, 1] = r11
    R[1, 2] = r12
    R[2, 0] = r20
    R[2, 1] = r21
    R[2, 2] = r22
    return R


@njit(cache=True)
def _matmul3(a00, a01, a02, a10, a11, a12, a20, a21, a22,
             b00, b01, b02, b10, b11, b12, b20, b21, b22):
    """Entries of the 3x3 product A B, row by row."""
    return (a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
            a00 * b02 + a01 * b12 + a02 * b22,
            a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
            a10 * b02 + a11 * b12 + a12 * b22,
            a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
            a20 * b02 + a21 * b12 + a22 * b22)


@njit(cache=True)
def _rotated(t0, t1, t2, b00, b01, b02, b10, b11, b12, b20, b21, b22):
    """Entries of exp(t) B, row by row."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rodrigues_entries(t0, t1, t2)
    return _matmul3(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                    b00, b01, b02, b10, b11, b12, b20, b21, b22)


@njit(cache=True)
def rotation_vector(R):
    """Inverse of Rodrigues' formula: the rotation vector of a rotation matrix
    (:func:`rotation_vector_of_entries`)."""
    return rotation_vector_of_entries(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                      R[2, 0], R[2, 1], R[2, 2])


@njit(cache=True)
def rotation_vector_of_entries(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """Inverse of Rodrigues' formula: the rotation vector of the rotation matrix of entries
    r00, r01, ..., r22 (row by row).

    The angle is atan2(sin, cos) with sin th = |skew part| / 2 and cos th = (tr R - 1) / 2,
    accurate at every angle (acos of the trace alone loses half the digits near 0 and pi, and
    th / sin th then amplifies that near pi). Within 1e-6 of pi the axis comes from the
    symmetric part, its sign from the skew part."""
    c = 0.5 * (r00 + r11 + r22 - 1.0)
    w0 = r21 - r12  # 2 sin(th) times the axis
    w1 = r02 - r20
    w2 = r10 - r01
    sn = 0.5 * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    th = math.atan2(sn, c)
    if th < 1e-6:
        f = 0.5 + th * th / 12.0  # th / (2 sin th)
        return f * w0, f * w1, f * w2
    if th > math.pi - 1e-6:  # near pi: the axis a from column k of the symmetric part minus
        # cos th, (1 - cos th) a a_k, with k the largest diagonal entry (the first of equal
        # ones: the largest |a_k|); scalars only (an argmax over an array costs a second of a
        # cold start's compilation)
        k = 0 if r00 >= r11 and r00 >= r22 else (1 if r11 >= r22 else 2)
        a0 = r00 - c if k == 0 else 0.5 * (r01 + r10 if k == 1 else r02 + r20)
        a1 = r11 - c if k == 1 else 0.5 * (r01 + r10 if k == 0 else r12 + r21)
        a2 = r22 - c if k == 2 else 0.5 * (r02 + r20 if k == 0 else r12 + r21)
        f = th / math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if a0 * w0 + a1 * w1 + a2 * w2 < 0.0:  # the sign that the skew part still shows
            f = -f
        return f * a0, f * a1, f * a2
    f = th / (2.0 * sn)
    return f * w0, f * w1, f * w2


@njit(cache=True)
def amplitude(kind, ptr, tt, vv, i, t):
    """Value at time t of amplitude i: piecewise linear (kind 0) or smooth step (kind 1)."""
    j0 = ptr[i]
    j1 = ptr[i + 1]
    if t <= tt[j0]:
        return vv[j0]
    if t >= tt[j1 - 1]:
        return vv[j1 - 1]
    j = j0
    while tt[j + 1] < t:
        j += 1
    s = (t - tt[j]) / (tt[j + 1] - tt[j])
    if kind[i] == 1:
        s = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)  # smooth step (C2, Abaqus SMOOTH STEP)
    return vv[j] + (vv[j + 1] - vv[j]) * s


@njit(cache=True)
def band_count(nchunks):
    """Bands of the fused force pass for a list of nchunks chunks: one below 2 BAND_MIN_CHUNKS
    chunks, else the largest power of two (at least 2, at most MAX_BANDS) that leaves about
    BAND_CHUNKS chunks or more to each band. A function of the lists only (never of the thread
    count); band r is the chunks r nchunks // nb <= c < (r + 1) nchunks // nb."""
    if nchunks < 2 * BAND_MIN_CHUNKS:
        return 1
    nb = 2
    while 2 * nb * BAND_CHUNKS <= nchunks and 2 * nb <= MAX_BANDS:
        nb *= 2
    return nb


@njit(cache=True)
def _band_bounds(nc, nb, r):
    """(s, e, k_end, g_lo, g_hi) of band r of nb over nc chunks: its chunks s <= c < e; the
    chunks whose pass 2 it runs itself, s <= k < k_end (the last one's, which adds to the next
    band's first chunk, waits for the edge phase when a band follows); and those whose pass 3
    it runs itself, g_lo <= g < g_hi (the two chunks beside each edge with another band read
    what the edge phase adds: they wait for the last phase)."""
    s = r * nc // nb
    e = (r + 1) * nc // nb
    first = r == 0
    last = r == nb - 1
    return s, e, e if last else e - 1, s if first else s + 2, e if last else e - 2


def _internal_forces_py(x, v, d, X, N0, ptr, idx, rev, chunks, G, gsum, K, metric_ref, curv_ref,
                        shear_ref, basis_inv, wk, h, area, thick, E, nu, kshear, rho, c_hg,
                        hg_normal, mu_visc, c_sound, grad_x, grad_d, P, Q, S, res, strain,
                        energy, f_visc, e_hg, f_cons, tau):
    """All three passes: conservative force f_cons = -dPi/dx, viscous force, moments.

    The passes run fused, chunk by chunk of NeighbourList.chunks, so that the data one pass
    leaves is still in the cache when the next one reads it: chunk c gets pass 1, chunk c - 1
    pass 2 and chunk c - 2 pass 3 (a pair reaches at most into the next chunk). The chunks are
    grouped into bands (:func:`band_count`) that run in parallel; what a band needs from its
    neighbours comes after: the pass 2 of each band's last chunk, which adds to the next band's
    first chunk, and then the pass 3 of the chunks next to a band edge. The order of every sum
    depends on the lists only, so the result does not depend on the thread count.

    The three phases are three prange loops of this one function rather than functions of
    their own: numba links every callee's code into each caller's module, where it is
    optimised and compiled to machine code again, so each level of call between the step and
    the pair loops was a copy of them to compile (the paper's column, cold: the solver's
    set-up 8.8-9.6 -> 6.8-7.5 s, three alternated runs each).
    """
    nc = chunks.shape[0] - 1
    nb = band_count(nc)
    for r in prange(nb):
        s, e, k_end, g_lo, g_hi = _band_bounds(nc, nb, r)
        for c in range(s, e + 2):
            if c < e:  # pass 1 on chunk c
                lo, hi = chunks[c], chunks[c + 1]
                _strains_range(lo, hi, x, d, ptr, idx, G, K, metric_ref, curv_ref, shear_ref,
                               area, thick, E, nu, kshear, grad_x, grad_d, P, Q, S, res, strain,
                               energy)
                _hourglass_zero_range(lo, hi, f_cons, f_visc, e_hg)
            k = c - 1  # pass 2 on chunk c - 1: needs grad x of chunks c - 1 and c
            if s <= k < k_end:
                _hourglass_chunk(k, chunks, x, v, d, X, N0, ptr, idx, basis_inv, wk, h, c_hg,
                                 hg_normal, area, thick, E, nu, kshear, rho, mu_visc, c_sound,
                                 grad_x, P, S, f_cons, f_visc, e_hg)
            g = c - 2  # pass 3 on chunk c - 2: needs passes 1-2 complete on chunks c - 3 to c - 1
            if g_lo <= g < g_hi:
                _gather_range(chunks[g], chunks[g + 1], d, ptr, idx, rev, G, gsum, P, Q, S,
                              f_cons, tau)
    if nb > 1:
        for r in prange(nb - 1):  # the last chunk of band r (k_end) adds to the first of r + 1
            _hourglass_chunk(_band_bounds(nc, nb, r)[2], chunks, x, v, d, X, N0, ptr, idx,
                             basis_inv, wk, h, c_hg, hg_normal, area, thick, E, nu, kshear, rho,
                             mu_visc, c_sound, grad_x, P, S, f_cons, f_visc, e_hg)
        for r in prange(nb):
            s, e, _, g_lo, g_hi = _band_bounds(nc, nb, r)
            for g in range(s, e):
                if g < g_lo or g >= g_hi:  # the pass 3 that the band left (_band_bounds)
                    _gather_range(chunks[g], chunks[g + 1], d, ptr, idx, rev, G, gsum, P, Q,
                                  S, f_cons, tau)


_internal_forces = _twins(_internal_forces_py)
internal_forces = _by_threads(_internal_forces, "internal_forces", _internal_forces_py.__doc__)


# --------------------------------------------------------------------------------------------
# time integration
# --------------------------------------------------------------------------------------------
def _integrate_loop(dt, mass, inertia, damping, f_cons, f_visc, tau, d, v, omega, v_new,
                    omega_new):
    """Central differences: v_{n+1/2} = v_{n-1/2} + dt M^-1 f_n (same for the rotations),
    internal and damping forces (the loads are added by the step loop, :func:`_advance_py`,
    load by load)."""
    n = v.shape[0]
    for a in prange(n):
        for k in range(3):
            f = f_cons[a, k] + f_visc[a, k] - damping * mass[a] * v[a, k]
            v_new[a, k] = v[a, k] + dt * f / mass[a]
            omega_new[a, k] = omega[a, k] + dt * (tau[a, k] / inertia[a] - damping * omega[a, k])
        # no drilling degree of freedom: keep omega in the tangent plane of the director
        w = omega_new[a, 0] * d[a, 0] + omega_new[a, 1] * d[a, 1] + omega_new[a, 2] * d[a, 2]
        for k in range(3):
            omega_new[a, k] -= w * d[a, k]


_integrate_parallel, _integrate_serial = _twins(_integrate_loop)
_integrate_pass = _integrate_serial  # the loop the step loop calls; rebound per chain


@njit(cache=True)
def _store_rotation(a, n00, n01, n02, n10, n11, n12, n20, n21, n22, N0, R, d):
    """R_a = the given matrix, and the director d_a = R_a N0_a (Eq. 25)."""
    R[a, 0, 0] = n00
    R[a, 0, 1] = n01
    R[a, 0, 2] = n02
    R[a, 1, 0] = n10
    R[a, 1, 1] = n11
    R[a, 1, 2] = n12
    R[a, 2, 0] = n20
    R[a, 2, 1] = n21
    R[a, 2, 2] = n22
    N0a0, N0a1, N0a2 = N0[a, 0], N0[a, 1], N0[a, 2]
    d[a, 0] = n00 * N0a0 + n01 * N0a1 + n02 * N0a2
    d[a, 1] = n10 * N0a0 + n11 * N0a1 + n12 * N0a2
    d[a, 2] = n20 * N0a0 + n21 * N0a1 + n22 * N0a2


def _update_loop(dt, N0, x, v_new, omega_new, R, d):
    """x_{n+1} = x_n + dt v_{n+1/2};  R_{n+1} = exp(dt omega) R_n;  d = R N0 (Eqs. 24-25).

    The angular velocity is the axis of its own increment, so the transport W(dtheta) of
    Eq. (24) leaves it unchanged: W(theta) theta = theta.
    """
    n = x.shape[0]
    for a in prange(n):
        for k in range(3):
            x[a, k] += dt * v_new[a, k]
        n00, n01, n02, n10, n11, n12, n20, n21, n22 = _rotated(
            dt * omega_new[a, 0], dt * omega_new[a, 1], dt * omega_new[a, 2],
            R[a, 0, 0], R[a, 0, 1], R[a, 0, 2], R[a, 1, 0], R[a, 1, 1], R[a, 1, 2],
            R[a, 2, 0], R[a, 2, 1], R[a, 2, 2])
        _store_rotation(a, n00, n01, n02, n10, n11, n12, n20, n21, n22, N0, R, d)


_update_parallel, _update_serial = _twins(_update_loop)
_update_pass = _update_serial  # the loop the step loop calls; rebound per chain


def _filter_average_loop(alpha, ptr, idx, wk, h, area, N0, R, d, d_filtered, work):
    """Eq. (26), the normal filter's first half: d_filtered = n + alpha (sum_b n_b phi_ab /
    sum_b phi_ab - n), renormalised, in co-rotated form: n_b is replaced by R_b N_a, the
    neighbour's rotation applied to the particle's own reference normal. On a flat reference
    (the paper's cases) this is Eq. (26) exactly; on a curved one it leaves the reference state
    and rigid rotations untouched, which the raw average of normals does not (it would turn
    the directors of a curved shell at rest towards their neighbours', feeding energy into
    it). Its second half, :func:`_filter_rotate_loop`, turns the directors onto d_filtered."""
    n = d.shape[0]
    for a in prange(n):
        work[a] = 0.0
        ws = cubic_spline(0.0, h[a]) * area[a]  # phi_aa = W(0, h_a) A_a: a is a neighbour too
        s0 = ws * d[a, 0]
        s1 = ws * d[a, 1]
        s2 = ws * d[a, 2]
        N0a0, N0a1, N0a2 = N0[a, 0], N0[a, 1], N0[a, 2]
        for p in range(_U(ptr[a]), _U(ptr[a + 1])):
            b = _U(idx[p])
            w = wk[p] * area[b]
            # neighbour b's rotation applied to a's own reference normal: R_b N_a (= n_b on a
            # flat reference; on a curved one the raw n_b would pull n_a off N_a at rest)
            s0 += w * (R[b, 0, 0] * N0a0 + R[b, 0, 1] * N0a1 + R[b, 0, 2] * N0a2)
            s1 += w * (R[b, 1, 0] * N0a0 + R[b, 1, 1] * N0a1 + R[b, 1, 2] * N0a2)
            s2 += w * (R[b, 2, 0] * N0a0 + R[b, 2, 1] * N0a1 + R[b, 2, 2] * N0a2)
            ws += w
        m0 = s0 / ws
        m1 = s1 / ws
        m2 = s2 / ws
        n0 = d[a, 0] + alpha * (m0 - d[a, 0])
        n1 = d[a, 1] + alpha * (m1 - d[a, 1])
        n2 = d[a, 2] + alpha * (m2 - d[a, 2])
        nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        d_filtered[a, 0] = n0 / nn
        d_filtered[a, 1] = n1 / nn
        d_filtered[a, 2] = n2 / nn


def _filter_rotate_loop(rot_free, N0, R, d, d_filtered, tau, work):
    """The normal filter's second half: the rotation of each free director onto its filtered
    normal (:func:`_filter_average_loop`); the work it does against the internal moments
    (energy it removes) is returned per particle in ``work``."""
    n = d.shape[0]
    for a in prange(n):
        if not rot_free[a]:
            continue
        # rotation taking d to the filtered normal: axis d x d', angle asin |d x d'|
        c0 = d[a, 1] * d_filtered[a, 2] - d[a, 2] * d_filtered[a, 1]
        c1 = d[a, 2] * d_filtered[a, 0] - d[a, 0] * d_filtered[a, 2]
        c2 = d[a, 0] * d_filtered[a, 1] - d[a, 1] * d_filtered[a, 0]
        sn2 = c0 * c0 + c1 * c1 + c2 * c2
        if sn2 < 1e-30:
            continue
        f = asin_ratio(sn2)  # angle / sin(angle): the rotation vector turning d onto d_f
        t0, t1, t2 = f * c0, f * c1, f * c2
        work[a] = tau[a, 0] * t0 + tau[a, 1] * t1 + tau[a, 2] * t2
        n00, n01, n02, n10, n11, n12, n20, n21, n22 = _rotated(
            t0, t1, t2, R[a, 0, 0], R[a, 0, 1], R[a, 0, 2], R[a, 1, 0], R[a, 1, 1], R[a, 1, 2],
            R[a, 2, 0], R[a, 2, 1], R[a, 2, 2])
        _store_rotation(a, n00, n01, n02, n10, n11, n12, n20, n21, n22, N0, R, d)


_filter_average_parallel, _filter_average_serial = _twins(_filter_average_loop)
_filter_rotate_parallel, _filter_rotate_serial = _twins(_filter_rotate_loop)
_filter_average_pass = _filter_average_serial  # rebound per chain by _variants
_filter_rotate_pass = _filter_rotate_serial


@njit(cache=True)
def _constrain(t_next, dt, X, x, R, d, mass, inertia, trans_mode, pt_p, pt_c, pt_val, pt_amp,
               rot_mode, rot_p, rot_axes, rot_naxes, rot_material, pr_p, pr_vec, pr_amp, amp_kind,
               amp_ptr, amp_t, amp_v, v_new, omega_new, reac_f, reac_m, reac_row, basis):
    """_apply_constraints with a caller-provided scratch array basis (4, 3)."""
    n = x.shape[0]
    for a in range(n):
        ra = reac_row[a]  # the particle's row of reac_f, reac_m (-1: unconstrained)
        for k in range(3):
            if trans_mode[a, k] == 1:  # fixed
                reac_f[ra, k] = -mass[a] * v_new[a, k] / dt
                v_new[a, k] = 0.0
        if rot_mode[a] == 2:  # all rotations fixed
            for k in range(3):
                reac_m[ra, k] = -inertia[a] * omega_new[a, k] / dt
                omega_new[a, k] = 0.0
    for r in range(len(rot_p)):  # rotation about one or two axes fixed (rot_mode 1)
        a = rot_p[r]  # Gram-Schmidt on {d, e1, e2}
        nb = 0
        for j in range(-1, rot_naxes[r]):
            if j < 0:
                e0, e1, e2 = d[a, 0], d[a, 1], d[a, 2]
            elif rot_material[r, j]:  # e = R_a axis
                u0, u1, u2 = rot_axes[r, j, 0], rot_axes[r, j, 1], rot_axes[r, j, 2]
                e0 = R[a, 0, 0] * u0 + R[a, 0, 1] * u1 + R[a, 0, 2] * u2
                e1 = R[a, 1, 0] * u0 + R[a, 1, 1] * u1 + R[a, 1, 2] * u2
                e2 = R[a, 2, 0] * u0 + R[a, 2, 1] * u1 + R[a, 2, 2] * u2
            else:
                e0, e1, e2 = rot_axes[r, j, 0], rot_axes[r, j, 1], rot_axes[r, j, 2]
            for i in range(nb):
                c = e0 * basis[i, 0] + e1 * basis[i, 1] + e2 * basis[i, 2]
                e0 -= c * basis[i, 0]
                e1 -= c * basis[i, 1]
                e2 -= c * basis[i, 2]
            ne = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            if ne > 1e-10:
                basis[nb, 0] = e0 / ne
                basis[nb, 1] = e1 / ne
                basis[nb, 2] = e2 / ne
                nb += 1
        ra = reac_row[a]
        for k in range(3):
            reac_m[ra, k] = 0.0
        for i in range(1, nb):
            w = (omega_new[a, 0] * basis[i, 0] + omega_new[a, 1] * basis[i, 1]
                 + omega_new[a, 2] * basis[i, 2])
            for k in range(3):
                reac_m[ra, k] -= inertia[a] * w * basis[i, k] / dt
                omega_new[a, k] -= w * basis[i, k]
    for j in range(len(pt_p)):  # prescribed displacements
        a = pt_p[j]
        k = pt_c[j]
        target = X[a, k] + pt_val[j] * amplitude(amp_kind, amp_ptr, amp_t, amp_v, pt_amp[j], t_next)
        vc = (target - x[a, k]) / dt
        reac_f[reac_row[a], k] = mass[a] * (vc - v_new[a, k]) / dt
        v_new[a, k] = vc
    for j in range(len(pr_p)):  # prescribed rotations (total rotation vector, global axes)
        a = pr_p[j]
        s = amplitude(amp_kind, amp_ptr, amp_t, amp_v, pr_amp[j], t_next)
        ph0, ph1, ph2 = rotation_vector_of_entries(*_rotated(  # of Rt R_a^T
            s * pr_vec[j, 0], s * pr_vec[j, 1], s * pr_vec[j, 2], R[a, 0, 0], R[a, 1, 0],
            R[a, 2, 0], R[a, 0, 1], R[a, 1, 1], R[a, 2, 1], R[a, 0, 2], R[a, 1, 2], R[a, 2, 2]))
        for k, ph in enumerate((ph0, ph1, ph2)):
            reac_m[reac_row[a], k] = inertia[a] * (ph / dt - omega_new[a, k]) / dt
            omega_new[a, k] = ph / dt


@njit(cache=True)
def _apply_constraints(t_next, dt, X, x, R, d, mass, inertia, trans_mode, pt_p, pt_c, pt_val,
                       pt_amp, rot_mode, rot_p, rot_axes, rot_naxes, rot_material, pr_p, pr_vec,
                       pr_amp, amp_kind, amp_ptr, amp_t, amp_v, v_new, omega_new, reac_f, reac_m,
                       reac_row):
    """Supports and prescribed motions on v_{n+1/2}; reactions = M (v_constrained - v_free)/dt,
    in row reac_row[a] of reac_f and reac_m for a constrained particle a."""
    _constrain(t_next, dt, X, x, R, d, mass, inertia, trans_mode, pt_p, pt_c, pt_val, pt_amp,
               rot_mode, rot_p, rot_axes, rot_naxes, rot_material, pr_p, pr_vec, pr_amp, amp_kind,
               amp_ptr, amp_t, amp_v, v_new, omega_new, reac_f, reac_m, reac_row,
               np.empty((4, 3)))


def _energy_loop(damping, mass, inertia, reac_f, reac_m, reac_row, f_visc, v, v_new, omega,
                 omega_new):
    """Energy rates of a step with v_n = (v_{n-1/2} + v_{n+1/2})/2 (exact for the kinetic
    energy): (support work, viscous dissipation, damping dissipation) per unit time and the
    kinetic energy of v_{n+1/2}; then v, omega <- v_{n+1/2}, omega_{n+1/2} (the same pass).
    The reactions of particle a are row reac_row[a] of reac_f, reac_m (-1: none, no work)."""
    n = v.shape[0]
    w_ext = 0.0
    d_visc = 0.0
    d_damp = 0.0
    ke = 0.0
    for a in prange(n):
        ma = mass[a]
        ia = inertia[a]
        r = reac_row[a]
        for k in range(3):
            vm = 0.5 * (v[a, k] + v_new[a, k])
            om = 0.5 * (omega[a, k] + omega_new[a, k])
            if r >= 0:
                w_ext += reac_f[r, k] * vm + reac_m[r, k] * om
            d_visc -= f_visc[a, k] * vm
            d_damp += damping * (ma * v[a, k] * vm + ia * omega[a, k] * om)
            ke += 0.5 * (ma * v_new[a, k] ** 2 + ia * omega_new[a, k] ** 2)
            v[a, k] = v_new[a, k]
            omega[a, k] = omega_new[a, k]
    return w_ext, d_visc, d_damp, ke


_energy_parallel, _energy_serial = _twins(_energy_loop)
_energy_pass = _energy_serial  # the loop advance calls; rebound per chain by _variants


def _advance_py(forces, nsteps, dt, t, X, N0, ptr, idx, rev, chunks, G, gsum, K, metric_ref,
                curv_ref, shear_ref,
                basis_inv, wk, h, area, thick, mass, inertia, E, nu, kshear, rho, c_hg,
                hg_normal, mu_visc, c_sound, alpha_filter, damping, kinetic_damping,
                x, v, R, d, omega,
                trans_mode, pt_p, pt_c, pt_val, pt_amp, rot_mode, rot_p, rot_axes, rot_naxes,
                rot_material, pr_p, pr_vec, pr_amp, ld_p, ld_vec, ld_amp, amp_kind, amp_ptr, amp_t,
                amp_v,
                grad_x, grad_d, P, Q, S, res, strain, energy, f_visc, e_hg, f_cons, tau,
                v_new, omega_new, work, reac_f, reac_m, reac_row, acc):
    """Advance the state by nsteps explicit central-difference steps; returns the new time.
    ``forces`` is the internal-force pass (:func:`internal_forces`'s variant of the same
    thread count) as a first-class function (:func:`advance_entry`).

    On entry the force arrays hold the forces of the current state; on exit, those of the
    new state. acc accumulates [external work (loads and supports), viscous dissipation,
    damping dissipation, normal-filter dissipation, kinetic-damping removal, kinetic energy].
    """
    n = x.shape[0]
    rot_free = np.empty(n, np.bool_)  # a loop: an array expression compiles numba's broadcast
    for a in range(n):                 # error formatting (seconds of a cold start)
        rot_free[a] = rot_mode[a] == 0
    basis = np.empty((4, 3))  # scratch of the constraint step
    load_scale = np.empty(len(ld_p))  # amplitude of each load at t (no (n, 3) load array)
    for _ in range(nsteps):
        _integrate_pass(dt, mass, inertia, damping, f_cons, f_visc, tau, d, v, omega, v_new,
                        omega_new)
        for j in range(len(ld_p)):  # the loads f_ext(t), on the loaded particles only
            a = ld_p[j]
            load_scale[j] = amplitude(amp_kind, amp_ptr, amp_t, amp_v, ld_amp[j], t)
            for k in range(3):
                v_new[a, k] += dt * (load_scale[j] * ld_vec[j, k]) / mass[a]
        _constrain(t + dt, dt, X, x, R, d, mass, inertia, trans_mode, pt_p, pt_c, pt_val, pt_amp,
                   rot_mode, rot_p, rot_axes, rot_naxes, rot_material, pr_p, pr_vec, pr_amp,
                   amp_kind, amp_ptr, amp_t, amp_v, v_new, omega_new, reac_f, reac_m, reac_row,
                   basis)
        w_loads = 0.0
        for j in range(len(ld_p)):  # work of the loads (before v is overwritten)
            a = ld_p[j]
            for k in range(3):
                w_loads += load_scale[j] * ld_vec[j, k] * 0.5 * (v[a, k] + v_new[a, k])
        w_ext, d_visc, d_damp, ke = _energy_pass(damping, mass, inertia, reac_f, reac_m,
                                                 reac_row, f_visc, v, v_new, omega, omega_new)
        acc[0] += dt * (w_ext + w_loads)
        acc[1] += dt * d_visc
        acc[2] += dt * d_damp
        if kinetic_damping and ke < acc[5]:
            # dynamic relaxation with kinetic damping: past a peak, restart from rest
            removed = 0.0
            for a in range(n):
                for k in range(3):
                    if trans_mode[a, k] == 0:
                        removed += 0.5 * mass[a] * v[a, k] ** 2
                        v[a, k] = 0.0
                if rot_free[a]:
                    for k in range(3):
                        removed += 0.5 * inertia[a] * omega[a, k] ** 2
                        omega[a, k] = 0.0
            acc[4] += removed
            ke -= removed
        acc[5] = ke
        _update_pass(dt, N0, x, v, omega, R, d)
        if alpha_filter > 0.0:
            # filtered directors go to v_new, free once copied to v (no array of their own)
            _filter_average_pass(alpha_filter, ptr, idx, wk, h, area, N0, R, d, v_new, work)
            _filter_rotate_pass(rot_free, N0, R, d, v_new, tau, work)
            dissipated = 0.0  # a loop: the sum np.sum forms in numba, without compiling it
            for a in range(n):
                dissipated += work[a]
            acc[3] += dissipated
        t += dt
        forces(x, v, d, X, N0, ptr, idx, rev, chunks, G, gsum, K, metric_ref, curv_ref,
               shear_ref, basis_inv, wk, h, area, thick, E, nu, kshear, rho, c_hg, hg_normal,
               mu_visc, c_sound, grad_x, grad_d, P, Q, S, res, strain, energy, f_visc, e_hg,
               f_cons, tau)
    return t


# the step loop calls the per-particle loops themselves, not functions that call them: each
# level of call is one more copy of the callee's code to optimise and compile (numba links
# callees into each caller's module; _internal_forces_py)
_advance = _variants(_advance_py, _integrate_pass=(_integrate_parallel, _integrate_serial),
                     _update_pass=(_update_parallel, _update_serial),
                     _filter_average_pass=(_filter_average_parallel, _filter_average_serial),
                     _filter_rotate_pass=(_filter_rotate_parallel, _filter_rotate_serial),
                     _energy_pass=(_energy_parallel, _energy_serial))
_FORCE_PARAMETERS = tuple(inspect.signature(_internal_forces_py).parameters)
_STEP_PARAMETERS = tuple(inspect.signature(_advance_py).parameters)[1:]  # all but forces
_step_loops = {}  # (variant, argument types) -> (step loop, force pass argument types)


def advance_entry(args, threads=None, load_forces=True):
    """(loop, forces): the compiled step loop for ``args``, the arguments of :func:`_advance_py`
    after its force pass, on ``threads`` (default: numba's current count), compiled or loaded
    from the cache if needed but not run, and the internal-force pass to call it with:
    ``loop(forces, *args)`` advances the state (ExplicitSolver.step keeps the pair).

    The loop receives the force pass of the same variant as a first-class function (its
    address), of the signature that the argument types give it: it is compiled without the
    force pass (it does not link it in), so that two processes can compile the two at the
    same time (:mod:`sphshell.jit`), and the force pass is compiled once, by itself. The loop
    has that one signature and cannot compile another: numba's dispatch checks the argument
    types of every call (a mismatch is a TypeError, never a wrong reading of an array). With
    ``load_forces`` the force pass is compiled or loaded first under the key of an ordinary
    call (a tuple of types; passing it as a first-class function would otherwise compile it
    a second time under another key); the precompilation leaves that to its helper."""
    if len(args) != len(_STEP_PARAMETERS):
        raise TypeError(f"the step loop takes {len(_STEP_PARAMETERS)} arguments, "
                        f"got {len(args)}")
    k = 1 if (numba.get_num_threads() if threads is None else threads) == 1 else 0
    arg_types = tuple(numba.typeof(a) for a in args)
    entry = _step_loops.get((k, arg_types))
    if entry is None:
        by_name = dict(zip(_STEP_PARAMETERS, arg_types))
        force_types = tuple(by_name[name] for name in _FORCE_PARAMETERS)
        signature = (numba.types.FunctionType(numba.types.void(*force_types)),) + arg_types
        # the same function as _advance[k], hence the same cache entries
        loop = njit(signature, cache=True, nogil=True)(_advance[k].py_func)
        entry = _step_loops[(k, arg_types)] = (loop, force_types)
    loop, force_types = entry
    if load_forces:
        _internal_forces[k].compile(force_types)
    return loop, _internal_forces[k]


# --------------------------------------------------------------------------------------------
# products of the linearised model (time-step estimate): no temporaries of the model's size
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _axes_entries(a, d, R, t1):
    """The rotation axes e_1, e_2 of particle a as :func:`sphshell.tangent.rotation_axes`
    forms them, the same operations in the same order (bit for bit with NumPy 2.4: its sums
    over 3 components add from 0 in order, its einsum R t_1 as (0 + 2) + 1, as measured;
    tests/test_tangent.py checks it): d made unit, u = R_a t_1 (t_1 where R has no rows), e_1
    = u minus its component along d, normalised (the global axis least aligned with d where
    that vanishes), e_2 = d x e_1. Formed where the products need them, so that the estimate
    holds no (n, 2, 3) axes (48 B per particle)."""
    d0, d1, d2 = d[a, 0], d[a, 1], d[a, 2]
    nd = math.sqrt(((0.0 + d0 * d0) + d1 * d1) + d2 * d2)
    d0, d1, d2 = d0 / nd, d1 / nd, d2 / nd
    if R.shape[0] > 0:  # in the order of NumPy's einsum "nij,nj->ni" (measured, NumPy 2.4)
        u0 = 0.0 + ((R[a, 0, 0] * t1[a, 0] + R[a, 0, 2] * t1[a, 2]) + R[a, 0, 1] * t1[a, 1])
        u1 = 0.0 + ((R[a, 1, 0] * t1[a, 0] + R[a, 1, 2] * t1[a, 2]) + R[a, 1, 1] * t1[a, 1])
        u2 = 0.0 + ((R[a, 2, 0] * t1[a, 0] + R[a, 2, 2] * t1[a, 2]) + R[a, 2, 1] * t1[a, 1])
    else:
        u0, u1, u2 = t1[a, 0], t1[a, 1], t1[a, 2]
    c = ((0.0 + u0 * d0) + u1 * d1) + u2 * d2
    e0, e1, e2 = u0 - c * d0, u1 - c * d1, u2 - c * d2
    nrm = math.sqrt(((0.0 + e0 * e0) + e1 * e1) + e2 * e2)
    if nrm < 1e-8:  # the global axis least aligned with d (the first of equals, as argmin)
        a0, a1, a2 = abs(d0), abs(d1), abs(d2)
        k = 0
        if a1 < a0:
            k = 1
        if a2 < (a1 if k == 1 else a0):
            k = 2
        u0, u1, u2 = 0.0, 0.0, 0.0  # the row k of the identity
        if k == 0:
            u0 = 1.0
        elif k == 1:
            u1 = 1.0
        else:
            u2 = 1.0
        c = ((0.0 + u0 * d0) + u1 * d1) + u2 * d2
        e0, e1, e2 = u0 - c * d0, u1 - c * d1, u2 - c * d2
        nrm = math.sqrt(((0.0 + e0 * e0) + e1 * e1) + e2 * e2)
    e0, e1, e2 = e0 / nrm, e1 / nrm, e2 / nrm
    return e0, e1, e2, d1 * e2 - d2 * e1, d2 * e0 - d0 * e2, d0 * e1 - d1 * e0


@njit(cache=True, nogil=True)
def perturbed_configuration(x, d, R, t1, z, mass, inertia, step, x_out, d_out):
    """The configuration q + step M^-1/2 z for a generalised vector z (n, 5) in mass-scaled
    coordinates: x_out = x + step w_t z_t, d_out = exp(theta) d with the rotation vector
    theta = step w_r (z_3 e_1 + z_4 e_2) about the axes e of :func:`sphshell.tangent.
    rotation_axes` (model, d, R), formed here from d, the rotations R (n, 3, 3), or none
    (0, 3, 3), and the reference tangents t1 (:func:`_axes_entries`) (Eq. 25, Rodrigues).
    w_t = 1 / sqrt(mass), w_r = 1 / sqrt(inertia): M^-1/2 of the translations and of the
    rotations of each particle, formed here (two model-sized arrays fewer at set-up)."""
    n = x.shape[0]
    for a in range(n):
        st = step * (1.0 / math.sqrt(mass[a]))
        for k in range(3):
            x_out[a, k] = x[a, k] + st * z[a, k]
        sr = step * (1.0 / math.sqrt(inertia[a]))
        e00, e01, e02, e10, e11, e12 = _axes_entries(a, d, R, t1)
        t0 = sr * (z[a, 3] * e00 + z[a, 4] * e10)
        t1_ = sr * (z[a, 3] * e01 + z[a, 4] * e11)
        t2 = sr * (z[a, 3] * e02 + z[a, 4] * e12)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rodrigues_entries(t0, t1_, t2)
        d0, d1, d2 = d[a, 0], d[a, 1], d[a, 2]
        d_out[a, 0] = r00 * d0 + r01 * d1 + r02 * d2
        d_out[a, 1] = r10 * d0 + r11 * d1 + r12 * d2
        d_out[a, 2] = r20 * d0 + r21 * d1 + r22 * d2


@njit(cache=True, nogil=True)
def add_generalized_forces(f_cons, tau, d, R, t1, coef, out):
    """out (n, 5) += coef (f, tau . e_1, tau . e_2): -dPi/dq of an internal-force evaluation
    in the generalised coordinates (translations, rotations about the axes e of
    :func:`sphshell.tangent.rotation_axes` (model, d, R), formed here as in
    :func:`perturbed_configuration`), accumulated in place;
    :func:`sphshell.tangent.generalized_forces_of` returns the same as a new array, from the
    axes array."""
    n = f_cons.shape[0]
    for a in range(n):
        for k in range(3):
            out[a, k] += coef * f_cons[a, k]
        e00, e01, e02, e10, e11, e12 = _axes_entries(a, d, R, t1)
        out[a, 3] += coef * (tau[a, 0] * e00 + tau[a, 1] * e01 + tau[a, 2] * e02)
        out[a, 4] += coef * (tau[a, 0] * e10 + tau[a, 1] * e11 + tau[a, 2] * e12)


# the integration correction's constraint operator (set-up: sphshell.model.
# integration_consistent_weights): what constraint_pass computes
CONSTRAINT_ROWS = 0  # out[r] = 1 for the rows that occur (full numbering)
CONSTRAINT_WEIGHTS = 1  # out[j] = W_j, the metric of column j
CONSTRAINT_ASSEMBLE = 2  # out, indices: the entries of C column by column (CSC data, indices)
CONSTRAINT_DIAGONAL = 3  # out = diag(C W C^T)
CONSTRAINT_PRODUCT = 4  # out = C W C^T v
CONSTRAINT_UPDATE = 5  # G[p, i] += W_j (C^T v)_j: the weight change of each active pair


@njit(cache=True, error_model="numpy")
def constraint_pass(mode, need, ptr, idx, X, frames, areas, h, scale, quadratic, nm, base,
                    compact, v, out, indices, G):
    """The integration correction's constraint matrix C, formed column by column and never
    stored unless assembled (sphshell.model.integration_consistent_weights). One column per
    weight change dG_ab along t_i (i = 1, 2) of each pair of the particles ``need``, in that
    order (column j = 2 q + i for the q-th active pair), with the entries, in this order, of
    its reproduction rows (a, i, m), sum_b dG_ab m_ab = 0 for the tangent coordinates
    xi = [t1 t2]_a (X_b - X_a) and, where a has quadratic weights, their monomials xi_1^2,
    xi_1 xi_2, xi_2^2 over h_a, each over the spacing of a; of its integration rows (b, k),
    A_a t_k(b) . t_i(a) / A_b; and of (a, i), -1 (the tangent components of
    R_b = sum_a A_a G_ab - A_b sum_c G_bc, over A_b). Full row numbers: (a, i, m) is
    (2 a + i) nm + m, (b, k) is base + 2 b + k; ``compact`` maps them to C's rows.
    W = diag(W_ab A_b) is the metric of the smallest change (the same for both columns of a
    pair; W_ab the reference kernel, Eq. 2).

    The modes (CONSTRAINT_*): ROWS, out[r] = 1 for every full row number r that occurs
    (compact unused); WEIGHTS, out[j] = W_j; ASSEMBLE, out[e] and indices[e] the value and
    compact row of C's e-th entry, column by column (CSC data and indices); DIAGONAL,
    out = diag(C W C^T); PRODUCT, out = C W C^T v (the operator of the correction's conjugate
    gradients); UPDATE, G[p, i] += W_j (C^T v)_j, the smallest change dG = W C^T lambda added
    to the weights (out unused). The values of v at a particle's own rows are read once and
    its rows' sums accumulated over its pairs, so that a pair reads and adds to its
    neighbour's two integration rows only (the product on the 50 x 50 plate, 31 640 columns:
    0.17 ms; 0.49 ms with each column's entries listed and looked up). Serial: a column adds
    to rows of both a and its neighbour b. One function for all modes: a cold start compiles
    it once."""
    full = mode == CONSTRAINT_ROWS  # rows in the full numbering (compact not yet formed)
    rows_a = np.empty(12, np.int64)  # a's rows: reproduction (i, m) at 5 i + m, (a, i) at 10 + i
    va = np.zeros(12)  # v at a's rows (PRODUCT, UPDATE)
    acc = np.empty(12)  # the sums of a's rows (DIAGONAL, PRODUCT)
    mono = np.zeros(5)  # the reproduction entries of the pair (the same in both columns)
    if mode == CONSTRAINT_DIAGONAL or mode == CONSTRAINT_PRODUCT:
        out[:] = 0.0
    q = 0  # active pair
    e0 = 0  # first entry of the pair's columns (ASSEMBLE)
    reads = mode == CONSTRAINT_PRODUCT or mode == CONSTRAINT_UPDATE
    for a in need:
        ha = h[a]
        inv_sa = 1.0 / scale[a]
        Aa = areas[a]
        nr = nm if quadratic[a] else 2  # reproduction rows of a per tangent direction
        for i in range(2):
            for m in range(nr):
                r = (a * 2 + i) * nm + m
                rows_a[5 * i + m] = r if full else compact[r]
            r = base + 2 * a + i
            rows_a[10 + i] = r if full else compact[r]
        if full:
            for i in range(2):
                for m in range(nr):
                    out[rows_a[5 * i + m]] = 1.0
                out[rows_a[10 + i]] = 1.0
        if reads:
            for i in range(2):
                for m in range(nr):
                    va[5 * i + m] = v[rows_a[5 * i + m]]
                va[10 + i] = v[rows_a[10 + i]]
        acc[:] = 0.0
        t00, t01, t02 = frames[a, 0, 0], frames[a, 0, 1], frames[a, 0, 2]
        t10, t11, t12 = frames[a, 1, 0], frames[a, 1, 1], frames[a, 1, 2]
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            rb0 = base + 2 * b
            rb1 = rb0 + 1
            if full:
                out[rb0] = 1.0
                out[rb1] = 1.0
                q += 1
                continue
            rb0 = compact[rb0]
            rb1 = compact[rb1]
            dX0 = X[b, 0] - X[a, 0]
            dX1 = X[b, 1] - X[a, 1]
            dX2 = X[b, 2] - X[a, 2]
            w = cubic_spline(math.sqrt(dX0 * dX0 + dX1 * dX1 + dX2 * dX2),
                             0.5 * (ha + h[b])) * areas[b]  # W_ab A_b (reference, Eq. 2)
            if mode == CONSTRAINT_WEIGHTS:
                out[2 * q] = w
                out[2 * q + 1] = w
                q += 1
                continue
            xi0 = t00 * dX0 + t01 * dX1 + t02 * dX2
            xi1 = t10 * dX0 + t11 * dX1 + t12 * dX2
            mono[0] = xi0 * inv_sa
            mono[1] = xi1 * inv_sa
            if nr > 2:
                mono[2] = xi0 * xi0 / ha * inv_sa
                mono[3] = xi0 * xi1 / ha * inv_sa
                mono[4] = xi1 * xi1 / ha * inv_sa
            # integration entries (b, k) of column i, c_ik = A_a t_k(b) . t_i(a) / A_b
            ratio = Aa / areas[b]
            c00 = ratio * (frames[b, 0, 0] * t00 + frames[b, 0, 1] * t01 + frames[b, 0, 2] * t02)
            c01 = ratio * (frames[b, 1, 0] * t00 + frames[b, 1, 1] * t01 + frames[b, 1, 2] * t02)
            c10 = ratio * (frames[b, 0, 0] * t10 + frames[b, 0, 1] * t11 + frames[b, 0, 2] * t12)
            c11 = ratio * (frames[b, 1, 0] * t10 + frames[b, 1, 1] * t11 + frames[b, 1, 2] * t12)
            if mode == CONSTRAINT_ASSEMBLE:
                for i in range(2):
                    for m in range(nr):
                        out[e0 + m] = mono[m]
                        indices[e0 + m] = rows_a[5 * i + m]
                    out[e0 + nr] = c00 if i == 0 else c10
                    indices[e0 + nr] = rb0
                    out[e0 + nr + 1] = c01 if i == 0 else c11
                    indices[e0 + nr + 1] = rb1
                    out[e0 + nr + 2] = -1.0
                    indices[e0 + nr + 2] = rows_a[10 + i]
                    e0 += nr + 3
            elif mode == CONSTRAINT_DIAGONAL:
                out[rb0] += w * (c00 * c00 + c10 * c10)
                out[rb1] += w * (c01 * c01 + c11 * c11)
                for m in range(nr):
                    acc[m] += w * mono[m] * mono[m]
                    acc[5 + m] += w * mono[m] * mono[m]
                acc[10] += w
                acc[11] += w
            else:
                vb0 = v[rb0]
                vb1 = v[rb1]
                u0 = 0.0  # (C^T v) of the two columns, times W
                u1 = 0.0
                for m in range(nr):
                    u0 += mono[m] * va[m]
                    u1 += mono[m] * va[5 + m]
                u0 = w * (u0 + c00 * vb0 + c01 * vb1 - va[10])
                u1 = w * (u1 + c10 * vb0 + c11 * vb1 - va[11])
                if mode == CONSTRAINT_UPDATE:
                    G[p, 0] += u0
                    G[p, 1] += u1
                else:
                    out[rb0] += c00 * u0 + c10 * u1
                    out[rb1] += c01 * u0 + c11 * u1
                    for m in range(nr):
                        acc[m] += mono[m] * u0
                        acc[5 + m] += mono[m] * u1
                    acc[10] -= u0
                    acc[11] -= u1
            q += 1
        if mode == CONSTRAINT_DIAGONAL or mode == CONSTRAINT_PRODUCT:
            for i in range(2):
                for m in range(nr):
                    out[rows_a[5 * i + m]] += acc[5 * i + m]
                out[rows_a[10 + i]] += acc[10 + i]
