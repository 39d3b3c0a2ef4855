"""Latent → T-SDF → mesh: the VQ-VAE decoder followed by marching cubes."""

from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def decode_latent(model, latent, quantize: bool = True) -> np.ndarray:
    """latent (C, r, r, r) or (B, C, r, r, r) → T-SDF (R, R, R) or (B, R, R, R) float32 (canonical units).

    ``quantize`` snaps an un-quantised latent (the `latent` array) to its codebook vectors first, as
    the VQ-VAE does in training; pass False to decode a latent that is already quantised.
    """
    p = next(model.parameters())
    z = torch.as_tensor(np.asarray(latent, np.float32) if not torch.is_tensor(latent) else latent)
    single = z.ndim == 4
    z = z[None] if single else z
    sdf = model.decode(z.to(device=p.device, dtype=p.dtype), quantize=quantize)[:, 0].float().cpu().numpy()
    return sdf[0] if single else sdf


@torch.no_grad()
def decode_codes(model, codes) -> np.ndarray:
    """code indices (r, r, r) int → T-SDF (R, R, R) float32 (the `latent_codes` array)."""
    p = next(model.parameters())
    c = torch.as_tensor(np.asarray(codes, np.int64))[None].to(p.device)
    return model.decode_codes(c)[0, 0].float().cpu().numpy()


def latent_to_mesh(model, latent, grid_origin=(-1.0, -1.0, -1.0), voxel_size: float | None = None,
                   level: float = 0.0, quantize: bool = True):
    """latent → (T-SDF (R, R, R) float32, vertices (n, 3) float64 canonical, faces (m, 3) int64).

    ``voxel_size`` defaults to the store grid's 2 / (R − 1). Raises ValueError if the decoded
    T-SDF has no ``level`` crossing (no surface).
    """
    from t2s_data.preview import marching_cubes_mesh

    sdf = decode_latent(model, latent, quantize=quantize)
    h = 2.0 / (sdf.shape[0] - 1) if voxel_size is None else voxel_size
    v, f = marching_cubes_mesh(sdf, grid_origin, h, level=level)
    return sdf, v, f
