"""Independent brute-force references for the tests (numpy, no shared code with t2s kernels)."""

from __future__ import annotations

import numpy as np


def _seg_dist2(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("...k,...k", p - a, ab) / np.maximum(np.einsum("...k,...k", ab, ab), 1e-300), 0, 1)
    q = a + t[..., None] * ab
    return np.einsum("...k,...k", p - q, p - q)


def point_triangle_distance(points: np.ndarray, tri: np.ndarray, chunk: int = 256) -> np.ndarray:
    """min over triangles of the exact point-triangle distance, (n,) float64, by brute force.

    Projection onto the plane when the foot lies inside (barycentric test), else the nearest
    of the three edge segments.
    """
    points = np.asarray(points, float)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]  # (m,1,3)
        ap = p - a
        dist_plane = np.einsum("mfk,fk->mf", ap, n) / np.sqrt(nn)
        foot = p - (dist_plane / np.sqrt(nn))[..., None] * n
        # barycentric inside test of the foot
        def side(u, v):
            return np.einsum("mfk,fk->mf", np.cross(v - u, foot - u), n)
        inside = (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0)
        d2 = np.minimum(np.minimum(_seg_dist2(p, a, b), _seg_dist2(p, b, c)), _seg_dist2(p, c, a))
        d2 = np.where(inside, np.minimum(d2, dist_plane**2), d2)
        out[s : s + chunk] = np.sqrt(d2.min(axis=1))
    return out


def grid_coords(resolution: int, lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
    ax = np.linspace(lo, hi, resolution)
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)
