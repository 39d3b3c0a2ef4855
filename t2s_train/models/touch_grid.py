"""Touch charts → a spatial grid at the latent resolution, for LDM's "hybrid" conditioning.

LDM (Rombach et al. 2022, ``conditioning_key: hybrid``) concatenates a spatial condition to x_t as
extra UNet input channels and keeps cross-attention to the tokens. This module makes that spatial
condition from the same raw charts the touch tokens get: (B, K, 25, 4) = K charts of 5 × 5
vertices, (x, y, z, status) per vertex in the canonical frame, a missing chart all zeros
(touch_tokens.py; status 2 = touch, 1 = no touch: the flat chart at the sensor pose, 0 = none).

Where a point lands (docs/conventions.md "T-SDF grid" and the VQ-VAE): the T-SDF has R nodes per
axis (64), node i at −1 + i·2/(R−1), array index order [x, y, z]. The VQ-VAE's decoder upsamples
each latent cell ×2 twice (nearest, then 3³ convs), so latent cell j decodes to T-SDF nodes
f·j … f·j + f − 1 (f = R / r = 4); we put its centre at node f·j + (f − 1)/2 = 4j + 1.5, i.e. a
canonical point p sits at latent coordinate ``u = ((p + 1)·(R − 1)/2 − (f − 1)/2) / f`` (cell
centres at integer u). (The encoder's stride-2 convs pad at the far end, so its receptive field
is centred 1.5 nodes further, at 4j + 3; the decoder's footprint is what a sample is judged by.)

Channels (``SPATIAL_CHANNELS`` = 5), each vertex splatted trilinearly at u with weight 1/25 (so a
chart has mass 1; points outside the grid are dropped):

    0     touched occupancy: vertices with status 2, summed over charts, clipped to 1
    1–3   outward surface normal of the chart × occupancy: Σ w·n / max(Σ w, 1)
          (= n · occupancy for one chart, the occupancy-weighted mean normal where charts overlap)
    4     free space: vertices of no-touch charts (status 1; the sensor sat there without contact),
          clipped to 1

The chart normal is the normal of the chart's best-fit plane (the smallest principal axis of its 25
vertices), oriented away from the canonical origin (n · centroid ≥ 0): outward wherever the
surface is star-shaped around the object's centre, which the normalisation puts at the origin.
The orientation by the grid's tangents (vertex 5r + c at ((c − 2)s, (r − 2)s, 0) in the sensor
frame, +z towards the object, so ∂/∂r × ∂/∂c is outward; ``tangent_normals``) is right for the
template and for well-fitted charts, but on the demo store's charts (predicted by a 150-step tiny
TouchCNN, which scrambles the in-plane vertex order) it was outward for only 52 % of the touched
charts, whereas the plane matched the sensor plane (|cos| = 1.00) and the origin orientation was
outward (against the sensor's −z) for 99.6 %. No present chart → a zero grid, as the null
condition of classifier-free guidance gets.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .touch_tokens import CHART_FEATURES, CHART_GRID, CHART_VERTS

SPATIAL_CHANNELS = 5
TOUCH, NO_TOUCH = 2.0, 1.0  # chart status codes (t2s-data charts)


def tangent_normals(charts: torch.Tensor) -> torch.Tensor:
    """Unit normals ∂/∂r × ∂/∂c (…, 3) of charts (…, 25, ≥3) from the grid's mean row/column tangents
    (outward for a chart whose vertex order is the template's; zero for a degenerate chart)."""
    g = charts[..., :3].reshape(charts.shape[:-2] + (CHART_GRID, CHART_GRID, 3))
    d_r = (g[..., 1:, :, :] - g[..., :-1, :, :]).mean(dim=(-3, -2))  # along rows r (sensor +y)
    d_c = (g[..., :, 1:, :] - g[..., :, :-1, :]).mean(dim=(-3, -2))  # along columns c (sensor +x)
    return F.normalize(torch.cross(d_r, d_c, dim=-1), dim=-1, eps=1e-12)


def chart_normals(charts: torch.Tensor) -> torch.Tensor:
    """Unit normals (…, 3) of charts (…, 25, ≥3): best-fit plane, oriented away from the origin (docstring)."""
    xyz = charts[..., :3].double()
    c = xyz.mean(-2, keepdim=True)
    d = xyz - c
    _, vec = torch.linalg.eigh(d.transpose(-1, -2) @ d)  # ascending eigenvalues
    n = vec[..., :, 0]
    s = torch.sign((n * c[..., 0, :]).sum(-1, keepdim=True))
    return (n * torch.where(s == 0, torch.ones_like(s), s)).to(charts.dtype)


def latent_coords(p: torch.Tensor, size: int, resolution: int) -> torch.Tensor:
    """Canonical points (…, 3) → continuous latent-grid coordinates (…, 3) (cell j's centre at j)."""
    f = resolution / size
    return ((p + 1.0) * (resolution - 1) / 2.0 - (f - 1.0) / 2.0) / f


def _splat(u: torch.Tensor, w: torch.Tensor, values: torch.Tensor, size: int) -> torch.Tensor:
    """Trilinear splat of points u (B, N, 3) with weights w (B, N) and values (B, N, C) → (B, C, s, s, s)."""
    B, N, C = values.shape
    out = torch.zeros(B, C, size ** 3, dtype=values.dtype, device=values.device)
    base = torch.floor(u)
    frac = u - base
    base = base.long()
    for corner in range(8):
        off = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], device=u.device)
        idx = base + off
        cw = torch.where(off.bool(), frac, 1.0 - frac).prod(-1) * w  # (B, N)
        inside = ((idx >= 0) & (idx < size)).all(-1)
        flat = (idx.clamp(0, size - 1) * torch.tensor([size * size, size, 1], device=u.device)).sum(-1)
        contrib = values * (cw * inside.to(cw.dtype))[..., None]  # (B, N, C)
        out.scatter_add_(2, flat[:, None, :].expand(B, C, N), contrib.transpose(1, 2))
    return out.view(B, C, size, size, size)


def touch_grid(charts: torch.Tensor, size: int = 16, resolution: int = 64) -> torch.Tensor:
    """Charts (B, K, 25, 4) → spatial condition (B, SPATIAL_CHANNELS, size, size, size) (module docstring)."""
    if charts.ndim != 4 or charts.shape[-2:] != (CHART_VERTS, CHART_FEATURES):
        raise ValueError(f"charts must be (B, K, {CHART_VERTS}, {CHART_FEATURES}), got {tuple(charts.shape)}")
    B, K = charts.shape[:2]
    charts = charts.float()
    xyz, status = charts[..., :3], charts[..., 3]
    n = chart_normals(charts)[:, :, None, :].expand(B, K, CHART_VERTS, 3)  # per vertex
    touched = (status == TOUCH).to(charts.dtype) / CHART_VERTS
    free = (status == NO_TOUCH).to(charts.dtype) / CHART_VERTS
    u = latent_coords(xyz, size, resolution).reshape(B, K * CHART_VERTS, 3)
    vals = torch.cat([torch.ones_like(n[..., :1]), n], dim=-1).reshape(B, K * CHART_VERTS, 4)
    occ_n = _splat(u, touched.reshape(B, -1), vals, size)  # (B, 4, …): Σw, Σw·n
    fr = _splat(u, free.reshape(B, -1), torch.ones_like(vals[..., :1]), size)
    occ = occ_n[:, :1]
    normal = occ_n[:, 1:] / occ.clamp(min=1.0)
    return torch.cat([occ.clamp(max=1.0), normal, fr.clamp(max=1.0)], dim=1)
