"""Issue 7: grasps simulated on the fly for objects the store has no grasps for (t2s_train/policy/simulate.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_reconstruct import MICRO_UNET

N = 3  # demo objects: sphere, box, torus
R = 16


pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A real demo store (16³ T-SDFs, pybullet grasps, TouchCNN charts, micro-VQ-VAE latents) + a micro T diffusion."""
    from t2s_data.datasets import DatasetConfig
    from t2s_data.runner import ExecConfig
    from t2s_train.stages.charts import ChartsConfig, run as run_charts
    from t2s_data.stages.sdf import SdfConfig, run as run_sdf
    from t2s_data.stages.touch import TouchConfig, run as run_touch
    from t2s_data.store import OK, ensure_stage_arrays, open_store
    from t2s_train.checkpoint import save_checkpoint, sha256_file
    from t2s_train.runs import load_run
    from t2s_train.models.vqvae import VQVAE, get_preset
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run as run_diff
    from t2s_train.recipes.touchcnn import TouchTrainConfig, run as run_tcnn

    d = tmp_path_factory.mktemp("simulate")
    store = d / "demo.zarr"
    local = ExecConfig(workers=1, progress=False)
    assert run_sdf(SdfConfig(dataset="demo", store=store, data=DatasetConfig(limit=N), resolution=R), local).ok == N
    assert run_touch(TouchConfig(store=store, mode="grasp"), local).ok == N
    run_tcnn(TouchTrainConfig.for_preset("tiny", store, d / "tcnn", steps=1, batch_size=4, chart_samples=100,
                                         device="cpu", ckpt_every=1, val_every=1, threads=1))
    assert run_charts(ChartsConfig(store=store, checkpoint=d / "tcnn", device="cpu"), local).ok == N
    g = open_store(store, "r+")
    torch.manual_seed(0)
    ck = d / "vq" / "step-000000001.ckpt"
    ck.parent.mkdir()
    cfg = get_preset("tiny", resolution=R, ch_mult=(1, 2), n_embed=64)
    save_checkpoint(ck, {"model_name": "vqvae", "model_config": cfg.to_dict(), "model": VQVAE(cfg).state_dict()})
    with torch.no_grad():
        lat = load_run(ck, kind="vqvae").model.encode(torch.from_numpy(np.asarray(g["sdf"][:], np.float32))[:, None]).numpy()
    la = g.create_array("latent", shape=lat.shape, dtype="float32", chunks=(1,) + lat.shape[1:])
    la[:] = lat
    la.attrs.update({"checkpoint_sha256": sha256_file(ck), "checkpoint": str(ck)})
    ensure_stage_arrays(g, "encode", N)
    g["status/encode"][:] = OK
    g["split"][:] = np.asarray(["train", "train", "test"], dtype=object)
    run_diff(DiffusionTrainConfig.for_preset("tiny", store, d / "diff", d / "vq", mode="T", steps=2, batch_size=2,
                                             ckpt_every=2, device="cpu", max_grasps=3, unet=MICRO_UNET,
                                             touch={"width": 4}))
    return {"dir": d, "store": store, "diff": d / "diff", "tcnn": d / "tcnn"}


def test_on_the_fly_grasps_equal_the_rendered_ones(world):
    from t2s_data.store import open_store
    from t2s_train.policy.simulate import SimulateConfig, simulate_grasps

    g = open_store(world["store"], "r")
    s = simulate_grasps(g, 2, SimulateConfig(touch_cnn=world["tcnn"]))
    assert np.array_equal(s.status, g["touch/grasp/status"][2])
    assert np.array_equal(s.points, g["touch/grasp/points"][2])
    assert np.array_equal(s.charts, g["charts"][2])
    assert (s.status == 2).sum() > 10  # the torus is really touched
    # the store's charts checkpoint is the default chart source
    assert np.array_equal(simulate_grasps(g, 2, SimulateConfig()).charts, s.charts)


def test_reconstructor_simulates_objects_without_stored_grasps(world, tmp_path):
    import shutil

    from t2s_data.store import FAILED, open_store
    from t2s_train.errors import ConfigError, StoreError
    from t2s_train.policy.env import ReconSettings, Reconstructor, key_of
    from t2s_train.policy.simulate import SimulateConfig

    settings = ReconSettings(sample_steps=2, loss_draws=2, points=200)
    ref = Reconstructor(world["store"], world["diff"], settings, device="cpu")
    rows = [key_of(2, (0, 7, 20)), key_of(2, (3,))]
    want_z, want_loss = ref.latents(rows), ref.losses(rows)
    want_cd = ref.cds(rows)

    store = tmp_path / "partial.zarr"  # object 2 (test split) lost its charts
    shutil.copytree(world["store"], store)
    g = open_store(store, "r+")
    g["status/charts"][2] = FAILED
    plain = Reconstructor(store, world["diff"], settings, device="cpu")
    assert plain.objects("test").tolist() == []
    with pytest.raises(StoreError, match="--simulate-missing"):
        plain.check_object(2)
    sim = Reconstructor(store, world["diff"], settings, device="cpu", simulate=SimulateConfig(touch_cnn=world["tcnn"]))
    assert sim.objects("test").tolist() == [2]
    z, loss, cd = sim.latents(rows), sim.losses(rows), sim.cds(rows)
    assert sim.counts["simulated"] == 1  # once per object, cached
    for a, b in zip(z, want_z):
        assert torch.equal(a, b)
    assert loss == want_loss and cd == want_cd
    assert np.array_equal(sim.touch_points(2, [0, 7]), ref.touch_points(2, [0, 7]))
    with pytest.raises(ConfigError, match="not both"):
        SimulateConfig(touch_cnn=world["tcnn"], ground_truth=True).validate()


def test_cli_flags(world, tmp_path):
    from t2s_train._cli_util import simulate_config
    from t2s_train.errors import ConfigError

    assert simulate_config(False, None, False) is None
    assert simulate_config(True, None, True) == {"touch_cnn": None, "ground_truth": True}
    with pytest.raises(ConfigError, match="--simulate-missing"):
        simulate_config(False, world["tcnn"], False)
