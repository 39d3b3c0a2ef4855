"""Training recipe of the DQN exploration policy (issue 7, paper Section 3.3, Eqs. 5–6).

One round (``envs`` train objects, one episode each, stepped together; t2s_train.policy):

1. reset: s_0 = (g(z^0), g(z^0)) per object (env.GraspEnv; z^0 = DDIM without grasps);
2. for n = 1 … budget: a_n ε-greedy on Q(s_{n−1}, ·) over the untried actions; s_n from the
   grasp's stored charts; R_n = Eq. 5 (1 when L_diff does not increase); the transition goes to the
   replay buffer; then ``updates_per_step`` Adam steps on Eq. 6 with batches of ``batch_size``
   from the buffer, the target network copied from Q every ``target_every`` updates.

An epoch is one episode per train object (objects in a permutation seeded by (seed, epoch)); ε
decays linearly over the first ``eps_decay`` episodes. All draws of round r come from
generators seeded by (seed, r); checkpoints (every ``ckpt_every`` rounds and at the end) hold Q,
the target, Adam, the replay buffer and the environment's loss/feature caches, so a resumed run
repeats an uninterrupted one exactly. The run folder holds ``config.json`` (``PolicyTrainConfig``),
``step-*.ckpt`` (``model_name: "policy"``; step = rounds done) and ``metrics.csv`` (one row per round).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np
import torch

from ..errors import CheckpointError, ConfigError, StoreError
from ..choices import REWARDS, TOUCH_POINTS_HELP
from ..subs import Sub
from ..trainer import Recipe, Trainer, TrainingOptions, identity_of, option

log = logging.getLogger(__name__)

MODEL_NAME = "policy"
METRIC_COLUMNS = ["step", "epoch", "episodes", "epsilon", "loss", "reward", "return", "q_mean", "updates",
                  "seconds"]

DEFAULTS: dict[str, dict[str, Any]] = {
    # PROTOCOLS.md, Touch2Shape training: policy 200 epochs, lr 3e-4, batch 16
    "paper": {"epochs": 200, "lr": 3e-4, "batch_size": 16, "envs": 16, "updates_per_step": 4, "eps_decay": 100_000,
              "recon": {"sample_steps": 50, "loss_draws": 8, "start": "target"}},
    # CPU, minutes, ~24 demo train objects: every env step costs one 10-step DDIM sample per object
    "tiny": {"epochs": 3, "lr": 1e-3, "batch_size": 16, "envs": 8, "updates_per_step": 8, "eps_decay": 48,
             "recon": {"sample_steps": 10, "loss_draws": 4, "start": "target"}},
}


@dataclass(frozen=True)
class PolicyTrainConfig(TrainingOptions):
    """Everything that determines a policy training run (written to config.json)."""

    SUBS: ClassVar[dict[str, Sub]] = {
        "sample_steps": Sub("recon", "sample_steps", int, "DDIM steps of each state's latent"),
        "touch_points": Sub("recon", "touch_points", str, TOUCH_POINTS_HELP)}

    store: Path = field(metadata={"help": "t2s store with latents and grasp charts (train split)"})
    diffusion: Path = field(metadata={"help": "t2s-train diffusion run (mode T or TV) that reconstructs"})
    out: Path = field(metadata={"help": "run folder: config.json, step-*.ckpt, metrics.csv"})
    contrastive: Path | None = field(default=None, metadata={
        "help": "t2s-train contrastive run: its latent encoder gives the state (none: the latent average-pooled "
                "to 2³)"})
    preset: str = option("tiny", "preset of DEFAULTS")
    budget: int = option(5, "grasps per episode")
    epochs: int = option(3, "episodes per train object")
    envs: int = option(8, "objects stepped together")
    batch_size: int = option(16, "replay batch")
    lr: float = option(1e-3, "Adam learning rate")
    gamma: float = option(0.9, "discount γ of Eq. 6")
    eps_start: float = option(1.0, "ε of the ε-greedy actions at the first episode")
    eps_end: float = option(0.1, "ε after the decay")
    eps_decay: int = option(48, "episodes over which ε decays linearly (then eps-end; independent of --epochs)")
    replay_size: int = option(10_000, "transitions kept in the replay buffer")
    updates_per_step: int = option(8, "DQN updates after each environment step")
    target_every: int = option(20, "updates between copies of Q into the target network")
    hidden: int = option(128, "hidden width of the Q network")
    action_dim: int = option(16, "size of the action embedding")
    history: bool = option(True, "the Q network's state embeds the tried actions (ActiveVT's DDQN); off: the "
                                 "two latents only (runs before 2026-12-24)")
    recon: dict[str, Any] = field(default_factory=dict)  # env.ReconSettings
    simulate: dict[str, Any] | None = None  # policy.simulate.SimulateConfig: grasps of objects the store lacks
    reward: str = option("ldiff", "ldiff: Eq. 5 (the diffusion loss does not increase; the paper); cd: the relative "
                                  "Chamfer drop of the reconstruction (ActiveVT's kind; uses the train objects' GT)", REWARDS)
    fusion: Path | None = field(default=None, metadata={
        "help": "--reward cd: decode the reconstructions with this t2s-train fusion run"})
    split: str = option("train", "objects trained on (train, val, test, all; comma list)")
    limit: int | None = option(None, "first N objects of the split only (an epoch is one episode per object)")
    seed: int = option(0, "seed of the Q network, ε-greedy, replay draws and x_T")
    device: str = option("auto", "auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    ckpt_every: int = option(1, "checkpoint every N rounds (and at the end)")

    @classmethod
    def for_preset(cls, preset: str, store: Path, diffusion: Path, out: Path, **overrides) -> "PolicyTrainConfig":
        if preset not in DEFAULTS:
            raise ConfigError(f"unknown --config {preset!r}; available: {', '.join(sorted(DEFAULTS))}")
        d = {k: v for k, v in DEFAULTS[preset].items()}
        recon = {**d.pop("recon"), **(overrides.pop("recon", None) or {})}
        kw = {**d, **{k: v for k, v in overrides.items() if v is not None}}
        return cls(store=Path(store), diffusion=Path(diffusion), out=Path(out), preset=preset, recon=recon, **kw)

    def validate(self) -> None:
        self.validate_training()
        from ..policy.env import ReconSettings

        if self.limit is not None and self.limit < 1:
            raise ConfigError(f"--limit must be ≥ 1, got {self.limit}")
        for k in ("budget", "epochs", "envs", "batch_size", "replay_size", "updates_per_step", "target_every",
                  "hidden", "action_dim", "ckpt_every"):
            if getattr(self, k) < 1:
                raise ConfigError(f"--{k.replace('_', '-')} must be ≥ 1, got {getattr(self, k)}")
        if not 0 < self.lr < 1:
            raise ConfigError(f"--lr must be in (0, 1), got {self.lr}")
        if not 0 <= self.gamma <= 1:
            raise ConfigError(f"--gamma must be in [0, 1], got {self.gamma}")
        if not (0 <= self.eps_end <= self.eps_start <= 1 and self.eps_decay >= 0):
            raise ConfigError(f"need 0 ≤ eps_end ≤ eps_start ≤ 1 and eps_decay ≥ 0 episodes, got {self.eps_start}, "
                              f"{self.eps_end}, {self.eps_decay}")
        ReconSettings.from_dict(self.recon).validate()
        from ..policy.simulate import SimulateConfig

        if self.reward not in REWARDS:
            raise ConfigError(f"--reward must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        if self.fusion is not None and self.reward != "cd":
            raise ConfigError("--fusion decodes the reconstructions of the cd reward; add --reward cd")

        if self.simulate is not None:
            SimulateConfig.from_dict(self.simulate).validate()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.simulate is not None and self.simulate.get("touch_cnn") is not None:
            d["simulate"] = {**self.simulate, "touch_cnn": str(self.simulate["touch_cnn"])}
        for k in ("store", "diffusion", "out", "contrastive", "fusion"):
            d[k] = None if d[k] is None else str(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyTrainConfig":
        kw = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        for k in ("store", "diffusion", "out", "contrastive", "fusion"):
            if kw.get(k) is not None:
                kw[k] = Path(kw[k])
        return cls(**kw)

    @classmethod
    def load(cls, path: Path) -> "PolicyTrainConfig":
        p = Path(path)
        d = json.loads((p / "config.json" if p.is_dir() else p).read_text())
        d.setdefault("history", False)  # stored before the history embedding (2026-12-24): its Q network had none
        return cls.from_dict(d)

    def identity(self) -> dict[str, Any]:
        """What a resumed run must share with the stored one (epochs may grow; device, cadences and the
        retention may change; the store is checked by the Trainer's run.json)."""
        return identity_of(self, ("epochs", "out", "store", "diffusion", "contrastive"))


@dataclass(frozen=True)
class PolicyTrainResult:
    out: Path
    step: int  # rounds done
    resumed_from: int
    checkpoint: Path
    metrics: dict[str, float]
    seconds: float
    parameters: int
    episodes: int


def round_plan(n_objects: int, envs: int, epochs: int, seed: int) -> list[tuple[int, list[int]]]:
    """(epoch, positions into the train objects) of every round: per epoch a permutation seeded by (seed, epoch)."""
    plan = []
    for e in range(epochs):
        perm = torch.randperm(n_objects, generator=torch.Generator().manual_seed(seed * 1_000_003 + e)).tolist()
        for b in range(0, n_objects, envs):
            plan.append((e, perm[b:b + envs]))
    return plan


def _cache_state(recon) -> dict[str, Any]:
    return {"loss": [[k[0], list(k[1]), v] for k, v in recon._loss.items()],
            "feat": [[k[0], list(k[1]), v] for k, v in recon._feat.items()],
            "cd": [[k[0], list(k[1]), v] for k, v in recon._cd.items()]}


def _load_cache(recon, d: dict[str, Any]) -> None:
    for i, a, v in d.get("loss", []):
        recon._loss[(int(i), tuple(a))] = float(v)
    for i, a, v in d.get("feat", []):
        recon._feat[(int(i), tuple(a))] = v
    for i, a, v in d.get("cd", []):
        recon._cd[(int(i), tuple(a))] = float(v)


class PolicyRecipe(Recipe):
    """The DQN policy's part of a Trainer run: one step = one round of episodes (Eq. 5–6 updates)."""

    name = MODEL_NAME
    columns = METRIC_COLUMNS
    reads = ("encode", "charts", "sdf")
    validates = False

    def prepare(self, t: Trainer) -> None:
        from ..policy.env import GraspEnv, ReconSettings, Reconstructor
        from ..policy.simulate import SimulateConfig

        cfg = self.cfg
        self.settings = ReconSettings.from_dict({**cfg.recon, "seed": cfg.recon.get("seed", cfg.seed)})
        self.recon = Reconstructor(cfg.store, cfg.diffusion, self.settings, contrastive=cfg.contrastive,
                                   need_decoder=cfg.reward == "cd", fusion=cfg.fusion,
                                   device=t.device, simulate=SimulateConfig.from_dict(cfg.simulate))
        self.env = GraspEnv(self.recon, cfg.budget, reward=cfg.reward)
        self.objs = self.recon.objects(cfg.split)[: cfg.limit]
        if not len(self.objs):
            raise StoreError(f"store {cfg.store} has no ok object (T-SDF, latent, charts) in split {cfg.split!r}; "
                             "see `t2s-data info`")

    def build(self, t: Trainer, ck) -> None:
        from ..policy.agents import QNetwork, ReplayBuffer, copy_target

        cfg, recon = self.cfg, self.recon
        torch.manual_seed(cfg.seed)
        t.model = QNetwork(recon.feature_dim, recon.n_actions, cfg.hidden, cfg.action_dim,
                           history=cfg.history).to(t.device)
        self.target = copy_target(t.model)
        t.optimizer = torch.optim.Adam(t.model.parameters(), lr=cfg.lr)
        self.replay = ReplayBuffer(cfg.replay_size, recon.feature_dim, recon.n_actions)
        self.plan = round_plan(len(self.objs), cfg.envs, cfg.epochs, cfg.seed)
        if t.dist.is_main:  # for `pipeline status`: the rounds depend on the store's objects
            (t.out / "plan.json").write_text(json.dumps({"rounds": len(self.plan), "objects": len(self.objs)}) + "\n")
        self.updates, self.episodes = 0, 0

    def total_steps(self, t: Trainer) -> int:
        return len(self.plan)

    def check_resume(self, t: Trainer, ck, path: Path) -> None:
        if ck.get("model_name") != MODEL_NAME or ck.get("model_config") != t.model.model_config():
            raise CheckpointError(f"{path} holds another model than --out's config.json (e.g. another feature "
                                  "size); choose a new --out")

    def restore(self, t: Trainer, ck) -> None:
        self.target.load_state_dict(ck["target"])
        self.replay.load_state_dict(ck["replay"])
        _load_cache(self.recon, ck.get("cache", {}))
        self.updates, self.episodes = int(ck["updates"]), int(ck["episodes"])

    def payload(self, t: Trainer) -> dict[str, Any]:
        cfg, recon = self.cfg, self.recon
        return {"target": self.target.state_dict(), "replay": self.replay.state_dict(), "cache": _cache_state(recon),
                "updates": self.updates, "episodes": self.episodes, "diffusion": str(cfg.diffusion),
                "mode": recon.mode, "contrastive": None if cfg.contrastive is None else str(cfg.contrastive),
                "state_encoder": recon.encoder_desc, "feature_dim": recon.feature_dim,
                "n_actions": recon.n_actions, "budget": cfg.budget, "recon": self.settings.to_dict()}

    def preview(self, t: Trainer, step: int) -> Path | None:
        """PNG: return, mean reward, DQN loss and ε per round (from metrics.csv's rows)."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        rows = [r for r in t.rows if r.get("step") not in ("", None)]
        if not rows:
            return None
        x = [int(r["step"]) for r in rows]
        fig = Figure(figsize=(9, 3.2), dpi=90)
        FigureCanvasAgg(fig)
        for k, name in enumerate(("return", "reward", "loss", "epsilon")):
            ax = fig.add_subplot(1, 4, k + 1)
            ax.plot(x, [float(r.get(name, "nan") or "nan") for r in rows], marker=".")
            ax.set_title(name, fontsize=9)
            ax.set_xlabel("round")
        fig.suptitle(f"policy ({self.cfg.preset}, reward {self.cfg.reward}) after {step} rounds", fontsize=9)
        fig.tight_layout()
        path = t.out / f"preview-step-{step:09d}.png"
        fig.savefig(path, format="png")
        return path

    def train_mode(self, t: Trainer) -> None:
        pass  # the round switches the Q-network between acting (eval) and updates (train)

    def batches(self, t: Trainer, start_step: int):
        # the initial states of all train objects, in fixed batches (the same in a resumed run)
        self.recon.features([(int(i), ()) for i in self.objs])
        yield from range(start_step, len(self.plan))

    def train_step(self, t: Trainer, step: int, _step: int) -> dict[str, Any]:
        """One round: an episode per environment, DQN updates (Eq. 6) after every action once the
        replay buffer holds a batch, the target network copied every ``target_every`` updates."""
        from ..policy.agents import dqn_loss, epsilon_at, epsilon_greedy

        cfg, env, q_net = self.cfg, self.env, t.model
        epoch, pos = self.plan[step]
        rng = np.random.default_rng([cfg.seed, step, 17])
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step + 65_537)
        eps = epsilon_at(self.episodes, cfg.eps_start, cfg.eps_end, cfg.eps_decay)
        obs = env.reset([int(self.objs[p]) for p in pos])
        rewards, losses, qs = [], [], []
        done = False
        while not done:
            tried = torch.as_tensor(np.stack([o.mask for o in obs]))
            with torch.no_grad():
                q = q_net(torch.stack([o.f0 for o in obs]), torch.stack([o.fn for o in obs]), tried).cpu()
            qs.append(float(q.masked_fill(tried, float("nan")).nanmean()))
            acts = [epsilon_greedy(q[k], o.mask, eps, rng) for k, o in enumerate(obs)]
            nxt, r, done = env.step(acts)
            for o, a, rr, n in zip(obs, acts, r, nxt):
                self.replay.add(o.f0, o.fn, a, rr, n.fn, n.mask, done)
            rewards += r
            obs = nxt
            if self.replay.size >= cfg.batch_size:
                q_net.train()
                for _ in range(cfg.updates_per_step):
                    batch = {k: v.to(t.device) for k, v in self.replay.sample(cfg.batch_size, gen).items()}
                    m = t.update(lambda b: (dqn_loss(q_net, self.target, b, cfg.gamma), {}), batch, step)
                    self.updates += 1
                    losses.append(m["loss"])
                    if self.updates % cfg.target_every == 0:
                        self.target.load_state_dict(q_net.state_dict())
                q_net.eval()
        self.episodes += len(pos)
        return {"epoch": epoch, "episodes": self.episodes, "epsilon": eps,
                "loss": float(np.mean(losses)) if losses else float("nan"), "reward": float(np.mean(rewards)),
                "return": float(np.sum(rewards) / len(pos)), "q_mean": float(np.mean(qs)), "updates": self.updates}


def run(cfg: PolicyTrainConfig, progress: Callable[[int], Any] | None = None) -> PolicyTrainResult:
    """Train (or resume) the DQN grasp policy of ``cfg``; returns the last round's metrics."""
    cfg.validate()
    recipe = PolicyRecipe(cfg)
    res = Trainer(cfg, recipe, progress, single_process="its episodes are sequential reconstructions, "
                                                        "not batches").fit()
    return PolicyTrainResult(res.out, res.step, res.resumed_from, res.checkpoint, res.metrics, res.seconds,
                             sum(p.numel() for p in recipe.target.parameters()), recipe.episodes)
