"""Touch charts: template geometry, frames, Chamfer, GT fitting, TouchCNN training, the charts stage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr

from t2s_data.datasets import DatasetConfig
from t2s_data.errors import StoreError
from t2s_data.runner import ExecConfig
from t2s_data.stages.sdf import SdfConfig
from t2s_data.stages.sdf import run as run_sdf
from t2s_data.stages.touch import TouchConfig
from t2s_data.stages.touch import run as run_touch
from t2s_train import charts as C
from t2s_train.errors import CheckpointError

LOCAL = ExecConfig(workers=1, progress=False)
N = 2  # demo objects: sphere, box


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: on a shared 2-core machine two threads spin against other processes (3–15× slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --- geometry --------------------------------------------------------------------------------------

def test_template_geometry():
    t, f = C.template(), C.faces()
    assert t.shape == (25, 3) and f.shape == (32, 3) and C.edges().shape == (56, 2)
    np.testing.assert_allclose(t[C.CENTRE_VERTEX], 0.0)
    assert np.all(t[:, 2] == 0)
    np.testing.assert_allclose(np.diff(t[:5, 0]), 4.358e-3)  # spacing along x (a row)
    np.testing.assert_allclose(np.diff(t[::5, 1]), 4.358e-3)  # along y (a column)
    np.testing.assert_allclose(np.ptp(t[:, :2], axis=0), 4 * 4.358e-3)  # 17.43 mm square
    tri = t[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(n[:, 2] > 0)  # counter-clockwise seen from +z
    np.testing.assert_allclose(0.5 * n[:, 2].sum(), (4 * 4.358e-3) ** 2)  # the triangles tile the square
    assert set(np.unique(f)) == set(range(25))


def test_chart_to_world_round_trip():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(7, 3, 3)))
    rot = q * np.sign(np.linalg.det(q))[:, None, None]  # proper rotations
    pos, scale = rng.normal(size=(7, 3)), rng.uniform(1, 8, 7)
    off = rng.normal(scale=1e-3, size=(7, 25, 3))
    w = C.chart_to_world(off, pos, rot, scale)
    np.testing.assert_allclose(w[:, C.CENTRE_VERTEX], pos + scale[:, None] * np.einsum("bij,bj->bi", rot, off[:, 12]))
    np.testing.assert_allclose(C.world_to_sensor(w, pos, rot, scale), C.template() + off, atol=1e-12)
    # the flat chart keeps its spacing × scale in the canonical frame
    flat = C.chart_to_world(np.zeros((7, 25, 3)), pos, rot, scale)
    np.testing.assert_allclose(np.linalg.norm(flat[:, 1] - flat[:, 0], axis=1), 4.358e-3 * scale)


def test_chamfer_matches_brute_force_and_masks():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(3, 40, 3, generator=g, dtype=torch.float64), torch.randn(3, 55, 3, generator=g, dtype=torch.float64)
    got = C.chamfer(a, b).numpy()
    np.testing.assert_allclose(got, [C.chamfer_np(a[i], b[i]) for i in range(3)], rtol=1e-9)
    mb = torch.ones(3, 55, dtype=torch.bool)
    mb[:, 30:] = False
    np.testing.assert_allclose(C.chamfer(a, b, b_mask=mb).numpy(), [C.chamfer_np(a[i], b[i, :30]) for i in range(3)],
                               rtol=1e-9)
    assert float(C.chamfer(a, a).abs().max()) < 1e-9


def test_sampling_is_on_the_chart_and_differentiable():
    v = torch.tensor(C.template(), dtype=torch.float64)[None].repeat(2, 1, 1).requires_grad_(True)
    p = C.sample_chart_points(v, 500, torch.Generator().manual_seed(1))
    assert p.shape == (2, 500, 3)
    assert float(p[..., 2].abs().max()) == 0 and float(p[..., :2].abs().max()) <= 2 * 4.358e-3 + 1e-12
    p.sum().backward()
    assert v.grad is not None and float(v.grad.abs().sum()) > 0
    # uniform by area: the mean of the samples is near the chart's centre
    assert float(p.detach().mean(1)[:, :2].abs().max()) < 1e-3


def _curved_patches(b=6, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-6e-3, 6e-3, (b, 256, 2)) + rng.uniform(-1e-3, 1e-3, (b, 1, 2))
    r = 20e-3
    z = -(r - np.sqrt(r ** 2 - (xy ** 2).sum(-1))) - 1e-3
    return np.concatenate([xy, z[..., None]], -1)


def test_gt_fitting_reaches_the_sampling_floor():
    pts = _curved_patches()
    flat = C.chamfer(C.grid_chart_points(torch.tensor(C.template() * 1e3)[None].repeat(6, 1, 1)),
                     torch.tensor(pts * 1e3)).numpy()
    v, cd = C.fit_charts(pts, steps=25)
    assert v.shape == (6, 25, 3) and np.isfinite(v).all()
    # mm²: ≈ 12.6 → ≈ 0.24; the floor is ≈ 0.21, the 256 patch points being a sparse sample (0.75 mm apart)
    assert np.all(cd < 0.05 * flat) and np.median(cd) < 0.3
    # the fitted vertices lie on the sphere cap
    r = 20e-3
    zt = -(r - np.sqrt(r ** 2 - (v[..., :2] ** 2).sum(-1))) - 1e-3
    assert np.median(np.abs(v[..., 2] - zt)) < 0.1e-3


def test_fit_charts_rejects_nothing_and_keeps_shape_for_one_point():
    v, cd = C.fit_charts(np.zeros((1, 1, 3)), steps=3)
    assert v.shape == (1, 25, 3) and np.isfinite(v).all() and np.isfinite(cd).all()


# --- TouchCNN ----------------------------------------------------------------------------------------

def test_touchcnn_shapes_and_bad_input():
    from t2s_train.errors import ConfigError
    from t2s_train.models.touchcnn import TouchCNN, get_preset

    m = TouchCNN(get_preset("tiny"))
    out = m(torch.rand(2, 3, 121, 121))
    assert out.shape == (2, 25, 3) and float(out.abs().max()) == 0  # zero-initialised head: flat template
    with pytest.raises(ConfigError, match="121"):
        m(torch.rand(2, 3, 64, 64))
    with pytest.raises(ConfigError, match="unknown TouchCNN config"):
        get_preset("huge")


def test_paper_touchcnn_is_activevts_architecture():
    """The paper preset = ActiveVT's touch-chart CNN (pterotactyl/reconstruction/touch/model.py): six blocks
    of three 5×5 convs, the first of stride 2, widths 16, 32, 32, 64, 128, 128, the last conv without
    BN/ReLU, the 128 × 2 × 2 map flattened to 512, MLP 512 → 256 → 128 → 75."""
    from torch import nn

    from t2s_train.models.touchcnn import TouchCNN, get_preset

    m = TouchCNN(get_preset("paper"))
    convs = [x for x in m.encoder if isinstance(x, nn.Conv2d)]
    want, c_in = [], 3
    for c in (16, 32, 32, 64, 128, 128):
        want += [((c, c_in, 5, 5), 2), ((c, c, 5, 5), 1), ((c, c, 5, 5), 1)]
        c_in = c
    assert [(tuple(x.weight.shape), x.stride[0]) for x in convs] == want
    assert sum(isinstance(x, nn.BatchNorm2d) for x in m.encoder) == 17  # all but after the last conv
    assert isinstance(m.encoder[-1], nn.Flatten) and m.encoder[-2] is convs[-1]
    lin = [x for x in (*m.head, m.out) if isinstance(x, nn.Linear)]
    assert [tuple(x.weight.shape) for x in lin] == [(256, 512), (128, 256), (75, 128)]
    feats = m.encoder(torch.rand(2, 3, 121, 121))
    assert feats.shape == (2, 512)
    assert m(torch.rand(2, 3, 121, 121)).shape == (2, 25, 3)


def test_training_steps_reduce_the_loss():
    from t2s_train.models.touchcnn import TouchCNN, get_preset
    from t2s_train.recipes.touchcnn import chart_chamfer_mm2

    torch.manual_seed(0)
    pts = torch.tensor(_curved_patches(8, seed=3), dtype=torch.float32) + torch.tensor([3e-3, 3e-3, 0])
    img = torch.rand(8, 3, 121, 121)
    pts, img = pts[:4], img[:4]
    m = TouchCNN(get_preset("tiny"))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    losses = []
    for s in range(10):
        cd = chart_chamfer_mm2(m(img), pts, 300, torch.Generator().manual_seed(s))
        losses.append(float(cd.mean()))
        opt.zero_grad()
        cd.mean().backward()
        opt.step()
    assert losses[-1] < 0.7 * losses[0]


# --- the stage on a real store -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def touch_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("charts") / "demo.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=path, data=DatasetConfig(limit=N)), LOCAL).ok == N
    assert run_touch(TouchConfig(store=path, mode="grasp", patch_points=64), LOCAL).ok == N
    return path


@pytest.fixture(scope="module")
def touch_run(touch_store, tmp_path_factory):
    from t2s_train.recipes.touchcnn import TouchTrainConfig, run

    out = tmp_path_factory.mktemp("runs") / "touchcnn"
    cfg = TouchTrainConfig.for_preset("tiny", touch_store, out, steps=2, batch_size=4, chart_samples=200,
                                      device="cpu", ckpt_every=1, val_every=2, threads=1)
    res = run(cfg)
    assert res.step == 2 and (out / "config.json").is_file() and (out / "metrics.csv").is_file()
    assert (out / "step-000000001.ckpt").is_file() and res.checkpoint.name == "step-000000002.ckpt"
    return out, cfg


def test_touch_rows_render_on_demand_the_images_of_the_whole_object(touch_store):
    """TouchSet keeps the stored depth and renders only the rows asked for: the images equal those of
    tactile_images over each whole object, picked in the set's (object, action, finger) order, however
    the rows are asked for (one, a slice, shuffled indices across objects) and with a one-object cache."""
    from t2s_data.store import open_store
    from t2s_data.tactile import tactile_images
    from t2s_train.recipes.touchcnn import load_touches

    g = open_store(touch_store, "r")
    ts = load_touches(touch_store, "all", cache_objects=1)
    status = g["touch/grasp/status"]
    objs = sorted(set(ts.where[:, 0].tolist()))
    assert len(objs) >= 2
    ref = np.concatenate([tactile_images(g, "grasp", o, np.asarray(status[o]) == 2) for o in objs])
    assert ref.shape == (len(ts), 3, 121, 121) and ref.std() > 0
    np.testing.assert_array_equal(ts.images[3], ref[3])
    np.testing.assert_array_equal(ts.images[2:9], ref[2:9])
    perm = np.random.default_rng(0).permutation(len(ts))[:24]
    np.testing.assert_array_equal(ts.images[perm], ref[perm])
    assert ts.points[perm].shape == (24, *ts.points[0].shape)


def test_recipe_resumes(touch_run):
    from dataclasses import replace

    from t2s_train.recipes.touchcnn import run

    out, cfg = touch_run
    res = run(replace(cfg, steps=3))
    assert res.resumed_from == 2 and res.step == 3 and (out / "step-000000003.ckpt").is_file()
    assert res.preview is not None and res.preview.is_file()
    from t2s_train.models.touchcnn import TouchCNN
    from t2s_train.runs import TouchCNNRun, load_run

    r = load_run(out)
    assert type(r) is TouchCNNRun and isinstance(r.model, TouchCNN) and r.step == 3


def test_charts_stage_checkpoint_and_nan(touch_store, touch_run, monkeypatch):
    from t2s_train.stages import charts as S

    out, _ = touch_run
    res = S.run(S.ChartsConfig(store=touch_store, checkpoint=out, device="cpu", threads=1), LOCAL)
    assert res.ok == N and res.failed == 0
    g = zarr.open_group(str(touch_store), mode="r")
    ch, st = g["charts"][:], g["touch/grasp/status"][:]
    assert ch.shape == (N, 50, 4, 25, 4) and ch.dtype == np.float32
    np.testing.assert_array_equal(ch[..., 3], np.broadcast_to(st[..., None], ch.shape[:-1]))
    one = st == 1
    np.testing.assert_allclose(ch[one][..., :3], np.broadcast_to(g["touch/grasp/sensor_pos"][:][one][:, None], (one.sum(), 25, 3)))
    assert np.all(ch[st == 0] == 0)
    assert len(g["charts"].attrs["checkpoint_sha256"]) == 64 and g["charts"].attrs["model_config"]["n_verts"] == 25
    # a NaN prediction fails its object, not the run
    real = S.predict_offsets
    monkeypatch.setattr(S, "predict_offsets", lambda m, x, batch=256: real(m, x) * np.nan)
    res = S.run(S.ChartsConfig(store=touch_store, checkpoint=out, device="cpu", batch_size=1, threads=1), ExecConfig(
        workers=1, progress=False, force=True))
    assert res.failed == N and "non-finite" in res.failures[0]["error"]


def test_gt_charts_lie_on_the_surface(touch_store):
    from t2s_train.stages import charts as S

    res = S.run(S.ChartsConfig(store=touch_store, source="ground-truth", device="cpu", fit_steps=5, threads=1), LOCAL)
    assert res.ok == N
    g = zarr.open_group(str(touch_store), mode="r")
    voxel = float(g["sdf"].attrs["voxel_size"])
    for i in range(N):
        ch = g["charts_gt"][i]
        v = ch[ch[..., 0, 3] == 2][..., :3].reshape(-1, 3)
        assert len(v) > 100
        d = np.abs(S.sdf_at(g["sdf"][i], dict(g["sdf"].attrs), v))
        assert np.median(d) < voxel, (i, np.median(d) / voxel)
    # points variant: 25 raw contact points per touch, also on the surface
    assert S.run(S.ChartsConfig(store=touch_store, source="points"), LOCAL).ok == N
    g = zarr.open_group(str(touch_store), mode="r")  # reopened: a handle keeps the consolidated metadata it opened
    p = g["charts_points"][0]
    v = p[p[..., 0, 3] == 2][..., :3].reshape(-1, 3)
    assert np.median(np.abs(S.sdf_at(g["sdf"][0], dict(g["sdf"].attrs), v))) < voxel


def test_bad_inputs(touch_store, touch_run, tmp_path):
    from t2s_train.stages import charts as S
    from t2s_train.checkpoint import load_checkpoint, save_checkpoint

    bare = tmp_path / "bare.zarr"
    assert run_sdf(SdfConfig(dataset="demo", store=bare, data=DatasetConfig(limit=1)), LOCAL).ok == 1
    with pytest.raises(StoreError, match="render-touch"):
        S.run(S.ChartsConfig(store=bare, source="points"), LOCAL)
    out, _ = touch_run
    payload = load_checkpoint(out)
    other = dict(payload, model_name="vqvae")
    save_checkpoint(tmp_path / "vq.ckpt", other)
    with pytest.raises(CheckpointError, match="not TouchCNN"):
        S.run(S.ChartsConfig(store=touch_store, checkpoint=tmp_path / "vq.ckpt"), LOCAL)
    bigger = dict(payload, chart={"grid": 7, "n_verts": 49, "spacing_m": 3e-3})
    save_checkpoint(tmp_path / "g7.ckpt", bigger)
    with pytest.raises(CheckpointError, match="charts"):
        S.run(S.ChartsConfig(store=touch_store, checkpoint=tmp_path / "g7.ckpt"), LOCAL)
    with pytest.raises(Exception, match="exactly one"):
        S.ChartsConfig(store=touch_store).validate()


def test_recipe_one_rank_ddp_path_equals_the_plain_run(touch_store, tmp_path, request):
    """TouchCNN under torchrun with one process (gloo): the same weights as a plain run."""
    import torch

    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.touchcnn import TouchTrainConfig, run

    def cfg(out):
        return TouchTrainConfig.for_preset("tiny", touch_store, out, steps=2, batch_size=4, chart_samples=200,
                                           device="cpu", ckpt_every=2, val_every=2, threads=1)

    run(cfg(tmp_path / "plain"))
    request.getfixturevalue("torchrun_one_rank")  # after the plain run: from here on, torchrun's environment
    run(cfg(tmp_path / "ddp"))
    a, b = (load_checkpoint(tmp_path / x / "step-000000002.ckpt")["model"] for x in ("plain", "ddp"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)


def test_validation_subset_takes_whole_objects_spread_over_the_split():
    """``val_touches``: about n touches from objects spread over the split, each object whole."""
    from t2s_train.recipes.touchcnn import TouchSet, subset_objects

    rng = np.random.default_rng(0)
    rows = [np.stack([np.full(k, o), np.arange(k), np.zeros(k, int)], 1) for o, k in
            zip(range(0, 300, 2), rng.integers(150, 200, 150))]
    full = TouchSet(None, "grasp", np.concatenate(rows).astype(np.int64))
    sub = subset_objects(full, 2000)
    objs, counts = np.unique(sub.where[:, 0], return_counts=True)
    whole = dict(zip(*np.unique(full.where[:, 0], return_counts=True)))
    assert all(whole[o] == c for o, c in zip(objs, counts))  # whole objects
    assert 1500 <= len(sub) <= 2600 and objs[0] == 0 and objs[-1] == 298  # ≈ n, first to last object
    assert (np.diff(sub.where[:, 0]) >= 0).all()  # the original order
    assert len(subset_objects(full, 10 ** 9)) == len(full)


def test_batchnorm_recalibration_gives_eval_mode_the_data_statistics():
    """Precise BN (``recalibrate_batchnorm``): with stale running statistics eval-mode charts are far from
    the batch-statistics ones; re-estimated on the same images they agree (the unbiased variance of
    ≥ 192 values per channel: within 1 %), and the weights and the train / eval mode are unchanged."""
    from t2s_train.models.touchcnn import TouchCNN, get_preset
    from t2s_train.recipes.touchcnn import recalibrate_batchnorm, to_input

    torch.manual_seed(0)
    m = TouchCNN(get_preset("tiny"))
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.3)
    imgs = np.random.default_rng(0).integers(0, 256, (48, 3, 121, 121), dtype=np.uint8)
    x = to_input(imgs, "cpu")
    with torch.no_grad():
        ref = m.train()(x)
        bns = [b for b in m.modules() if isinstance(b, torch.nn.BatchNorm2d)]
        for b in bns:
            b.running_mean.fill_(3.0)
            b.running_var.fill_(40.0)
        stale = m.eval()(x)
    weights = {k: v.clone() for k, v in m.state_dict().items() if "running" not in k and "num_batches" not in k}

    class Touches:
        images = imgs

        def __len__(self):
            return len(imgs)

    recalibrate_batchnorm(m, Touches(), "cpu", batches=1, batch_size=48, seed=0)
    assert not m.training and all(b.momentum == 0.1 for b in bns)
    with torch.no_grad():
        good = m(x)
    scale = float(ref.abs().mean())
    assert float((stale - ref).abs().mean()) > 0.3 * scale
    assert float((good - ref).abs().mean()) < 0.01 * scale, (float((good - ref).abs().mean()), scale)
    assert all(torch.equal(v, m.state_dict()[k]) for k, v in weights.items())
