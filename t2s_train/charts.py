"""Touch charts, the torch half: sampling on a chart, Chamfer, GT fitting (geometry: ``t2s_data.charts``).

Frames and units (see docs/conventions.md, "Touch" and docs/models.md, "TouchCNN"):

- **sensor frame, metres** (sim units): origin at the gel centre, x/y in the gel plane, z out of the
  gel towards the object. The template lives here: 5×5 vertices at z = 0, spacing
  ``SPACING_M`` = 4.358 mm (a 17.43 mm square), vertex 12 (the centre) at the origin. TouchCNN
  predicts offsets to it in this frame; losses and GT fitting are computed here.
- **canonical frame** (the store's T-SDF frame): ``p_canonical = pos + scale · R · p_sensor`` with
  ``pos`` = `touch/<mode>/sensor_pos`, ``R`` = `sensor_rot` (columns = sensor axes) and
  ``scale = norm_scale / sim_scale`` (canonical units per sim metre, per object; the simulator →
  canonical map is that uniform scale plus a shift, so rotations are shared).

Vertex order: row-major over (y, x), vertex ``5·r + c`` at ``((c − 2)·s, (r − 2)·s, 0)``. Faces are
counter-clockwise seen from +z (normals +z, towards the object), two per grid cell: 32 in all.
Every function is pure; numpy in, numpy out, except the ``torch`` ones (marked), which are
differentiable and follow their inputs' device and dtype.
"""

from __future__ import annotations


import numpy as np

from t2s_data.charts import (CENTRE_VERTEX, GRID, N_VERTS, SPACING_M, chart_to_world, edges, faces,  # noqa: F401
                             sensor_to_world, template, world_to_sensor)


# --- torch: sampling, Chamfer, fitting -------------------------------------------------------------

def _faces_t(like):
    import torch

    return torch.as_tensor(faces(), device=like.device)


def sample_chart_points(verts, n: int, generator=None):
    """(torch) n points per chart drawn uniformly by area on its 32 triangles, differentiable in verts.

    verts : (B, 25, 3) tensor; returns (B, n, 3). Triangle choice and barycentric coordinates are
    random (``generator``, on the CPU, for reproducibility) and carry no gradient; the points are
    barycentric combinations of the vertices, so gradients flow to them (PyTorch3D's scheme).
    """
    import torch

    f = _faces_t(verts)
    tri = verts[:, f]  # (B, 32, 3, 3)
    with torch.no_grad():
        area = torch.linalg.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0]).norm(dim=-1)
        w = area.float().cpu() + 1e-12  # degenerate charts fall back to uniform over triangles
        idx = torch.multinomial(w, n, replacement=True, generator=generator).to(verts.device)  # (B, n)
        u = torch.rand((verts.shape[0], n, 2), generator=generator).to(verts.device, verts.dtype)
        s = u[..., 0].sqrt()
        bary = torch.stack([1 - s, s * (1 - u[..., 1]), s * u[..., 1]], dim=-1)  # (B, n, 3)
    picked = torch.gather(tri, 1, idx[..., None, None].expand(-1, -1, 3, 3))  # (B, n, 3 corners, 3)
    return (bary[..., None] * picked).sum(dim=2)


def grid_chart_points(verts, k: int = 4):
    """(torch) deterministic points on every triangle: the barycentric grid of order k (plus vertices).

    verts (B, 25, 3) → (B, 32 · (k+1)(k+2)/2, 3); used by GT fitting (no sampling noise).
    """
    import torch

    bary = [(i / k, j / k, 1 - (i + j) / k) for i in range(k + 1) for j in range(k + 1 - i)]
    b = torch.as_tensor(bary, dtype=verts.dtype, device=verts.device)  # (P, 3)
    tri = verts[:, _faces_t(verts)]  # (B, 32, 3, 3)
    return torch.einsum("pc,btcd->btpd", b, tri).reshape(verts.shape[0], -1, 3)


def chamfer(a, b, a_mask=None, b_mask=None):
    """(torch) squared Chamfer per item: mean_a min_b ‖a−b‖² + mean_b min_a ‖a−b‖² (both summed).

    a : (B, n, 3), b : (B, m, 3); optional boolean masks (B, n) / (B, m) of the points that count.
    Returns (B,). Units: those of the inputs, squared.
    """
    import torch

    # ‖a‖² + ‖b‖² − 2 a·b with one batched matmul: much faster than cdist's backward on the CPU
    d = (a.square().sum(-1)[:, :, None] + b.square().sum(-1)[:, None, :]
         - 2 * torch.bmm(a, b.transpose(1, 2))).clamp(min=0)  # (B, n, m)
    big = torch.finfo(d.dtype).max / 4
    if a_mask is not None:
        d = d.masked_fill(~a_mask[:, :, None], big)
    if b_mask is not None:
        d = d.masked_fill(~b_mask[:, None, :], big)
    ab, ba = d.min(dim=2).values, d.min(dim=1).values
    if a_mask is None:
        ab_m = ab.mean(1)
    else:
        ab_m = (ab * a_mask).sum(1) / a_mask.sum(1).clamp(min=1)
    if b_mask is None:
        ba_m = ba.mean(1)
    else:
        ba_m = (ba * b_mask).sum(1) / b_mask.sum(1).clamp(min=1)
    return ab_m + ba_m


def chamfer_np(a: np.ndarray, b: np.ndarray) -> float:
    """Reference squared Chamfer of two (n, 3) / (m, 3) clouds (numpy, brute force)."""
    d = ((np.asarray(a, np.float64)[:, None] - np.asarray(b, np.float64)[None]) ** 2).sum(-1)
    return float(d.min(1).mean() + d.min(0).mean())


def edge_lengths(verts):
    """(torch) lengths (B, 56) of the chart edges."""
    import torch

    e = torch.as_tensor(edges(), device=verts.device)
    return (verts[:, e[:, 0]] - verts[:, e[:, 1]]).norm(dim=-1)


def initial_charts(points: np.ndarray, knn: int = 8) -> np.ndarray:
    """Closed-form start for fitting: the 5×5 grid spanning each patch's x/y bounding box, every vertex
    at the mean z of its ``knn`` nearest patch points (in x/y). points (B, K, 3) → (B, 25, 3), same units."""
    p = np.asarray(points, np.float64)
    lo, hi = p[..., :2].min(1), p[..., :2].max(1)  # (B, 2)
    t = (template(1.0) + (GRID - 1) / 2) / (GRID - 1)  # unit square [0, 1]², same vertex order
    xy = lo[:, None] + t[None, :, :2] * (hi - lo)[:, None]  # (B, 25, 2)
    d = ((xy[:, :, None] - p[:, None, :, :2]) ** 2).sum(-1)  # (B, 25, K)
    k = min(knn, p.shape[1])
    nn = np.argpartition(d, k - 1, axis=2)[..., :k]
    z = np.take_along_axis(np.broadcast_to(p[:, None, :, 2], d.shape), nn, axis=2).mean(-1)
    return np.concatenate([xy, z[..., None]], -1)


def fit_charts(points: np.ndarray, steps: int = 40, lr: float = 0.1, edge_weight: float = 0.05,
               grid_k: int = 3, init: np.ndarray | None = None, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth charts: optimise 25 vertices per patch to its points (batched Adam).

    points : (B, K, 3) GT patches in the **sensor frame, metres** (each with ≥ 1 point).
    Loss per chart (in millimetres, so the step sizes are scale-free): squared Chamfer between the
    barycentric grid of order ``grid_k`` on the chart and the patch, plus ``edge_weight`` × the mean
    squared deviation of each edge length from the chart's mean edge length (keeps the grid regular,
    with no folds, while letting the chart shrink to a small patch). Start: ``init`` (B, 25, 3), or
    ``initial_charts(points)`` (the grid over the patch's bounding box, z from its nearest points). Adam, lr (mm) decayed cosine-wise to 1 %.
    Returns (vertices (B, 25, 3) float64 sensor frame metres, final Chamfer (B,) in mm²).
    """
    import math

    import torch

    pts = torch.as_tensor(np.asarray(points, np.float64) * 1e3, dtype=torch.float32, device=device)  # mm
    v0 = (initial_charts(points) if init is None else np.asarray(init, np.float64)) * 1e3
    v = torch.tensor(v0, dtype=torch.float32, device=device, requires_grad=True)
    opt = torch.optim.Adam([v], lr=lr)
    for it in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * it / max(1, steps))))
        cd = chamfer(grid_chart_points(v, grid_k), pts)
        el = edge_lengths(v)
        reg = (el - el.mean(1, keepdim=True)).square().mean(1)
        loss = (cd + edge_weight * reg).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        cd = chamfer(grid_chart_points(v, grid_k), pts)
    return v.detach().double().cpu().numpy() / 1e3, cd.double().cpu().numpy()
