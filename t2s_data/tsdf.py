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


def _net_cycle(edges: np.ndarray, n: int) -> np.ndarray:
    """Directed edges (k, 2) with opposite copies cancelled: |n_ab - n_ba| copies of the net direction,
    ordered by (min, max) vertex (``_sdf_kernels.net_cycle``)."""
    from . import _sdf_kernels as K

    return K.net_cycle(np.ascontiguousarray(edges, dtype=np.int64).reshape(-1, 2), int(n))


def boundary_cycle(faces: np.ndarray) -> np.ndarray:
    """Directed boundary edges (k, 2) int64 of a triangle chain, with multiplicity.

    An edge a->b used n times and b->a used m times leaves |n - m| copies of the net direction;
    a closed (possibly non-manifold or self-overlapping) surface has none.
    """
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1 if len(faces) else 1
    return _net_cycle(e, n)


def _morton(points: np.ndarray) -> np.ndarray:
    """Morton (z-order) codes (n,) int64 of points, 21 bits per axis over their bounding box."""
    lo = points.min(axis=0)
    ext = float(np.ptp(points, axis=0).max()) or 1.0
    q = np.clip(((points - lo) / ext * (2**21 - 1)).astype(np.int64), 0, 2**21 - 1)
    code = np.zeros(len(points), np.int64)
    for bit in range(21):
        for d in range(3):
            code |= ((q[:, d] >> bit) & 1) << (3 * bit + d)
    return code


SNAP = 5e-3
"""largest snap distance (x the mesh extent) of boundary vertices onto a neighbour for the caps"""
ZIP_GROUP = 8
"""zipper triangles per cap component"""


def _snap_map(vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """rep (n,) int64: each boundary vertex mapped to the smallest-index boundary vertex within the
    snap radius (min(SNAP x extent, a quarter of the median boundary edge length)); others to itself."""
    from scipy.spatial import cKDTree

    rep = np.arange(len(vertices))
    bv = np.unique(edges)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    ext = float(np.ptp(vertices, axis=0).max())
    eps = min(SNAP * ext, 0.25 * float(np.median(lengths)))
    if eps <= 0 or len(bv) < 2:
        return rep
    pairs = cKDTree(vertices[bv]).query_pairs(eps, output_type="ndarray")
    if len(pairs):
        a, b = bv[pairs[:, 0]], bv[pairs[:, 1]]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        np.minimum.at(rep, hi, lo)
    return rep


def close_with_caps(vertices: np.ndarray, faces: np.ndarray):
    """Caps that close the mesh: zipper strips over nearly coincident boundaries, then cones.

    Boundary vertices are snapped onto a neighbour within a small radius (``_snap_map``); each
    boundary edge a->b gets the zipper quad (b, a, rep a, rep b), whose triangles join it to its
    snapped copy. Opposite snapped copies cancel (an unwelded seam closes with a strip of area
    about seam length x gap), and a cone to a point near its centroid closes each connected
    component of what remains of the snapped boundary.

    Returns (V_all, F_all, Fc, comp_start, apex, radius, area, is_cone, n_edges, offset): V_all/F_all =
    mesh + caps (closed); Fc the cap triangles (indices into V_all) grouped into components
    (comp_start), with each component's centre (the cone apex), bounding radius and area;
    is_cone marks cone components (rows (apex, b, a) over the snapped boundary edge a->b) against
    groups of ZIP_GROUP zipper triangles; n_edges the boundary edge count of the mesh; offset the
    largest snap displacement |rep v - v|: every point of a zipper triangle lies within it of the mesh.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = boundary_cycle(faces)
    nv = len(vertices)
    if len(edges) == 0:
        return (vertices, faces, np.zeros((0, 3), np.int64), np.zeros(1, np.int64),
                np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, bool), 0, 0.0)
    rep = _snap_map(vertices, edges)
    offset = float(np.linalg.norm(vertices[rep] - vertices, axis=1).max())
    a, b = edges[:, 0], edges[:, 1]
    zip_tri = np.concatenate([np.stack([b, a, rep[a]], 1), np.stack([b, rep[a], rep[b]], 1)])
    zip_tri = zip_tri[(zip_tri[:, 0] != zip_tri[:, 1]) & (zip_tri[:, 1] != zip_tri[:, 2]) & (zip_tri[:, 0] != zip_tri[:, 2])]
    snapped = _net_cycle(np.stack([rep[a], rep[b]], 1), nv)
    Vz = vertices[zip_tri]
    zc = Vz.mean(axis=1) if len(zip_tri) else np.zeros((0, 3))
    zip_tri = zip_tri[np.argsort(_morton(zc), kind="stable")] if len(zip_tri) else zip_tri
    # zipper components: runs of ZIP_GROUP triangles in Morton order
    nz = len(zip_tri)
    zstarts = np.arange(0, nz, ZIP_GROUP)
    Kz = len(zstarts)
    if nz:
        zcomp = np.repeat(np.arange(Kz), np.diff(np.append(zstarts, nz)))
        T = vertices[zip_tri]
        zlo = np.minimum.reduceat(T.min(axis=1), zstarts, axis=0)
        zhi = np.maximum.reduceat(T.max(axis=1), zstarts, axis=0)
        zcen = 0.5 * (zlo + zhi)
        zrad = np.zeros(Kz)
        np.maximum.at(zrad, np.repeat(zcomp, 3), np.linalg.norm(T.reshape(-1, 3) - np.repeat(zcen[zcomp], 3, axis=0), axis=1))
        zarea = np.bincount(zcomp, weights=0.5 * np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1),
                            minlength=Kz)
    else:
        zcen, zrad, zarea = np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    # cones over the components of the snapped boundary
    if len(snapped):
        g = coo_matrix((np.ones(len(snapped)), (snapped[:, 0], snapped[:, 1])), shape=(nv, nv))
        _, label = connected_components(g, directed=False)
        _, comp = np.unique(label[snapped[:, 0]], return_inverse=True)  # component of each edge, 0..K-1
        comp = comp.reshape(-1)
        # within a component, edges in Morton order of their midpoints: the wall groups of the sign
        # kernel (runs of consecutive edges) are then compact pieces of the boundary
        mid = 0.5 * (vertices[snapped[:, 0]] + vertices[snapped[:, 1]])
        order = np.lexsort((_morton(mid), comp))
        sedges, comp = snapped[order], comp[order]
        K = int(comp.max()) + 1
        # apex: mean of the component's boundary vertices (each vertex once), nudged off-grid
        vc = np.unique(np.stack([np.repeat(comp, 2), sedges.reshape(-1)], 1), axis=0)
        cnt = np.bincount(vc[:, 0], minlength=K)
        apex = np.stack([np.bincount(vc[:, 0], weights=vertices[vc[:, 1], d], minlength=K) for d in range(3)], 1)
        scale = float(np.ptp(vertices, axis=0).max())
        apex = apex / cnt[:, None] + 1e-4 * scale * GOLDEN_OFFSET * (1 + 0.01 * np.arange(K))[:, None]
        Fcone = np.stack([nv + comp, sedges[:, 1], sedges[:, 0]], axis=1)
        cstarts = np.concatenate([[0], np.cumsum(np.bincount(comp, minlength=K))]).astype(np.int64)
        p0, p1 = vertices[sedges[:, 0]], vertices[sedges[:, 1]]
        tri_area = 0.5 * np.linalg.norm(np.cross(p1 - apex[comp], p0 - apex[comp]), axis=1)
        carea = np.bincount(comp, weights=tri_area, minlength=K)
        vdist = np.linalg.norm(vertices[vc[:, 1]] - apex[vc[:, 0]], axis=1)
        crad = np.zeros(K)
        np.maximum.at(crad, vc[:, 0], vdist)
    else:
        K = 0
        apex = np.zeros((0, 3))
        Fcone = np.zeros((0, 3), np.int64)
        cstarts = np.zeros(1, np.int64)
        carea, crad = np.zeros(0), np.zeros(0)
    Fc = np.concatenate([Fcone, zip_tri]).astype(np.int64)
    comp_start = np.concatenate([cstarts, cstarts[-1] + np.append(zstarts, nz)[1:]]).astype(np.int64) if nz else cstarts
    centre = np.concatenate([apex, zcen])
    radius = np.concatenate([crad, zrad])
    area = np.concatenate([carea, zarea])
    is_cone = np.concatenate([np.ones(K, bool), np.zeros(Kz, bool)])
    V_all = np.concatenate([vertices, apex])
    F_all = np.concatenate([faces, Fc])
    return V_all, F_all, Fc, comp_start, centre, radius, area, is_cone, len(edges), offset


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
    V_all, F_all, Fc, comp_start, apex, radius, area, is_cone, n_edges, offset = close_with_caps(V, F)
    wint = K.column_winding(V_all, F_all, origin, h, resolution)
    if len(Fc):
        groups = K.build_wall_groups(V_all, Fc, comp_start, is_cone)
        inside = K.open_winding_sign(V_all, Fc, comp_start, apex, radius, area, is_cone, *groups, wint, origin, h,
                                     resolution, dist, offset)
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
