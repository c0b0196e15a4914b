"""A static 3-D k-d tree in numba: built once per keyframe, queried from inside the ICP kernel.

Why not scipy's ``cKDTree`` or ``pykdtree``: both answer one frame's 1500 k = 5 queries in 1.2-3 ms from
Python (tests/perf/perf_es_icp.py measures the three side by side), so one query per Gauss-Newton iteration
alone would cost several ms a frame; a tree whose arrays a numba kernel can walk is queried without leaving
the compiled loop. The tree is balanced (median split on the axis of largest extent, found by
quickselect: O(n log n) to build) with buckets of ``leaf`` points; points are stored permuted, in leaf
order, so a bucket is contiguous in memory. The k nearest neighbours are exact (Euclidean).

Layout (all arrays, so they pass to numba kernels as they are): ``pts [n, 3]`` (permuted copy),
``node_lo, node_hi`` (the node's point range), ``node_dim`` (split axis, -1 for a leaf), ``node_split``
(split value), ``node_left, node_right`` (children).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

__all__ = ["KDTree", "build_kdtree", "knn", "knn_batch"]


class KDTree(NamedTuple):
    """The arrays of a built tree (see the module docstring)."""

    pts: np.ndarray
    node_lo: np.ndarray
    node_hi: np.ndarray
    node_dim: np.ndarray
    node_split: np.ndarray
    node_left: np.ndarray
    node_right: np.ndarray

    @property
    def n(self) -> int:
        """Number of points."""
        return int(self.pts.shape[0])


@numba.njit(cache=True, nogil=True, inline="always")
def _swap(pts: np.ndarray, i: int, j: int) -> None:  # pragma: no cover - compiled
    for d in range(3):
        t = pts[i, d]
        pts[i, d] = pts[j, d]
        pts[j, d] = t


@numba.njit(cache=True, nogil=True)
def _select(pts: np.ndarray, dim: int, lo: int, hi: int, kth: int) -> None:  # pragma: no cover - compiled
    """Reorder the rows ``pts[lo:hi]`` so that row ``kth`` holds its key's order statistic (quickselect)."""
    left = lo
    right = hi - 1
    while right > left:
        mid = (left + right) // 2
        a, b, c = pts[left, dim], pts[mid, dim], pts[right, dim]
        if (a <= b <= c) or (c <= b <= a):  # median of three as the pivot
            pivot = b
        elif (b <= a <= c) or (c <= a <= b):
            pivot = a
        else:
            pivot = c
        i, j = left, right
        while i <= j:
            while pts[i, dim] < pivot:
                i += 1
            while pts[j, dim] > pivot:
                j -= 1
            if i <= j:
                _swap(pts, i, j)
                i += 1
                j -= 1
        if kth <= j:
            right = j
        elif kth >= i:
            left = i
        else:
            return


@numba.njit(cache=True, nogil=True)
def _build(points: np.ndarray, leaf: int):  # pragma: no cover - compiled
    n = points.shape[0]
    pts = points.copy()
    max_nodes = 2 * (2 * n // max(leaf, 1) + 2) + 1  # leaves hold at least leaf / 2 points
    lo_a = np.empty(max_nodes, np.int64)
    hi_a = np.empty(max_nodes, np.int64)
    dim_a = np.full(max_nodes, -1, np.int64)
    split_a = np.zeros(max_nodes)
    left_a = np.full(max_nodes, -1, np.int64)
    right_a = np.full(max_nodes, -1, np.int64)
    n_nodes = 1
    lo_a[0] = 0
    hi_a[0] = n
    stack = np.empty(256, np.int64)
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        lo = lo_a[node]
        hi = hi_a[node]
        if hi - lo <= leaf:
            continue
        mn0 = mn1 = mn2 = np.inf
        mx0 = mx1 = mx2 = -np.inf
        for i in range(lo, hi):
            x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
            mn0 = min(mn0, x)
            mx0 = max(mx0, x)
            mn1 = min(mn1, y)
            mx1 = max(mx1, y)
            mn2 = min(mn2, z)
            mx2 = max(mx2, z)
        e0, e1, e2 = mx0 - mn0, mx1 - mn1, mx2 - mn2
        best_dim = 0 if (e0 >= e1 and e0 >= e2) else (1 if e1 >= e2 else 2)
        if max(e0, max(e1, e2)) <= 0.0:  # all points equal: keep one (large) bucket
            continue
        mid = (lo + hi) // 2
        _select(pts, best_dim, lo, hi, mid)
        dim_a[node] = best_dim
        split_a[node] = pts[mid, best_dim]
        left_a[node] = n_nodes
        lo_a[n_nodes] = lo
        hi_a[n_nodes] = mid
        right_a[node] = n_nodes + 1
        lo_a[n_nodes + 1] = mid
        hi_a[n_nodes + 1] = hi
        stack[sp] = n_nodes
        stack[sp + 1] = n_nodes + 1
        sp += 2
        n_nodes += 2
    return (pts, lo_a[:n_nodes].copy(), hi_a[:n_nodes].copy(), dim_a[:n_nodes].copy(), split_a[:n_nodes].copy(),
            left_a[:n_nodes].copy(), right_a[:n_nodes].copy())


def build_kdtree(points: np.ndarray, leaf: int = 8) -> KDTree:
    """Build a tree over ``points [n, 3]`` (copied; the caller's array is not changed).

    Args:
        points: the map points.
        leaf: the largest bucket size.
    """
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return KDTree(*_build(p, int(leaf)))


@numba.njit(cache=True, nogil=True, inline="always")
def knn(qx: float, qy: float, qz: float, k: int, pts: np.ndarray, node_lo: np.ndarray, node_hi: np.ndarray,
        node_dim: np.ndarray, node_split: np.ndarray, node_left: np.ndarray, node_right: np.ndarray,
        best_d: np.ndarray, best_i: np.ndarray, stack_n: np.ndarray, stack_d: np.ndarray, r2: float) -> int:  # pragma: no cover
    """The ``k`` nearest points to ``q`` closer than ``sqrt(r2)``.

    Fills ``best_d`` (squared distances,
    ascending; inf past the found ones) and ``best_i`` (rows of ``pts``); returns how many were found.

    The bound prunes the search: a query in an empty region (a part of the view the map does not hold yet)
    ends after a few nodes instead of visiting the whole tree.
    """
    found = 0
    for j in range(k):
        best_d[j] = r2
        best_i[j] = -1
    if pts.shape[0] == 0:
        return 0
    stack_n[0] = 0
    stack_d[0] = 0.0
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack_n[sp]
        dn = stack_d[sp]
        if dn >= best_d[k - 1]:
            continue
        dim = node_dim[node]
        if dim < 0:
            for i in range(node_lo[node], node_hi[node]):
                dx = pts[i, 0] - qx
                dy = pts[i, 1] - qy
                dz = pts[i, 2] - qz
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best_d[k - 1]:
                    j = k - 1
                    while j > 0 and best_d[j - 1] > d2:
                        best_d[j] = best_d[j - 1]
                        best_i[j] = best_i[j - 1]
                        j -= 1
                    best_d[j] = d2
                    best_i[j] = i
                    if found < k:
                        found += 1
            continue
        q = qx if dim == 0 else (qy if dim == 1 else qz)
        diff = q - node_split[node]
        if diff < 0.0:
            near, far = node_left[node], node_right[node]
        else:
            near, far = node_right[node], node_left[node]
        stack_n[sp] = far
        stack_d[sp] = max(dn, diff * diff)
        stack_n[sp + 1] = near
        stack_d[sp + 1] = dn
        sp += 2
    for j in range(found, k):
        best_d[j] = np.inf
        best_i[j] = -1
    return found


@numba.njit(cache=True, nogil=True)
def _knn_batch(q: np.ndarray, k: int, r2: float, pts: np.ndarray, node_lo: np.ndarray, node_hi: np.ndarray,
               node_dim: np.ndarray, node_split: np.ndarray, node_left: np.ndarray, node_right: np.ndarray
               ):  # pragma: no cover - compiled
    m = q.shape[0]
    out_d = np.empty((m, k))
    out_i = np.empty((m, k), np.int64)
    bd = np.empty(k)
    bi = np.empty(k, np.int64)
    sn = np.empty(256, np.int64)
    sd = np.empty(256)
    for r in range(m):
        knn(q[r, 0], q[r, 1], q[r, 2], k, pts, node_lo, node_hi, node_dim, node_split, node_left, node_right,
            bd, bi, sn, sd, r2)
        out_d[r] = bd
        out_i[r] = bi
    return out_d, out_i


def knn_batch(tree: KDTree, queries: np.ndarray, k: int = 5, radius: float = np.inf
              ) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest neighbours of each query within ``radius``.

    Returns ``(squared distances [m, k], rows of
    tree.pts [m, k])``; neighbours not found have distance inf and index -1.
    """
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    return _knn_batch(q, int(k), float(radius) ** 2, *tree)
