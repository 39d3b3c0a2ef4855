"""Touches improve the reconstruction (issue 6's bar): CD falls with the number of grasps on held-out shapes.

Built in the test, on one thread: synthetic T-SDFs (spheres and boxes, 32³), a VQ-VAE trained on the
train shapes (real optimiser steps), and for the held-out shapes the touch points of the ActiveVT
grasp protocol simulated by t2s_data (pybullet hand + depth sensor, ``simulate_object``) on their
meshes. The reconstruction starts from a latent that knows nothing about the object (the mean of
the train latents, standing in for a 0-grasp diffusion sample) and is refined with the touch
points of the first n grasps (``t2s_train.inference.refine_latent``). CD (canonical frame, L2
Chamfer, pred↔GT surface samples) must fall from 0 to 1 to 5 grasps by clear margins. The decoder of
a 200-step VQ-VAE limits how well any latent can fit a shape, so the gains are modest.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

# tests/shapes.py: analytic spheres / boxes on a 16³ grid and a quick VQ-VAE
from shapes import H, R
from shapes import grid as _grid
from shapes import latent_store
from shapes import random_shapes as _shapes
from shapes import train_vqvae as _train_vqvae
from shapes import tsdf as _tsdf


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread, and one numba thread for the touch renderer: its parallel workers left running made
    the torch steps after the simulation 20× slower on 2 shared cores."""
    import numba

    n, nb = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(n)
    numba.set_num_threads(nb)


def _mesh(kind, c, s):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=s[0]) if kind == "sphere" else \
        trimesh.creation.box(extents=2 * s)
    m.apply_translation(c)
    return m


def _touch_arrays(mesh, n_actions):
    """Simulated grasps (t2s_data.stages.touch.simulate_object) → (points (A, F, K, 3) canonical, status (A, F))."""
    from t2s_data.stages.touch import TouchConfig, simulate_object

    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    lo, hi = V.min(0), V.max(0)
    mid, s = (lo + hi) / 2, (1 / 3.1) / float((hi - lo).max())  # ActiveVT's sim frame (PROTOCOLS.md)
    t = simulate_object((V - mid) * s, F, TouchConfig(store="unused", patch_points=64), "obj")
    return t.points[:n_actions] / s + mid, t.status[:n_actions]


def _touch_points(mesh, n_actions):
    """Per action the canonical contact points of the valid touches of ``_touch_arrays``."""
    from t2s_data.stages.touch import TOUCH

    pts, st = _touch_arrays(mesh, n_actions)
    return [pts[a][st[a] == TOUCH].reshape(-1, 3) for a in range(n_actions)]


def _cd(sdf, gt_pts, rng):
    from t2s_data.preview import marching_cubes_mesh
    from t2s_train.metrics import sample_surface
    from t2s_train.shape_metrics import chamfer_l2

    v, f = marching_cubes_mesh(sdf, (-1.0, -1.0, -1.0), H)
    return chamfer_l2(sample_surface(v, f, 4000, rng), gt_pts)


def test_touch_refinement_lowers_cd_with_more_grasps_on_held_out_shapes():
    from t2s_train.metrics import sample_surface
    from t2s_train.inference import decode_with, refine_latent

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    X = _grid()
    train, held = _shapes(rng, 12), _shapes(rng, 3)
    vq = _train_vqvae(np.stack([_tsdf(*s, X) for s in train]), steps=200)  # 120: 1 grasp did not help on another CPU
    t1 = time.perf_counter()
    with torch.no_grad():
        lat = vq.encode(torch.from_numpy(np.stack([_tsdf(*s, X) for s in train]))[:, None])
    # the train latent nearest to the mean: a plausible shape that knows nothing of the held-out object
    z_prior = lat[int(((lat - lat.mean(0)) ** 2).flatten(1).sum(1).argmin())][None]
    grasps = (0, 1, 5)
    rows, gts = [], []
    for kind, c, s in held:
        mesh = _mesh(kind, c, s)
        gts.append(np.asarray(sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 4000, rng)))
        per_action = _touch_points(mesh, max(grasps))
        rows += [np.concatenate(per_action[:n]) if n else np.zeros((0, 3), np.float32) for n in grasps]
    t2 = time.perf_counter()
    z = refine_latent(vq, z_prior.expand(len(rows), -1, -1, -1, -1), rows, steps=40, lr=0.05, prior=0.1)
    with torch.no_grad():
        sdf = decode_with(vq, z).numpy()
    cds = {n: [_cd(sdf[k * len(grasps) + j], gts[k], np.random.default_rng(1)) for k in range(len(held))]
           for j, n in enumerate(grasps)}
    print(f"vq {t1 - t0:.1f} s, touches {t2 - t1:.1f} s, refine {time.perf_counter() - t2:.1f} s")
    mean = {n: float(np.mean(v)) for n, v in cds.items()}
    print("CD (canonical L2) by grasps:", {n: round(v, 5) for n, v in mean.items()},
          f"{time.perf_counter() - t0:.1f} s")
    # measured (3 held-out shapes): 0.0450 → 0.0380 → 0.0343 (84 % and 76 % of the 0-grasp CD)
    assert mean[1] < 0.95 * mean[0], mean
    assert mean[5] < 0.85 * mean[0], mean
    assert mean[5] < mean[1], mean
    assert all(a > b for a, b in zip(cds[0], cds[5])), cds  # most held-out shapes improve, not just the mean


def test_refine_latent_mechanics():
    """No points → unchanged; points → the decoded |SDF| at them falls; the decoder's weights are untouched."""
    from t2s_train.models.vqvae import VQVAE, get_preset
    from t2s_train.inference import decode_with, refine_latent, sample_sdf

    torch.manual_seed(0)
    vq = VQVAE(get_preset("tiny", resolution=16, n_embed=32)).eval()
    z = vq.encode(torch.from_numpy(_tsdf("sphere", np.zeros(3), np.full(3, 0.5), np.stack(np.meshgrid(
        *(np.linspace(-1, 1, 16),) * 3, indexing="ij"), -1)))[None, None])
    z = z.detach()
    assert torch.equal(refine_latent(vq, z, [np.zeros((0, 3))]), z)
    # trilinear sampling reproduces grid values at the nodes and interpolates linearly between them
    g = torch.arange(16.0)[:, None, None].expand(16, 16, 16)[None]  # value = i (x index)
    p = torch.tensor([[[-1.0, 0.3, 0.1], [-1 + 2 / 15 * 2.5, 0.0, 0.0]]])
    assert torch.allclose(sample_sdf(g, p, (-1.0, -1.0, -1.0), 2 / 15), torch.tensor([[0.0, 2.5]]), atol=1e-5)
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 0.1 + np.array([0.6, 0.0, 0.0])
    before = [p.detach().clone() for p in vq.parameters()]
    with torch.no_grad():
        f0 = sample_sdf(decode_with(vq, z), torch.from_numpy(pts).float()[None], (-1.0,) * 3, 2 / 15).abs().mean()
    z2 = refine_latent(vq, z, [pts], steps=30, lr=0.05, prior=0.0)
    with torch.no_grad():
        f1 = sample_sdf(decode_with(vq, z2), torch.from_numpy(pts).float()[None], (-1.0,) * 3, 2 / 15).abs().mean()
    assert f1 < 0.7 * f0, (float(f0), float(f1))
    assert all(torch.equal(a, b) and b.requires_grad for a, b in zip(before, vq.parameters()))


def test_fusion_decoder_lowers_cd_with_more_grasps_on_held_out_shapes(tmp_path):
    """The touch-shape fusion decoder (Eq. 4), trained by `t2s-train fusion`'s recipe on mixed latents, decodes a
    latent that knows nothing of a held-out shape closer to it the more grasps' touches it is given.

    The store has no TouchCNN charts, so training and decoding use the ground-truth contact points
    (``touch_points="oracle"``): this tests the fusion mechanism with perfect touches, not the TouchCNN."""
    from t2s_data.store import OK, ensure_stage_arrays
    from t2s_train.metrics import sample_surface
    from t2s_train.models.fusion import voxelize_points
    from t2s_train.inference import decode_with
    from t2s_train.recipes.fusion import FusionTrainConfig, run
    from t2s_train.runs import load_run

    rng = np.random.default_rng(0)
    X = _grid()
    train, held = _shapes(rng, 12), _shapes(rng, 3)
    shapes = train + held
    sdf = np.stack([_tsdf(*s, X) for s in shapes]).astype(np.float32)
    vq = _train_vqvae(sdf[: len(train)])
    ck = tmp_path / "vq" / "step-000000120.ckpt"
    n, A = len(shapes), 10
    store = tmp_path / "s.zarr"
    split = ["train"] * (len(train) - 2) + ["val"] * 2 + ["test"] * len(held)
    g, lat = latent_store(store, sdf, vq, ck, split)
    touches = [_touch_arrays(_mesh(*s), A) for s in shapes]
    pts, st = np.stack([t[0] for t in touches]).astype(np.float32), np.stack([t[1] for t in touches])
    g.create_array("touch/grasp/points", shape=pts.shape, dtype="float32", chunks=(1,) + pts.shape[1:])[:] = pts
    g.create_array("touch/grasp/status", shape=st.shape, dtype="uint8", chunks=(1,) + st.shape[1:])[:] = st
    ensure_stage_arrays(g, "touch-grasp", n)
    g["status/touch-grasp"][:] = OK
    run(FusionTrainConfig.for_preset("tiny", store, tmp_path / "fu", ck.parent, steps=200, val_every=200,
                                     max_grasps=5, device="cpu", fusion={"width": 4}, touch_points="oracle"))
    fusion = load_run(tmp_path / "fu").model
    # a plausible train shape that knows nothing of the held-out object stands in for a 0-grasp sample
    z = torch.from_numpy(lat[: len(train) - 2]).mean(0, keepdim=True)
    grasps = (0, 1, 5)
    cds: dict[int, list[float]] = {k: [] for k in grasps}
    for j, s in enumerate(held):
        i = len(train) + j
        mesh = _mesh(*s)
        gt = np.asarray(sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), 4000, rng))
        for k in grasps:
            p = pts[i, :k][st[i, :k] == 2].reshape(-1, 3)
            occ = torch.from_numpy(voxelize_points(p, R, (-1.0, -1.0, -1.0), H))[None, None]
            with torch.no_grad():
                cds[k].append(_cd(decode_with(fusion, z, occ)[0].numpy(), gt, np.random.default_rng(1)))
    mean = {k: float(np.mean(v)) for k, v in cds.items()}
    print("fusion CD (canonical L2) by grasps:", {k: round(v, 5) for k, v in mean.items()})
    assert mean[1] < mean[0] and mean[5] < 0.9 * mean[0], mean
    assert all(a > b for a, b in zip(cds[0], cds[5])), cds  # every held-out shape improves after 5 grasps
