"""Issue 7 exploration policy: grasp environment (Eq. 5), DQN (Eq. 6), baselines, t2s-train/t2s-eval policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

# the synthetic store (6 spheres, 16³, 6 actions × 2 fingers) and micro model sizes of the reconstruction tests
from test_reconstruct import ACTIONS, MICRO_LATENT, MICRO_MOCO, MICRO_TOUCH, MICRO_UNET, N_OBJ, _make_store

BUDGET = 3  # the micro diffusion is trained with max_grasps 3
FAST = {"sample_steps": 3, "loss_draws": 2, "points": 300, "batch_size": 8}


pytestmark = pytest.mark.usefixtures("one_thread_module")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig, run as run_cl
    from t2s_train.recipes.diffusion import DiffusionTrainConfig, run as run_diff

    d = tmp_path_factory.mktemp("policy")
    store = _make_store(d / "s.zarr", d / "vq")
    run_diff(DiffusionTrainConfig.for_preset("tiny", store, d / "diff", d / "vq", mode="T", steps=4, batch_size=2,
                                             ckpt_every=4, device="cpu", max_grasps=BUDGET, unet=MICRO_UNET,
                                             touch={"width": 4}))
    run_cl(ContrastiveTrainConfig.for_preset("tiny", store, d / "cl", d / "vq", steps=4, batch_size=4, ckpt_every=4,
                                             val_every=4, device="cpu", max_grasps=BUDGET, touch=MICRO_TOUCH,
                                             latent=MICRO_LATENT, moco=MICRO_MOCO))
    return {"dir": d, "store": store, "vq": d / "vq", "diff": d / "diff", "cl": d / "cl"}


def _recon(env, **kw):
    from t2s_train.policy.env import ReconSettings, Reconstructor

    s = ReconSettings.from_dict({**FAST, **kw.pop("settings", {})})
    return Reconstructor(env["store"], env["diff"], s, contrastive=kw.pop("contrastive", env["cl"]), device="cpu",
                         **kw)


# ------------------------------------------------------------------------------------------ equations
def test_table_error_is_the_standard_error_of_the_mean():
    from t2s_train.policy.evaluate import sem, summarise

    # by hand: values 1, 2, 3, 4: sample variance 5/3, s.e.m. sqrt(5/3) / 2
    assert sem([1.0, 2.0, 3.0, 4.0]) == pytest.approx(np.sqrt(5 / 3) / 2, rel=1e-12)
    assert np.isnan(sem([7.0])) and sem([2.0, np.nan, 4.0]) == pytest.approx(1.0, rel=1e-12)
    rows = [{"mode": "T", "policy": "random", "cd_0": 2.0, "cd_1": c, "ratio_pct": 50.0 * c} for c in (1.0, 2.0, 3.0)]
    t = summarise(rows, ["T"], ["random"], 1)[0]
    assert t["T_ratio_pct"] == pytest.approx(100.0) and t["T_ratio_sem"] == pytest.approx(50.0 / np.sqrt(3))


def test_reward_dqn_loss_replay_and_baselines_by_hand():
    from t2s_train.policy.agents import (EpisodeState, EvenPolicy, QNetwork, ReplayBuffer, dqn_loss, epsilon_at,
                                         epsilon_greedy, masked_argmax)
    from t2s_train.policy.env import reward

    assert reward(1.0, 0.9) == 1.0 and reward(1.0, 1.0) == 1.0 and reward(0.9, 1.0) == 0.0  # Eq. 5
    q = torch.tensor([[3.0, 5.0, 4.0], [1.0, 0.0, 2.0]])
    mask = torch.tensor([[False, True, False], [False, False, True]])
    assert masked_argmax(q, mask).tolist() == [2, 0]
    # Eq. 6 on two transitions, the second terminal
    torch.manual_seed(0)
    net = QNetwork(4, 3, hidden=8, action_dim=2)
    tgt = QNetwork(4, 3, hidden=8, action_dim=2)
    b = {"f0": torch.randn(2, 4), "fn": torch.randn(2, 4), "fn_next": torch.randn(2, 4),
         "action": torch.tensor([1, 2]), "reward": torch.tensor([1.0, 0.0]), "done": torch.tensor([0.0, 1.0]),
         "mask_next": torch.tensor([[False, True, False], [True, True, True]])}
    with torch.no_grad():
        qa = net(b["f0"], b["fn"])[[0, 1], [1, 2]]
        qn = tgt(b["f0"], b["fn_next"])[0, [0, 2]].max()
        want = ((1.0 + 0.9 * qn - qa[0]) ** 2 + (0.0 - qa[1]) ** 2) / 2
    assert torch.allclose(dqn_loss(net, tgt, b, 0.9), want, atol=1e-6)
    rb = ReplayBuffer(3, 4, 3)
    for k in range(5):
        rb.add(torch.full((4,), k), torch.zeros(4), k % 3, 1.0, torch.zeros(4), np.zeros(3, bool), False)
    assert rb.size == 3 and rb.ptr == 2 and rb.data["f0"][:, 0].tolist() == [3, 4, 2]  # ring buffer
    rb2 = ReplayBuffer(3, 4, 3)
    rb2.load_state_dict(rb.state_dict())
    assert torch.equal(rb2.data["f0"], rb.data["f0"]) and rb2.ptr == 2
    assert epsilon_at(0, 1.0, 0.1, 10) == 1.0 and epsilon_at(5, 1.0, 0.1, 10) == pytest.approx(0.55)
    assert epsilon_at(50, 1.0, 0.1, 10) == 0.1
    rng = np.random.default_rng(0)
    m = np.array([True, False, True])
    assert all(epsilon_greedy(torch.tensor([9.0, 0.0, 9.0]), m, e, rng) == 1 for e in (0.0, 1.0))

    class Fake:  # the Even plan on ActiveVT's 50 actions: (0, 10, 20, 30, 40) + offset mod 50
        n_actions, ids = 50, ["x"]

    st = EpisodeState(Fake(), 0, 5, 0)
    p = EvenPolicy()
    p.start(st)
    off = p._plan[0]
    assert p._plan == [(off + k) % 50 for k in (0, 10, 20, 30, 40)]


def test_history_q_network_sees_the_tried_actions_and_eq6_uses_each_states_mask(tmp_path):
    import json

    from t2s_train.errors import ConfigError
    from t2s_train.policy.agents import QNetwork, dqn_loss
    from t2s_train.recipes.policy import PolicyTrainConfig

    torch.manual_seed(0)
    net, tgt = QNetwork(4, 5, hidden=8, action_dim=3, history=True), QNetwork(4, 5, hidden=8, action_dim=3, history=True)
    f0, fn = torch.randn(1, 4), torch.randn(1, 4)
    none, some = torch.zeros(1, 5, dtype=torch.bool), torch.tensor([[True, False, True, False, False]])
    with torch.no_grad():
        assert (net(f0, fn, none) - net(f0, fn, some)).abs().max() > 1e-3  # the state holds M
    with pytest.raises(ConfigError, match="mask"):
        net(f0, fn)
    # Eq. 6 by hand: s carries M = M' without the action taken, s' carries M'
    b = {"f0": torch.randn(2, 4), "fn": torch.randn(2, 4), "fn_next": torch.randn(2, 4),
         "action": torch.tensor([1, 3]), "reward": torch.tensor([1.0, 0.0]), "done": torch.tensor([0.0, 1.0]),
         "mask_next": torch.tensor([[True, True, False, False, False], [False, True, True, True, True]])}
    with torch.no_grad():
        m0 = torch.tensor([[True, False, False, False, False], [False, True, True, False, True]])
        qa = net(b["f0"], b["fn"], m0)[[0, 1], [1, 3]]
        qn = tgt(b["f0"], b["fn_next"], b["mask_next"])[0, [2, 3, 4]].max()
        want = ((1.0 + 0.9 * qn - qa[0]) ** 2 + (0.0 - qa[1]) ** 2) / 2
    assert torch.allclose(dqn_loss(net, tgt, b, 0.9), want, atol=1e-6)
    # round trip of the config; a run folder's config.json from before the option loads as history-free
    assert QNetwork.from_config(net.model_config()).model_config()["history"] is True
    assert QNetwork.from_config({"feature_dim": 4, "n_actions": 5, "hidden": 8, "action_dim": 3}).history is None
    cfg = PolicyTrainConfig.for_preset("tiny", tmp_path / "s.zarr", tmp_path / "d", tmp_path / "run")
    assert cfg.history is True
    old = {k: v for k, v in cfg.to_dict().items() if k != "history"}
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert PolicyTrainConfig.load(tmp_path).history is False

# ------------------------------------------------------------------------------------------ environment
def test_env_state_mask_reward_and_shared_noise(env, tmp_path):
    from t2s_train.errors import ConfigError, StoreError
    from t2s_train.policy.env import GraspEnv, reward

    r = _recon(env)
    assert r.n_actions == ACTIONS and r.feature_dim == MICRO_LATENT["dim"] and r.units == "l2"
    e = GraspEnv(r, BUDGET)
    obs = e.reset([0, 1])
    assert obs[0].f0.shape == (MICRO_LATENT["dim"],) and torch.equal(obs[0].f0, obs[0].fn) and not obs[0].mask.any()
    obs, rew, done = e.step([2, 4])
    assert obs[0].mask.tolist() == [False, False, True, False, False, False] and not done
    assert rew[0] == reward(r.losses([(0, ())])[0], r.losses([(0, (2,))])[0]) and set(rew) <= {0.0, 1.0}
    with pytest.raises(ConfigError, match="already tried"):
        e.step([2, 0])
    obs, _, _ = e.step([5, 0])
    obs, _, done = e.step([1, 3])
    assert done and obs[1].actions == (4, 0, 3)
    # a set has one reconstruction whatever the order; every set of an object starts from the same x_T
    z1, z2 = r.latents([(0, (5, 2)), (0, (2, 5))])
    assert torch.equal(z1, z2)
    n = r.counts["samples"]
    r.latents([(0, (2, 5))])
    assert r.counts["samples"] == n  # cached
    alone = _recon(env, settings={"batch_size": 1})
    assert torch.allclose(alone.latents([(0, (2, 5))])[0], z1, atol=1e-4)  # batching changes float rounding only
    # the condition differs, the noise does not: with zero guidance weight the sets would coincide
    flat = _recon(env, settings={"guidance": 0.0})
    za, zb = flat.latents([(0, (1,)), (0, (3,))])
    assert torch.allclose(za, zb, atol=1e-5)
    with pytest.raises(ConfigError, match="at most 3"):
        GraspEnv(r, 4)
    # the paper's training state: the target's latent noised to start_t and denoised (the less noise, the closer)
    import zarr

    z0 = torch.from_numpy(np.asarray(zarr.open_group(str(env["store"]), mode="r")["latent"][0]))
    dist = {t: float((_recon(env, settings={"start": "target", "start_t": t, "sample_steps": 10}).latents([(0, (2,))])[0]
                      - z0).norm())
            for t in (100, 999)}
    far = float((_recon(env, settings={"sample_steps": 10}).latents([(0, (2,))])[0] - z0).norm())  # from noise
    assert dist[100] < 0.5 * dist[999] and dist[100] < 0.5 * far, (dist, far)
    with pytest.raises(ConfigError, match="start"):
        _recon(env, settings={"start": "prior"})
    nocharts = _make_store(tmp_path / "nc.zarr", env["vq"], charts=False)
    with pytest.raises(StoreError, match="--simulate-missing"):
        _recon({**env, "store": nocharts})


def test_oracle_is_the_per_step_lower_bound_and_beats_baselines_at_one_grasp(env):
    from t2s_train.policy.agents import OraclePolicy, make_policies, rollout

    r = _recon(env, contrastive=None)
    check = _recon(env, contrastive=None, settings={"batch_size": 1})  # recomputed without the shared cache
    for i in range(3):
        acts = rollout(OraclePolicy(), r, i, BUDGET, 0)
        assert len(set(acts)) == BUDGET
        for n in range(BUDGET):
            prev = tuple(acts[:n])
            cands = [a for a in range(ACTIONS) if a not in prev]
            cd = check.cds([(i, prev + (a,)) for a in cands])
            chosen = cd[cands.index(acts[n])]
            assert chosen <= min(cd) + 1e-6 * max(1.0, abs(min(cd))), (i, n, chosen, cd)
        first = {p.name: rollout(p, r, i, BUDGET, 0)[0] for p in make_policies(["random", "even"])}
        oracle1 = r.cds([(i, (acts[0],))])[0]
        assert all(oracle1 <= r.cds([(i, (a,))])[0] for a in first.values())


def test_ldiff_oracle_picks_the_lowest_loss_and_paired_differences_are_per_object(env):
    """oracle-ldiff: each pick has the lowest L_diff among the untried candidates (recomputed without the
    cache); ``paired``: mean and s.e. of the per-object ratio differences, computed by hand."""
    from t2s_train.policy.agents import LdiffOraclePolicy, rollout
    from t2s_train.policy.evaluate import paired

    r = _recon(env, contrastive=None, need_decoder=False)
    check = _recon(env, contrastive=None, need_decoder=False, settings={"batch_size": 1})
    for i in range(2):
        acts = rollout(LdiffOraclePolicy(), r, i, BUDGET, 0)
        assert len(set(acts)) == BUDGET
        for n in range(BUDGET):
            prev = tuple(acts[:n])
            cands = [a for a in range(ACTIONS) if a not in prev]
            loss = check.losses([(i, prev + (a,)) for a in cands])
            assert loss[cands.index(acts[n])] <= min(loss) + 1e-6 * abs(min(loss)), (i, n)
    rows = [{"mode": "T", "policy": p, "id": o, "ratio_pct": v}
            for p, vals in (("random", (50.0, 60.0, 40.0)), ("rl", (45.0, 62.0, 31.0))) for o, v in zip("abc", vals)]
    (d,) = paired(rows, ["T"], ["random", "rl"])
    diffs = np.array([-5.0, 2.0, -9.0])
    assert d["diff_pct"] == pytest.approx(diffs.mean()) and d["objects"] == 3
    assert d["diff_sem"] == pytest.approx(diffs.std(ddof=1) / np.sqrt(3))
    assert d["clear"] == (abs(diffs.mean()) > 2 * diffs.std(ddof=1) / np.sqrt(3))


# ------------------------------------------------------------------------------------------ training
def _train_cfg(env, out, epochs, **kw):
    from t2s_train.recipes.policy import PolicyTrainConfig

    kw = {"budget": BUDGET, "envs": 2, "batch_size": 4, "updates_per_step": 2, "target_every": 3, "hidden": 16,
          "device": "cpu", "eps_decay": 4, "contrastive": env["cl"], "recon": FAST, **kw}
    return PolicyTrainConfig.for_preset("tiny", env["store"], env["diff"], out, epochs=epochs, **kw)


def test_training_is_deterministic_and_resume_equals_uninterrupted(env, tmp_path):
    from t2s_train.recipes.policy import run
    from t2s_train.runs import PolicyRun, load_run

    a = run(_train_cfg(env, tmp_path / "a", 2))
    assert a.step == 4 and a.episodes == 8  # 4 train objects, 2 per round, 2 epochs
    b1 = run(_train_cfg(env, tmp_path / "b", 1))
    b2 = run(_train_cfg(env, tmp_path / "b", 2))
    assert b1.step == 2 and b2.resumed_from == 2 and b2.step == 4
    run_ = load_run(tmp_path / "a")
    assert type(run_) is PolicyRun and type(load_run(tmp_path / "a", kind="policy")) is PolicyRun
    qa, pa = run_.model, run_.payload
    run_ = load_run(tmp_path / "b")
    qb, pb = run_.model, run_.payload
    for k, v in qa.state_dict().items():
        assert torch.equal(v, qb.state_dict()[k]), k
    assert pa["updates"] == pb["updates"] > 0 and pa["replay"]["size"] == BUDGET * 8
    strip = lambda p: [ln.rsplit(",", 1)[0] for ln in p.read_text().splitlines()]  # noqa: E731  (drop seconds)
    assert strip(tmp_path / "a" / "metrics.csv") == strip(tmp_path / "b" / "metrics.csv")
    rows = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,episodes,epsilon,loss,reward") and len(rows) == 5
    assert 0.0 <= a.metrics["reward"] <= 1.0 and np.isfinite(a.metrics["loss"])
    from t2s_train.errors import ConfigError

    with pytest.raises(ConfigError, match="another config"):
        run(_train_cfg(env, tmp_path / "a", 2, lr=0.5))


def test_cd_reward_and_fusion_decoder(env, tmp_path):
    """Reward "cd" = (CD(n−1) − CD(n)) / CD(0) of the decoded reconstructions; --fusion decodes with the touches."""
    from t2s_train.errors import ConfigError
    from t2s_train.models.fusion import voxelize_points
    from t2s_train.policy.env import GraspEnv, Reconstructor, cd_reward
    from t2s_train.data import grid_of, touch_points
    from t2s_train.recipes.fusion import FusionTrainConfig, run as run_fusion
    from t2s_train.recipes.policy import run
    from t2s_train.inference import decode_with

    fu = tmp_path / "fu"
    run_fusion(FusionTrainConfig.for_preset("tiny", env["store"], fu, env["vq"], steps=2, batch_size=2,
                                            max_grasps=BUDGET, val_every=2, device="cpu"))
    r = _recon(env, fusion=fu)
    e = GraspEnv(r, BUDGET, reward="cd")
    e.reset([0, 1])
    _, rew, _ = e.step([2, 4])
    c0, c1 = r.cds([(0, ())])[0], r.cds([(0, (2,))])[0]
    assert rew[0] == pytest.approx(cd_reward(c0, c1, c0)) == pytest.approx((c0 - c1) / c0)
    # the fusion decoder gets the touch points of exactly the grasps of the row
    origin, voxel, R = grid_of(r.g)
    z = r.latents([(1, (4,))])[0][None]
    occ = torch.from_numpy(voxelize_points(touch_points(r.g, 1, [4]), R, origin, voxel))[None, None]
    with torch.no_grad():
        want = decode_with(r.fusion, z, occ).numpy()
    assert np.array_equal(r.sdfs([(1, (4,))]), want)
    assert not np.array_equal(r.sdfs([(1, (4,))]), r.sdfs([(1, (0,))]))  # other touches, other shape
    # by default the points are sampled on the predicted charts; the ground-truth patches only as the oracle
    assert np.array_equal(r.touch_points(1, [4]), touch_points(r.g, 1, [4], "charts"))
    ro = _recon(env, fusion=fu, settings={"touch_points": "oracle"})
    assert np.array_equal(ro.touch_points(1, [4]), touch_points(r.g, 1, [4], "oracle"))
    assert not np.array_equal(ro.sdfs([(1, (4,))]), r.sdfs([(1, (4,))]))
    with pytest.raises(ConfigError, match="decoder"):
        GraspEnv(Reconstructor(env["store"], env["diff"], need_decoder=False, device="cpu"), BUDGET, reward="cd")
    with pytest.raises(ConfigError, match="--reward cd"):
        run(_train_cfg(env, tmp_path / "p0", 1, fusion=fu))
    res = run(_train_cfg(env, tmp_path / "p1", 1, reward="cd", fusion=fu))
    assert res.step == 2 and np.isfinite(res.metrics["reward"])


# ------------------------------------------------------------------------------------------ CLIs
def test_cli_train_and_evaluate_policies_write_the_report(env, tmp_path):
    import csv
    import json

    from typer.testing import CliRunner

    from t2s_train.cli import app as train_app
    from t2s_train.eval_cli import app as eval_app

    run_dir = tmp_path / "pol"
    r = CliRunner().invoke(train_app, ["policy", "--store", str(env["store"]), "--diffusion", str(env["diff"]),
                                       "--out", str(run_dir), "--budget", str(BUDGET), "--epochs", "1", "--envs", "4",
                                       "--batch-size", "4", "--sample-steps", "2", "--device", "cpu",
                                       "--threads", "1"])
    assert r.exit_code == 0, r.output
    assert (run_dir / "config.json").is_file() and (run_dir / "step-000000001.ckpt").is_file()
    assert list(run_dir.glob("preview-step-*.png"))  # every run writes preview PNGs (README)
    rep = tmp_path / "report"
    args = ["policy", "--store", str(env["store"]), "--diffusion", str(env["diff"]), "--budget", str(BUDGET),
            "--split", "all", "--sample-steps", "2", "--points", "200", "--gallery", "1", "--device", "cpu",
            "--threads", "1", "--out", str(rep)]
    r = CliRunner().invoke(eval_app, args + ["--policies", "random,even,oracle,rl", "--policy-run", str(run_dir)])
    assert r.exit_code == 0, r.output
    for f in ("index.md", "table.csv", "per_object.csv", "cd_vs_grasps.png", "gallery.png", "report.json"):
        assert (rep / f).is_file(), f
    rows = list(csv.DictReader(open(rep / "per_object.csv")))
    assert len(rows) == 4 * N_OBJ and {x["policy"] for x in rows} == {"random", "even", "oracle", "rl"}
    for x in rows:
        cd = [float(x[f"cd_{n}"]) for n in range(BUDGET + 1)]
        assert float(x["ratio_pct"]) == pytest.approx(100 * cd[-1] / cd[0], rel=1e-9)
        assert len(set(x["actions"].split())) == BUDGET
    zero = {float(x["cd_0"]) for x in rows if x["id"] == "obj0"}
    assert len(zero) == 1  # CD with no grasp is shared by every policy
    md = (rep / "index.md").read_text()
    assert "| oracle |" in md and "gallery.png" in md and "L2 Chamfer" in md
    assert "Paired against random" in md and "rl " in md.split("Paired against random")[1]
    assert "- decoder: the VQ-VAE" in md
    trained = json.loads((rep / "report.json").read_text())["summary"]["policy_trained_on"]
    assert trained["reward"] == "ldiff" and trained["fusion"] is None and trained["mode"] == "T"
    assert "'reward': 'ldiff'" in md  # the report says which reward the RL policy learnt from
    # rl without a policy run, an unknown policy: named errors, exit 2
    r = CliRunner().invoke(eval_app, args + ["--policies", "rl"])
    assert r.exit_code == 2 and "--policy-run" in r.output
    r = CliRunner().invoke(eval_app, args + ["--policies", "random,greedy"])
    assert r.exit_code == 2 and "greedy" in r.output and "oracle" in r.output


def test_pipeline_policy_steps_run_and_skip(env, tmp_path):
    """The pipeline's train-policy / eval-policy kinds: run, then skip (train done by plan.json's rounds)."""
    import json

    from t2s_data.pipeline import load, run as run_pipeline

    import zarr

    g = zarr.open_group(str(env["store"]), mode="r+")
    g.attrs["stages"] = {**g.attrs.get("stages", {}), "encode": {"config": {}}, "charts": {"config": {}}}
    f = tmp_path / "p.toml"
    f.write_text(f"""
[[step]]
stage = "train-policy"
store = "{env['store']}"
diffusion = "{env['diff']}"
contrastive = "{env['cl']}"
out = "policy"
epochs = 1
budget = {BUDGET}
envs = 2
batch_size = 4
updates_per_step = 2
hidden = 16
sample_steps = 3
device = "cpu"
threads = 1

[[step]]
stage = "eval-policy"
store = "{env['store']}"
diffusion = ["{env['diff']}"]
policies = ["random", "even", "rl"]
policy_run = "policy"
budget = {BUDGET}
split = "val"
sample_steps = 2
points = 300
gallery = 0
device = "cpu"
out = "report"
""")
    res = run_pipeline(load(f))
    assert [o.action for o in res.outcomes] == ["ran", "ran"]
    rounds = json.loads((tmp_path / "policy" / "plan.json").read_text())["rounds"]
    assert (tmp_path / "policy" / f"step-{rounds:09d}.ckpt").is_file()
    stored = json.loads((tmp_path / "policy" / "config.json").read_text())
    assert stored["recon"]["sample_steps"] == 3 and stored["recon"]["loss_draws"] == 4 and stored["history"] is True
    table = json.loads((tmp_path / "report" / "report.json").read_text())["table"]
    assert {r["policy"] for r in table} == {"random", "even", "rl"}
    assert [o.action for o in run_pipeline(load(f)).outcomes] == ["skipped", "skipped"]
    import shutil  # the policy run moved on (e.g. resumed in an earlier, interrupted call): its scores are redone

    shutil.copy(tmp_path / "policy" / f"step-{rounds:09d}.ckpt", tmp_path / "policy" / f"step-{rounds + 1:09d}.ckpt")
    assert [o.action for o in run_pipeline(load(f)).outcomes] == ["skipped", "ran"]
