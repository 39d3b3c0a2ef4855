"""Synthetic shapes for the model tests: analytic T-SDFs on a small grid, surface charts, a quick VQ-VAE.

Independent of the data pipeline (no meshes, no simulation): the tests that need held-out shapes or a
decoder of their own build them from here in seconds.
"""

from __future__ import annotations

import numpy as np
import torch

R = 16
H = 2.0 / (R - 1)
TRUNC = 0.5  # ≈ 4 voxels at 16³ (64³ T-SDFs use 0.2 ≈ 6 voxels)


def grid(resolution: int = R) -> np.ndarray:
    """Voxel centres (R, R, R, 3) of the canonical cube [-1, 1]³ (axis order x, y, z)."""
    ax = -1 + 2.0 / (resolution - 1) * np.arange(resolution)
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1)


def random_shapes(rng: np.random.Generator, n: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """n (kind, centre, size) with kinds alternating sphere / box; sizes so that shapes stay inside [-0.8, 0.8]."""
    out = []
    for i in range(n):
        c = rng.uniform(-0.15, 0.15, 3)
        if i % 2 == 0:
            out.append(("sphere", c, np.full(3, rng.uniform(0.4, 0.7))))
        else:
            out.append(("box", c, rng.uniform(0.3, 0.6, 3)))  # half extents
    return out


def tsdf(kind: str, c: np.ndarray, s: np.ndarray, X: np.ndarray, trunc: float = TRUNC) -> np.ndarray:
    """Exact signed distance of a sphere (radius s[0]) or box (half extents s) at points X, clipped to ±trunc."""
    if kind == "sphere":
        d = np.linalg.norm(X - c, axis=-1) - s[0]
    else:
        q = np.abs(X - c) - s
        d = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    return np.clip(d, -trunc, trunc).astype(np.float32)


def surface_point(kind: str, c: np.ndarray, s: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random point on the shape's surface and its outward unit normal."""
    if kind == "sphere":
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        return c + s[0] * n, n
    axis, side = int(rng.integers(3)), float(rng.choice([-1.0, 1.0]))
    p = rng.uniform(-s, s)
    p[axis] = side * s[axis]
    n = np.zeros(3)
    n[axis] = side
    return c + p, n


def surface_charts(shape: tuple[str, np.ndarray, np.ndarray], actions: int, fingers: int,
                   rng: np.random.Generator, spacing: float = 0.02) -> np.ndarray:
    """Charts (actions, fingers, 25, 4) float32 of the store's layout: per touch a 5 × 5 grid in the
    tangent plane of a random surface point (status 2 = touch), canonical units."""
    out = np.zeros((actions, fingers, 25, 4), np.float32)
    u = (np.arange(5) - 2) * spacing
    for a in range(actions):
        for f in range(fingers):
            p, n = surface_point(*shape, rng)
            t1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(n, t1)
            out[a, f, :, :3] = (p + u[:, None, None] * t1 + u[None, :, None] * t2).reshape(25, 3)
            out[a, f, :, 3] = 2.0
    return out


def train_vqvae(sdf: np.ndarray, steps: int = 120, n_embed: int = 128, seed: int = 0):
    """A tiny VQ-VAE (latent 3 × (R/2)³) trained on the T-SDFs (N, R, R, R): L1, 5× weight within 0.3 of
    the surface.

    For speed the autoencoder is trained without the codebook (a few hundred steps were needed with
    it), then the codebook is set to a random subset of the encoded train latents (k-means-style
    initialisation): latents still decode through the quantiser.
    """
    from t2s_train.models.vqvae import VQVAE, get_preset

    torch.manual_seed(seed)
    vq = VQVAE(get_preset("tiny", resolution=sdf.shape[-1], ch_mult=(1, 2), n_embed=n_embed))
    opt = torch.optim.Adam(vq.parameters(), lr=3e-3, betas=(0.5, 0.9))
    x = torch.from_numpy(sdf)[:, None]
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        b = x[torch.randint(0, len(x), (4,), generator=g)]
        loss = ((vq.decode(vq.encode(b), quantize=False) - b).abs() * (1 + 4 * (b.abs() < 0.3))).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    vq.eval()
    with torch.no_grad():
        flat = vq.encode(x).movedim(1, -1).reshape(-1, vq.config.z_channels)
        vq.quantize.embedding.weight.copy_(flat[torch.randperm(len(flat), generator=g)[: vq.config.n_embed]])
    return vq


def latent_store(path, sdf: np.ndarray, vq, ckpt, split: list[str]):
    """(group, latents): a t2s store at ``path`` of objects ``o0 …`` with the T-SDFs ``sdf`` (N, R, R, R) and
    their un-quantised latents under ``vq``, whose checkpoint is saved at ``ckpt`` (the latents name it by
    SHA-256, as `t2s-data encode` does); stages sdf and encode ok. Callers add their touch arrays."""
    from t2s_data.store import OK, ObjectTable, create_or_check_objects, ensure_stage_arrays
    from t2s_train.checkpoint import save_checkpoint, sha256_file

    ckpt.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(ckpt, {"model_name": "vqvae", "model_config": vq.config.to_dict(), "model": vq.state_dict()})
    n = len(sdf)
    g = create_or_check_objects(path, {"name": "synthetic"}, ObjectTable([f"o{i}" for i in range(n)], split,
                                                                         ["x"] * n, ["s"] * n), force=False)
    g.create_array("sdf", shape=sdf.shape, dtype="float32", chunks=(1,) + sdf.shape[1:])[:] = sdf
    g["sdf"].attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": 2.0 / (sdf.shape[-1] - 1)})
    with torch.no_grad():
        lat = vq.encode(torch.from_numpy(sdf)[:, None]).numpy()
    g.create_array("latent", shape=lat.shape, dtype="float32", chunks=(1,) + lat.shape[1:])[:] = lat
    g["latent"].attrs.update({"checkpoint_sha256": sha256_file(ckpt), "checkpoint": str(ckpt)})
    for stage in ("sdf", "encode"):
        ensure_stage_arrays(g, stage, n)
        g[f"status/{stage}"][:] = OK
    return g, lat


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Occupancy IoU of two T-SDFs (inside = sdf < 0)."""
    ia, ib = a < 0, b < 0
    return float((ia & ib).sum() / max((ia | ib).sum(), 1))
