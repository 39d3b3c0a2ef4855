"""t2s_data.api and t2s_train.datasets against direct zarr reads of a real store (3 demo meshes, real pybullet)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from t2s_data import api
from t2s_data.datasets.base import DatasetConfig
from t2s_data.errors import ConfigError, StoreError
from t2s_data.runner import ExecConfig

INLINE = ExecConfig(workers=1, progress=False)


@pytest.fixture(scope="module")
def store(tmp_path_factory, one_thread_module) -> Path:
    """sdf + grasps + views + charts (drawn contact points) + latents of a 1-step VQ-VAE."""
    from t2s_data.stages import sdf, touch, view
    from t2s_train.recipes import vqvae
    from t2s_train.stages import charts, encode

    work = tmp_path_factory.mktemp("api")
    path = work / "s.zarr"
    assert sdf.run(sdf.SdfConfig("demo", path, DatasetConfig(limit=3)), INLINE).ok == 3
    touch.run(touch.TouchConfig(path, mode="grasp"), INLINE)
    touch.run(touch.TouchConfig(path, mode="poke", pokes=4), INLINE)
    view.run(view.ViewConfig(path, size=32), INLINE)
    charts.run(charts.ChartsConfig(path, source="points", device="cpu"), INLINE)
    vqvae.run(vqvae.TrainConfig.for_preset("tiny", path, work / "vq", steps=1, device="cpu", preview_objects=0))
    encode.run(encode.EncodeConfig(path, work / "vq", device="cpu"), INLINE)
    return path


def test_store_readers_return_the_stored_values(store):
    g = zarr.open_group(str(store), mode="r")
    s = api.open_store(str(store))
    assert s.ids == [str(x) for x in g["ids"][:]] and len(s) == 3 and s.kind == "data"
    assert set(s.stages) >= {"sdf", "touch-grasp", "view", "charts-points", "encode"}
    for i, oid in enumerate(s.ids):
        t = s.sdf(oid)
        np.testing.assert_array_equal(t.values, g["sdf"][i])
        np.testing.assert_array_equal(t.grid_origin, g["sdf"].attrs["grid_origin"])
        assert t.voxel_size == g["sdf"].attrs["voxel_size"] == 2 / 63 and t.truncation == 0.2
        # coordinates: voxel (i, j, k) at origin + (i, j, k) * voxel (docs/conventions.md)
        np.testing.assert_allclose(t.coordinates()[5, 7, 9], np.array([-1, -1, -1]) + np.array([5, 7, 9]) * 2 / 63)
        assert len(t.inside()) == int((g["sdf"][i] < 0).sum())
        f = s.frames(i)
        np.testing.assert_array_equal(f.norm_center, g["norm_center"][i])
        assert f.sim_scale == g["sim_scale"][i] and f.norm_scale == g["norm_scale"][i]
        tc = s.touches(oid)
        for name in ("status", "sensor_pos", "sensor_rot", "points", "points_count", "hand_pos", "hand_rot",
                     "joint_angles"):
            np.testing.assert_array_equal(getattr(tc, name), g[f"touch/grasp/{name}"][i], err_msg=name)
        np.testing.assert_allclose(tc.depth, g["touch/grasp/depth"][i] * 1e-6, rtol=1e-12)
        pk = s.touches(oid, mode="poke")
        assert pk.status.shape == (4, 1) and pk.hand_pos is None
        for name in ("status", "sensor_pos", "sensor_rot", "points", "points_count", "direction", "travel"):
            np.testing.assert_array_equal(getattr(pk, name), g[f"touch/poke/{name}"][i], err_msg=name)
        ch = s.charts(oid, source="points")
        np.testing.assert_array_equal(ch.raw, g["charts_points"][i])
        np.testing.assert_array_equal(ch.status, g["touch/grasp/status"][i])
        lat = s.latents(oid)
        np.testing.assert_array_equal(lat.latent, g["latent"][i])
        np.testing.assert_array_equal(lat.codes, g["latent_codes"][i])
        np.testing.assert_array_equal(s.view(oid).rgb, g["view/rgb"][i])
    # tactile images: the gel model on the stored depth, as t2s-data show draws them
    from t2s_data.tactile import tactile_images

    tc = s.touches(1)
    np.testing.assert_array_equal(np.moveaxis(tc.tactile(), -1, 2).reshape(-1, 3, 121, 121),
                                  tactile_images(g, "grasp", 1))
    pts = tc.contact_points([2, 5])
    want = np.concatenate([g["touch/grasp/points"][1][a][g["touch/grasp/status"][1][a] == 2] for a in (2, 5)])
    np.testing.assert_array_equal(pts, want.reshape(-1, 3))


def test_frames_are_the_stored_transforms(store):
    from t2s_data.stages.touch import sim_to_canonical

    s = api.open_store(store)
    f = s.frames("procedural/torus")
    p = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(f.canonical_to_source(f.source_to_canonical(p)), p, atol=1e-12)
    np.testing.assert_allclose(f.sim_to_canonical(p), sim_to_canonical(p, f.norm_center, f.norm_scale, f.sim_center,
                                                                       f.sim_scale), atol=1e-12)
    np.testing.assert_allclose(f.canonical_to_sim(f.sim_to_canonical(p)), p, atol=1e-12)
    # the unit-cube preset: longest half-extent 0.9 canonical; the simulator: longest side 1/3.1 m
    v, _ = s.sdf("procedural/torus").mesh()
    assert np.ptp(v, axis=0).max() == pytest.approx(1.8, abs=0.02)
    assert np.ptp(f.canonical_to_sim(v), axis=0).max() == pytest.approx(1 / 3.1, abs=0.004)


def test_readers_refuse_what_is_not_there(store):
    s = api.open_store(store)
    with pytest.raises(StoreError, match="no object 'nope'"):
        s.sdf("nope")
    with pytest.raises(StoreError, match="t2s-data charts"):
        s.charts(0)  # TouchCNN charts were never computed
    with pytest.raises(StoreError, match="--ground-truth"):
        s.charts(0, source="ground-truth")
    with pytest.raises(ConfigError, match="grasp or poke"):
        s.touches(0, mode="press")
    with pytest.raises(StoreError, match="out of range"):
        s.sdf(3)
    with pytest.raises(StoreError, match="not a t2s store"):
        api.open_store(store.parent / "missing.zarr")


def test_simulate_grasp_gives_the_stage_touches(store):
    """Action 0 is the first grasp of a fresh pybullet client, in the stage as here: bit-identical. Later
    actions alone: the hand's placement (geometry only) is identical, the closing within the solver's
    carried-over state (measured here: poses within 2e-3 canonical units, same statuses)."""
    from t2s_data.meshio import load_record
    from t2s_data.stages.touch import _record

    g = zarr.open_group(str(store), mode="r")
    i = 1  # procedural/box
    V, F, _ = load_record(_record(g, i))
    oid = str(g["ids"][i])
    first = api.simulate_grasp((V, F), 0, object_id=oid).touches
    for name in ("status", "sensor_pos", "sensor_rot", "points", "points_count", "hand_pos", "hand_rot",
                 "joint_angles"):
        np.testing.assert_array_equal(getattr(first, name)[0], g[f"touch/grasp/{name}"][i][0], err_msg=name)
    np.testing.assert_array_equal(first.depth[0], g["touch/grasp/depth"][i][0] * 1e-6)

    import trimesh

    res = api.simulate_grasp(trimesh.Trimesh(V, F, process=False), [3, 20], object_id=oid)
    tc = res.touches
    assert tc.actions.tolist() == [3, 20]
    np.testing.assert_array_equal(tc.status, g["touch/grasp/status"][i][[3, 20]])
    np.testing.assert_array_equal(tc.points_count, g["touch/grasp/points_count"][i][[3, 20]])
    np.testing.assert_array_equal(tc.hand_pos, g["touch/grasp/hand_pos"][i][[3, 20]])
    np.testing.assert_array_equal(tc.hand_rot, g["touch/grasp/hand_rot"][i][[3, 20]])
    np.testing.assert_allclose(tc.sensor_pos, g["touch/grasp/sensor_pos"][i][[3, 20]], atol=2e-3)
    np.testing.assert_allclose(tc.sensor_rot, g["touch/grasp/sensor_rot"][i][[3, 20]], atol=5e-3)
    np.testing.assert_allclose(tc.depth, g["touch/grasp/depth"][i][[3, 20]] * 1e-6, atol=5e-4)
    np.testing.assert_allclose(res.frames.norm_scale, g["norm_scale"][i], rtol=1e-12)
    np.testing.assert_allclose(res.frames.sim_center, g["sim_center"][i], atol=1e-12)
    with pytest.raises(ConfigError, match=r"actions must be in \[0, 49\]"):
        api.simulate_grasp((V, F), [50])


def test_map_datasets_match_zarr(store):
    import torch

    from t2s_train.datasets import ChartDataset, LatentDataset, TSDFDataset, ViewDataset

    g = zarr.open_group(str(store), mode="r")
    ids = [str(x) for x in g["ids"][:]]
    ds = TSDFDataset(store)
    assert len(ds) == 3 and ds.voxel_size == 2 / 63 and ds.truncation == 0.2
    for k in range(3):
        it = ds[k]
        assert it["id"] == ids[it["index"]] and it["sdf"].dtype == torch.float32
        np.testing.assert_array_equal(it["sdf"][0].numpy(), g["sdf"][it["index"]])
    cd = ChartDataset(store, source="points")
    it = cd[2]
    np.testing.assert_array_equal(it["charts"].numpy(), g["charts_points"][2])
    np.testing.assert_array_equal(it["status"].numpy(), g["touch/grasp/status"][2])
    ld = LatentDataset(store, sources=())
    it = ld[1]
    np.testing.assert_array_equal(it["latent"].numpy(), g["latent"][1])
    np.testing.assert_array_equal(it["codes"].numpy(), g["latent_codes"][1])
    assert it["id"] == ids[1] and it["codes"].dtype == torch.int32
    vd = ViewDataset(store)
    np.testing.assert_array_equal(vd[0]["rgb"].numpy(), g["view/rgb"][0])
    assert len(TSDFDataset(store, split="test")) == 0  # demo objects 0-2 are all train
    with pytest.raises(StoreError, match="t2s-data charts"):
        ChartDataset(store)  # no TouchCNN charts in this store


def test_touch_stream_values_and_each_pair_once_across_workers(store):
    import torch
    from torch.utils.data import DataLoader

    from t2s_data.sensor import tactile_rgb
    from t2s_train.datasets import TouchDataset

    g = zarr.open_group(str(store), mode="r")
    stream = TouchDataset(store, tactile=True)
    assert len(stream) == 150
    got = {}
    for b in DataLoader(stream, batch_size=None, num_workers=2):
        key = (int(b["index"]), int(b["action"]))
        assert key not in got, key
        got[key] = b
    assert sorted(got) == [(j, a) for j in range(3) for a in range(50)]
    for (j, a) in [(0, 0), (1, 17), (2, 49)]:
        b = got[(j, a)]
        for name in ("status", "sensor_pos", "sensor_rot", "points", "points_count"):
            np.testing.assert_array_equal(b[name].numpy(), g[f"touch/grasp/{name}"][j][a], err_msg=name)
        depth = g["touch/grasp/depth"][j][a] * 1e-6
        np.testing.assert_allclose(b["depth"].numpy(), depth, rtol=1e-6)
        np.testing.assert_array_equal(b["tactile"].numpy(), tactile_rgb(depth))
        assert b["id"] == str(g["ids"][j]) and b["tactile"].dtype == torch.uint8
    pokes = [(int(b["index"]), int(b["action"])) for b in DataLoader(TouchDataset(store, mode="poke"), batch_size=None,
                                                                      num_workers=2)]
    assert sorted(pokes) == [(j, p) for j in range(3) for p in range(4)]
    # a subset of actions, only pairs with a touch, shuffled, over two workers
    sub = TouchDataset(store, actions=[0, 10, 20, 30, 40], valid_only=True, shuffle=True, seed=3)
    keys = [(int(b["index"]), int(b["action"])) for b in DataLoader(sub, batch_size=None, num_workers=2)]
    st = g["touch/grasp/status"][:]
    want = {(j, a) for j in range(3) for a in (0, 10, 20, 30, 40) if (st[j, a] == 2).any()}
    assert len(keys) == len(set(keys)) and set(keys) == want and want
    def one_pass():
        return [(int(b["index"]), int(b["action"])) for b in DataLoader(sub, batch_size=None, num_workers=0)]

    first = one_pass()
    assert one_pass() == first  # the order follows (seed, epoch) only
    sub.set_epoch(1)
    again = one_pass()
    assert set(again) == want and again != first  # another epoch, another order


def test_a_reconstruction_store_reads_its_tsdfs(tmp_path):
    """The minimal reconstruction store of docs/stores.md: ids, sdf on its own grid, status/reconstruct."""
    path = tmp_path / "recon.zarr"
    root = zarr.open_group(str(path), mode="w")
    root.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "gt_store": "gt.zarr"})
    root.create_array("ids", shape=(2,), dtype=str, chunks=(2,), fill_value="")[:] = np.asarray(["a/1", "b/2"], object)
    x = np.linspace(-1, 1, 16)
    field = np.linalg.norm(np.stack(np.meshgrid(x, x, x, indexing="ij"), -1), axis=-1) - 0.5
    sdf = root.create_array("sdf", shape=(2, 16, 16, 16), dtype="float32", chunks=(1, 16, 16, 16))
    sdf[0], sdf[1] = field, np.ones((16, 16, 16))
    sdf.attrs.update({"grid_origin": [-1.0, -1.0, -1.0], "voxel_size": 2 / 15})
    root.create_array("status/reconstruct", shape=(2,), dtype="uint8", chunks=(2,))[:] = [1, 2]
    root.create_array("errors/reconstruct", shape=(2,), dtype=str, chunks=(2,), fill_value="")[:] = \
        np.asarray(["", "empty mesh"], object)
    s = api.open_store(path)
    assert s.kind == "reconstruction" and s.ids == ["a/1", "b/2"]
    t = s.sdf("a/1")
    np.testing.assert_allclose(t.values, field.astype(np.float32))
    assert t.resolution == 16 and t.voxel_size == 2 / 15 and t.truncation is None
    v, _ = t.mesh()
    assert np.linalg.norm(v, axis=1).mean() == pytest.approx(0.5, abs=0.02)
    with pytest.raises(StoreError, match="empty mesh"):
        s.sdf("b/2")
    with pytest.raises(StoreError, match="gt_store"):
        s.frames("a/1")


def test_a_store_url_reads_like_its_folder(store):
    by_url = api.open_store(store.resolve().as_uri())  # file:///…/s.zarr through fsspec
    by_path = api.open_store(store)
    assert by_url.ids == by_path.ids and isinstance(by_url.location, str)
    np.testing.assert_array_equal(by_url.sdf(2).values, by_path.sdf(2).values)
    np.testing.assert_array_equal(by_url.touches(2).depth, by_path.touches(2).depth)
