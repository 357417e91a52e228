"""Neighbour search, once, in the reference configuration (total Lagrangian).

Pairs (a, b) with |X_a - X_b| < 2 h_ab, h_ab = (h_a + h_b)/2. The criterion is symmetric, so b
is a neighbour of a exactly when a is a neighbour of b; the lists are stored in CSR form
(ptr, idx), each list sorted by neighbour index, with, for each pair, the position of the
reverse pair. This lets every force be gathered per particle (no scatter, no race,
deterministic in parallel).

The search bins the particles in cubic cells of edge 2 max(h) (cells sorted by a linear key,
looked up by bisection, so that an empty region of a curved shell's bounding box costs
nothing) and writes the lists directly into their final arrays in two passes (count, fill):
no list of candidate pairs is ever held. Below COMPILED_SEARCH_FROM particles, SciPy's k-d
tree gives the candidate pairs instead and the same test, written the same way, selects them:
the same lists, without compiling the cell search on a first run (about 1.4 s of a cold start
here, on the path of every small case). Neighbour indices and reverse positions are int32
(a model has fewer than 2^31 pairs; ptr stays int64), which halves the largest arrays of the
time loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from .kernel import SUPPORT

INDEX = np.int32  # dtype of idx and rev
# pairs per block of the vectorised set-up code: about a sixteenth of the pairs, between these
# bounds, so that its temporaries (a few hundred bytes per pair of the block) stay small next to
# the model at every size while the Python overhead per block stays negligible
PAIR_BLOCK = 1 << 16
MIN_PAIR_BLOCK = 1 << 11
BLOCK_FRACTION = 16
# particles per chunk of the half-pair passes at least (NeighbourList.chunks); most chunks are
# sized by the lists' bandwidth instead (about two grid rows of a generated surface)
CHUNK_TARGET = 128
# particles from which the time loop runs on all threads (explicit.default_threads): below, one
# thread (2 threads: 1.65x faster at N = 250 on a quiet machine, but up to 10x slower when
# another process holds the second core); the mesh reader keeps a file's node order below it
PARALLEL_FROM = 4000
# particles from which the lists and their reverse positions are found by the compiled cell
# search (no candidate pairs held: the memory of large models); below, by a k-d tree and NumPy
COMPILED_SEARCH_FROM = 2000


@dataclass(frozen=True)
class NeighbourList:
    """Symmetric neighbour lists in CSR form (self excluded)."""

    ptr: np.ndarray  # (n+1,) int64
    idx: np.ndarray  # (npairs,) int32 neighbour b of pair p
    rev: np.ndarray  # (npairs,) int32 index of pair (b, a) for pair p = (a, b)

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.ptr)

    @property
    def owner(self) -> np.ndarray:
        """(npairs,) int64 particle a of pair p (computed on demand, not stored)."""
        return np.repeat(np.arange(len(self.ptr) - 1, dtype=np.int64), self.counts)

    @cached_property
    def chunks(self) -> np.ndarray:
        """(nchunks + 1,) int64 boundaries of consecutive particle ranges such that every pair
        (a, b) with b > a has b in the chunk of a or in the next one.

        A pass that visits each pair once, from its lower particle, and adds to both ends
        (the hourglass pass) can then run the even chunks in parallel and then the odd ones:
        two chunks of one colour never write to the same particle; the time loop's fused force
        pass runs the chunks in bands instead (sphshell.kernels.band_count). The boundaries
        depend on the lists only (at least CHUNK_TARGET particles per chunk, more where the
        lists' bandwidth asks for it), never on the thread count, so such a pass does the same
        arithmetic in the same order on any number of threads. Lists of a poorly ordered model
        (bandwidth near n) give one or two chunks: the passes are then serial.
        """
        out = np.empty((len(self.ptr) - 1) // CHUNK_TARGET + 2, dtype=np.int64)
        m = _two_colour_chunks(self.ptr, self.idx, CHUNK_TARGET, out)
        return out[:m].copy()

    def with_reverse(self) -> "NeighbourList":
        """The same lists with ``rev`` (the reverse-pair positions) computed."""
        if len(self.ptr) - 1 < COMPILED_SEARCH_FROM:
            return NeighbourList(self.ptr, self.idx, _reverse_by_sorting(self.owner, self.idx))
        rev = np.empty(len(self.idx), dtype=INDEX)
        _reverse(self.ptr, self.idx, rev)
        return NeighbourList(self.ptr, self.idx, rev)

    def blocks(self, size: int | None = None):
        """The pairs in consecutive blocks of whole lists, about ``size`` pairs each (default:
        npairs / BLOCK_FRACTION, between MIN_PAIR_BLOCK and PAIR_BLOCK).

        Yields (pairs, a, b): the slice of the block's pairs, their owners a (int64) and their
        neighbours b. Vectorised set-up code run block by block gives the same numbers as on
        all pairs at once (element-wise operations; sums per particle in the same order)
        while its temporaries stay of the block's size.
        """
        ptr = self.ptr
        n = len(ptr) - 1
        if size is None:
            size = min(PAIR_BLOCK, max(MIN_PAIR_BLOCK, int(ptr[-1]) // BLOCK_FRACTION))
        a0 = 0
        while a0 < n:
            a1 = int(np.searchsorted(ptr, ptr[a0] + size, side="right")) - 1
            a1 = min(max(a1, a0 + 1), n)
            p0, p1 = int(ptr[a0]), int(ptr[a1])
            a = np.repeat(np.arange(a0, a1, dtype=np.int64), np.diff(ptr[a0:a1 + 1]))
            yield slice(p0, p1), a, self.idx[p0:p1]
            a0 = a1


@njit(cache=True)
def _cell_keys(X, lo, cell, dims):
    n = X.shape[0]
    key = np.empty(n, np.int64)
    for a in range(n):
        i = int((X[a, 0] - lo[0]) / cell)
        j = int((X[a, 1] - lo[1]) / cell)
        k = int((X[a, 2] - lo[2]) / cell)
        key[a] = (i * dims[1] + j) * dims[2] + k
    return key


@njit(cache=True)
def _first_at_least(keys, lo, hi, c):
    """The first index i of lo <= i < hi with keys[i] >= c (hi if none), keys sorted there:
    np.searchsorted's default, by bisection."""
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < c:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True)
def _lists(X, h, support, key, order, skey, dims, ptr, idx, fill):
    """Count (fill=False, counts into ptr[1:]) or write (fill=True) the neighbour lists."""
    n = X.shape[0]
    n1, n2 = dims[1], dims[2]
    for a in range(n):
        ka = key[a]
        i = ka // (n1 * n2)
        j = (ka // n2) % n1
        k = ka % n2
        cnt = 0
        start = ptr[a] if fill else 0
        for di in range(-1, 2):
            ii = i + di
            if ii < 0 or ii >= dims[0]:
                continue
            for dj in range(-1, 2):
                jj = j + dj
                if jj < 0 or jj >= n1:
                    continue
                for dk in range(-1, 2):
                    kk = k + dk
                    if kk < 0 or kk >= n2:
                        continue
                    c = (ii * n1 + jj) * n2 + kk
                    s = _first_at_least(skey, 0, n, c)
                    while s < n and skey[s] == c:
                        b = order[s]
                        s += 1
                        if b == a:
                            continue
                        d0 = X[b, 0] - X[a, 0]
                        d1 = X[b, 1] - X[a, 1]
                        d2 = X[b, 2] - X[a, 2]
                        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                        if r < support * 0.5 * (h[a] + h[b]):
                            if fill:
                                idx[start + cnt] = b
                            cnt += 1
        if fill:  # sort the list (insertion sort: lists are short)
            for p in range(start + 1, start + cnt):
                v = idx[p]
                q = p - 1
                while q >= start and idx[q] > v:
                    idx[q + 1] = idx[q]
                    q -= 1
                idx[q + 1] = v
        else:
            ptr[a + 1] = cnt


@njit(cache=True)
def _two_colour_chunks(ptr, idx, target, out):
    """Greedy boundaries s_0 = 0 < s_1 < ... < s_m = n of NeighbourList.chunks:
    s_(j+1) = min(n, max(s_j + target, 1 + largest neighbour of the particles before s_j)),
    so that the chunk [s_(j-1), s_j) reaches at most into [s_j, s_(j+1)) (lists sorted: the
    largest neighbour of a is its list's last entry). Returns m + 1, the boundaries in out."""
    n = ptr.shape[0] - 1
    out[0] = 0
    m = 1
    s = 0
    scanned = 0  # particles whose largest neighbour is in reach
    reach = 0  # 1 + largest neighbour of the particles before scanned
    while s < n:
        while scanned < s:
            if ptr[scanned + 1] > ptr[scanned]:
                reach = max(reach, np.int64(idx[ptr[scanned + 1] - 1]) + 1)
            scanned += 1
        s = min(n, max(s + target, reach))
        out[m] = s
        m += 1
    return m


@njit(cache=True)
def _reverse(ptr, idx, rev):
    """rev[p] = position of (b, a) in the sorted list of b, by bisection."""
    n = ptr.shape[0] - 1
    for a in range(n):
        for p in range(ptr[a], ptr[a + 1]):
            b = idx[p]
            rev[p] = _first_at_least(idx, ptr[b], ptr[b + 1], a)


def _reverse_by_sorting(owner, idx):
    """The reverse-pair positions of sorted symmetric lists (pair p = (owner[p], idx[p])), by
    one sort: ordered by (b, a), the reverse pairs (b, a) are the pairs themselves in list
    order, so the k-th of them is the reverse of pair k."""
    by_reverse = np.lexsort((owner, idx))
    rev = np.empty(len(idx), dtype=INDEX)
    rev[by_reverse] = np.arange(len(idx), dtype=INDEX)
    return rev


def _largest_cutoff(h) -> float:
    """A hair above the largest cut-off 2 max(h): no pair lost to rounding, in the k-d tree's
    query or in the cell search's binning (two neighbours never more than one cell apart)."""
    return SUPPORT * float(np.max(h)) * (1.0 + 1e-9)


def _lists_by_kdtree(X, h):
    """(ptr, idx) of the lists: candidates within the largest cut-off from SciPy's k-d tree,
    kept by the cell search's test on the same numbers in the same order (r from the
    coordinate differences, r < SUPPORT 0.5 (h_a + h_b)), so that both give the same lists."""
    from scipy.spatial import cKDTree

    n = len(X)
    pairs = cKDTree(X).query_pairs(_largest_cutoff(h), output_type="ndarray").astype(np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    d0 = X[b, 0] - X[a, 0]
    d1 = X[b, 1] - X[a, 1]
    d2 = X[b, 2] - X[a, 2]
    keep = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < SUPPORT * 0.5 * (h[a] + h[b])
    owner = np.concatenate((a[keep], b[keep]))
    other = np.concatenate((b[keep], a[keep]))
    order = np.lexsort((other, owner))  # by owner, then by neighbour: sorted lists
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(owner, minlength=n), out=ptr[1:])
    return ptr, other[order].astype(INDEX)


def find_neighbours(positions: np.ndarray, h: np.ndarray, reverse: bool = True
                    ) -> NeighbourList:
    """All pairs within the kernel support 2 h_ab, in the reference configuration.

    reverse=False leaves ``rev`` empty (length 0), for a caller that adds it later with
    :meth:`NeighbourList.with_reverse` (the model's set-up: 4 bytes per pair less while the
    gradient weights and their integration correction are formed)."""
    X = np.ascontiguousarray(positions, dtype=np.float64)
    h = np.ascontiguousarray(h, dtype=np.float64)
    n = len(X)
    ptr, idx = _lists_by_kdtree(X, h) if n < COMPILED_SEARCH_FROM else _cell_search(X, h)
    nb = NeighbourList(ptr, idx, np.zeros(0, dtype=INDEX))
    return nb.with_reverse() if reverse else nb


def _cell_search(X, h):
    """(ptr, idx) of the lists by the compiled cell search (module doc)."""
    n = len(X)
    lo = X.min(axis=0)
    cell = _largest_cutoff(h)  # cell edge
    dims = (np.floor((X.max(axis=0) - lo) / cell).astype(np.int64) + 1)
    if float(np.prod(dims.astype(float))) > 2.0 ** 62:
        raise ValueError("neighbour search: bounding box too large for the cell grid")
    key = _cell_keys(X, lo, cell, dims)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    ptr = np.zeros(n + 1, dtype=np.int64)
    dummy = np.zeros(0, dtype=INDEX)
    _lists(X, h, SUPPORT, key, order, skey, dims, ptr, dummy, False)
    np.cumsum(ptr, out=ptr)
    if ptr[-1] >= np.iinfo(INDEX).max:
        raise ValueError(f"neighbour search: {ptr[-1]} pairs exceed the int32 indices")
    idx = np.empty(ptr[-1], dtype=INDEX)
    _lists(X, h, SUPPORT, key, order, skey, dims, ptr, idx, True)
    return ptr, idx
