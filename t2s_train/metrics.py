"""Shape metrics on arrays: occupancy IoU of T-SDFs and Chamfer distance in ActiveVT units."""

from __future__ import annotations

import numpy as np

CHAMFER_SCALE = 9000.0
"""ActiveVT / VTRecon report 9000 × (mean squared NN distance both ways), in simulator metres."""


def occupancy_iou(pred_sdf: np.ndarray, gt_sdf: np.ndarray) -> float:
    """IoU of the (sdf ≤ 0) voxels of two grids of equal shape; 1.0 when both are empty."""
    a, b = np.asarray(pred_sdf) <= 0, np.asarray(gt_sdf) <= 0
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points (n, 3) float64 sampled uniformly by area on a triangle mesh."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not len(tri) or area.sum() <= 0:
        raise ValueError("mesh has no area to sample")
    f = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[f]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def chamfer_activevt(pred_points: np.ndarray, gt_points: np.ndarray) -> float:
    """9000 × [mean ‖p − NN_gt(p)‖² + mean ‖g − NN_pred(g)‖²]; points in simulator metres."""
    from scipy.spatial import cKDTree

    d1, _ = cKDTree(gt_points).query(pred_points, k=1)
    d2, _ = cKDTree(pred_points).query(gt_points, k=1)
    return float(CHAMFER_SCALE * (np.mean(d1 ** 2) + np.mean(d2 ** 2)))


def canonical_to_sim(points: np.ndarray, norm_center, norm_scale: float, sim_center, sim_scale: float) -> np.ndarray:
    """canonical → ActiveVT simulator metres (docs/conventions.md):
    sim = canonical × (sim_scale / norm_scale) + (norm_center − sim_center) × sim_scale."""
    nc, sc = np.asarray(norm_center, np.float64), np.asarray(sim_center, np.float64)
    return np.asarray(points, np.float64) * (sim_scale / norm_scale) + (nc - sc) * sim_scale
