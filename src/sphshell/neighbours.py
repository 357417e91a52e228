"""Neighbour search, once, in the reference configuration (total Lagrangian).

Pairs (a, b) with |X_a - X_b| < 2 h_ab, h_ab = (h_a + h_b)/2, found with scipy's cKDTree. The
criterion is symmetric, so b is a neighbour of a exactly when a is a neighbour of b; the lists
are stored in CSR form (ptr, idx) with, for each pair, the position of the reverse pair. This
lets every force be gathered per particle (no scatter, no race, deterministic in parallel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .kernel import SUPPORT


@dataclass(frozen=True)
class NeighbourList:
    """Symmetric neighbour lists in CSR form (self excluded)."""

    ptr: np.ndarray  # (n+1,) int64
    idx: np.ndarray  # (npairs,) int64 neighbour b of pair p
    rev: np.ndarray  # (npairs,) int64 index of pair (b, a) for pair p = (a, b)
    owner: np.ndarray  # (npairs,) int64 particle a of pair p

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.ptr)


def find_neighbours(positions: np.ndarray, h: np.ndarray) -> NeighbourList:
    """All pairs within the kernel support 2 h_ab, in the reference configuration."""
    positions = np.ascontiguousarray(positions, dtype=float)
    n = len(positions)
    tree = cKDTree(positions)
    pairs = tree.query_pairs(SUPPORT * float(np.max(h)), output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        r = np.linalg.norm(positions[i] - positions[j], axis=1)
        keep = r < SUPPORT * 0.5 * (h[i] + h[j])
        i, j = i[keep], j[keep]
    else:
        i = j = np.zeros(0, dtype=np.int64)
    a = np.concatenate([i, j]).astype(np.int64)
    b = np.concatenate([j, i]).astype(np.int64)
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(a, minlength=n), out=ptr[1:])
    # reverse pair: position of (b, a) in the sorted list
    key = a * n + b
    rkey = b * n + a
    rev = np.searchsorted(key, rkey).astype(np.int64)
    return NeighbourList(ptr, b, rev, a)
