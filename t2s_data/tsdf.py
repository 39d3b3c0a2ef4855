"""Truncated signed distance fields on a regular grid: exact distance, winding-number sign.

Grid convention: R points per axis spanning [lo, hi] (default [-1, 1]) inclusive, so
voxel_size = (hi - lo) / (R - 1) and point (i, j, k) = grid_origin + (i, j, k) * voxel_size,
array index order [x, y, z]. Negative inside, where inside means generalized winding number
>= 1/2 (Jacobson et al. 2013), the accepted reference on open and self-overlapping meshes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GOLDEN_OFFSET = np.array([0.3183098861837907, 0.2718281828459045, 0.1618033988749895])
"""Direction of a tiny shift of each cap apex, so caps are never aligned with grid planes."""


@dataclass(frozen=True)
class TSDF:
    sdf: np.ndarray  # (R, R, R) float32, index order [x, y, z], clamped to +-truncation
    grid_origin: np.ndarray  # (3,) float64
    voxel_size: float
    truncation: float
    boundary_edges: int  # edges of the open boundary (0 for a closed mesh)

    @property
    def resolution(self) -> int:
        return self.sdf.shape[0]


def grid_points(resolution: int, lo: float = -1.0, hi: float = 1.0) -> tuple[np.ndarray, float]:
    """grid_origin (3,) and voxel_size of the grid of ``resolution`` points per axis on [lo, hi]."""
    return np.full(3, float(lo)), (float(hi) - float(lo)) / (resolution - 1)


def boundary_cycle(faces: np.ndarray) -> np.ndarray:
    """Directed boundary edges (k, 2) int64 of a triangle chain, with multiplicity.

    An edge a->b used n times and b->a used m times leaves |n - m| copies of the net direction;
    a closed (possibly non-manifold or self-overlapping) surface has none.
    """
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo = np.minimum(e[:, 0], e[:, 1])
    hi = np.maximum(e[:, 0], e[:, 1])
    sign = np.where(e[:, 0] < e[:, 1], 1, -1)
    n = int(faces.max()) + 1 if len(faces) else 1
    ukeys, inv = np.unique(lo * n + hi, return_inverse=True)
    net = np.bincount(inv.reshape(-1), weights=sign, minlength=len(ukeys)).astype(np.int64)
    nz = net != 0
    keys = np.stack([ukeys[nz] // n, ukeys[nz] % n], axis=1)
    net = net[nz]
    directed = np.where(net[:, None] > 0, keys, keys[:, ::-1])
    return np.repeat(directed, np.abs(net), axis=0)


def close_with_caps(vertices: np.ndarray, faces: np.ndarray):
    """Cone caps over each connected component of the boundary cycle.

    Returns (V_all, F_all, Fc, comp_start, apex, radius, area, n_edges): V_all/F_all = mesh +
    caps (closed); Fc the cap triangles (indices into V_all) grouped by component, with each
    component's apex, bounding radius and area; n_edges the boundary edge count.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = boundary_cycle(faces)
    nv = len(vertices)
    if len(edges) == 0:
        return (vertices, faces, np.zeros((0, 3), np.int64), np.zeros(1, np.int64),
                np.zeros((0, 3)), np.zeros(0), np.zeros(0), 0)
    g = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(nv, nv))
    _, label = connected_components(g, directed=False)
    _, comp = np.unique(label[edges[:, 0]], return_inverse=True)  # component of each edge, 0..K-1
    comp = comp.reshape(-1)
    order = np.argsort(comp, kind="stable")
    edges, comp = edges[order], comp[order]
    K = int(comp.max()) + 1
    # apex: mean of the component's boundary vertices (each vertex once), nudged off-grid
    vc = np.unique(np.stack([np.repeat(comp, 2), edges.reshape(-1)], 1), axis=0)
    cnt = np.bincount(vc[:, 0], minlength=K)
    apex = np.stack([np.bincount(vc[:, 0], weights=vertices[vc[:, 1], d], minlength=K) for d in range(3)], 1)
    scale = float(np.ptp(vertices, axis=0).max())
    apex = apex / cnt[:, None] + 1e-4 * scale * GOLDEN_OFFSET * (1 + 0.01 * np.arange(K))[:, None]
    Fc = np.stack([nv + comp, edges[:, 1], edges[:, 0]], axis=1)
    starts = np.concatenate([[0], np.cumsum(np.bincount(comp, minlength=K))]).astype(np.int64)
    p0, p1 = vertices[edges[:, 0]], vertices[edges[:, 1]]
    tri_area = 0.5 * np.linalg.norm(np.cross(p1 - apex[comp], p0 - apex[comp]), axis=1)
    area = np.bincount(comp, weights=tri_area, minlength=K)
    vdist = np.linalg.norm(vertices[vc[:, 1]] - apex[vc[:, 0]], axis=1)
    radius = np.zeros(K)
    np.maximum.at(radius, vc[:, 0], vdist)
    V_all = np.concatenate([vertices, apex])
    F_all = np.concatenate([faces, Fc])
    return V_all, F_all, Fc, starts, apex, radius, area, len(edges)


def compute_tsdf(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = 64,
    truncation: float = 0.2,
    lo: float = -1.0,
    hi: float = 1.0,
) -> TSDF:
    """T-SDF of a triangle mesh (already in the canonical frame) on the [lo, hi]^3 grid.

    vertices : (n, 3) float, faces : (m, 3) int. Distances are exact (float64, stored float32)
    up to the truncation; the sign is the generalized winding number's (>= 1/2 inside),
    evaluated exactly at every grid point.
    """
    from . import _sdf_kernels as K

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    origin, h = grid_points(resolution, lo, hi)
    tri = np.ascontiguousarray(V[F])
    bvh = K.build_bvh(tri)
    cap = truncation * (1.0 + 1e-6)
    dist = K.grid_distance(tri, *bvh, origin, h, resolution, cap)
    V_all, F_all, Fc, comp_start, apex, radius, area, n_edges = close_with_caps(V, F)
    wint = K.column_winding(V_all, F_all, origin, h, resolution)
    if len(Fc):
        groups = K.build_wall_groups(V_all, Fc, comp_start)
        inside = K.open_winding_sign(V_all, Fc, comp_start, apex, radius, area, *groups, wint, origin, h, resolution)
    else:
        inside = wint >= 1  # integer winding: >= 1/2 means >= 1
    sdf = np.minimum(dist, truncation)
    sdf = np.where(inside, -sdf, sdf).astype(np.float32)
    return TSDF(sdf, origin, h, float(truncation), int(n_edges))


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact generalized winding number at points (n, 3): brute force over all triangles."""
    from . import _sdf_kernels as K

    return K.winding_numbers(
        np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64),
        np.ascontiguousarray(points, np.float64),
    )
