"""Grasp policies: the DQN agent (Q network, replay, ε-greedy, Eq. 6) and the baselines of PROTOCOLS.md.

Notation: s = (g(z^0), g(z^n)) (env.py), M the set of tried actions as a 0/1 vector m over the A
actions, e_a the embedding of action a (a learned vector and, on the 50-action sphere, its grasp
direction p_a).

    h         = SiLU(W [LN(s), H(m)])      H: MLP A → 2·hidden → hidden → action_dim then LN (entries
                                           on the scale of LN(s)), ActiveVT's embedding of the
                                           performed actions (its Latent_Model)
    Q(s, a)   = MLP([h, e_a])                                       one value per action, (B, A)
    π(s)      = argmax_{a ∉ M} Q(s, a)      (ε-greedy: uniform over a ∉ M with probability ε)
    L_DQN     = [R + γ (1 − done) max_{a' ∉ M'} Q_target(s', a') − Q(s, a)]²        (Eq. 6)

Q_target is a copy of Q refreshed every ``target_every`` updates. The registry ``POLICIES`` maps a
name to its class; each ``select``s one untried action of an ``EpisodeState``:

- random: uniform over the untried actions (PROTOCOLS.md);
- even:   (0, 10, 20, 30, 40) + a random offset per object, mod 50 (for A actions and budget b:
          round(k · A / b) + offset mod A);
- oracle: greedy on the true CD: scores every untried action from the current set and keeps the
          lowest (ties: the lowest index) — the per-step lower bound among the candidates;
- oracle-ldiff: greedy on L_diff of the object's true latent (Eq. 5's signal, read with the ground
          truth): what a policy trained on that reward can at best learn to pick;
- rl:     the trained Q network, masked argmax.
"""

from __future__ import annotations

import copy
import zlib
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, ConfigError


# ---------------------------------------------------------------------------------------------------
# Q network, replay, Eq. 6
# ---------------------------------------------------------------------------------------------------
def action_features(n_actions: int) -> torch.Tensor:
    """(A, 3) fixed part of the action embedding: the ActiveVT grasp direction p_a on the 50-action sphere, else 0."""
    from t2s_data.sphere import N_ACTIONS, action_directions

    if n_actions == N_ACTIONS:
        return torch.from_numpy(action_directions()).float()
    return torch.zeros(n_actions, 3)


class QNetwork(nn.Module):
    """(f0 (B, D), fn (B, D), tried (B, A) bool) → Q (B, A): a state MLP joined with an embedding of each action.

    ``history`` (on in every training config since 2026-12-24): the state also holds an embedding of
    the tried actions, as ActiveVT's DDQN (pterotactyl ``Latent_Model``: the performed-action mask
    through an MLP, concatenated with the first and current latents), whose three-vector state the
    paper's policy takes over. Without
    it (``history=False``, the networks trained before 2026-12-24) the state is the two latents only
    and Q cannot tell which grasps were taken except through g(z^n).
    """

    def __init__(self, feature_dim: int, n_actions: int, hidden: int = 128, action_dim: int = 16,
                 history: bool = False):
        super().__init__()
        self._cfg = {"feature_dim": int(feature_dim), "n_actions": int(n_actions), "hidden": int(hidden),
                     "action_dim": int(action_dim), "history": bool(history)}
        self.history = None
        hist = 0
        if history:
            self.history = nn.Sequential(nn.Linear(n_actions, 2 * hidden), nn.SiLU(), nn.Linear(2 * hidden, hidden),
                                         nn.SiLU(), nn.Linear(hidden, action_dim), nn.LayerNorm(action_dim))
            nn.init.normal_(self.history[0].weight, std=1.0)  # each tried action moves the embedding by O(1)
            nn.init.zeros_(self.history[0].bias)
            hist = action_dim
        self.state = nn.Sequential(nn.LayerNorm(2 * feature_dim), nn.Linear(2 * feature_dim, hidden), nn.SiLU())
        if history:  # the state layer sees [LN(s), H(m)] (built after the plain one: the draws of the recorded runs)
            self.state = nn.ModuleDict({"norm": nn.LayerNorm(2 * feature_dim),
                                        "proj": nn.Linear(2 * feature_dim + hist, hidden)})
        self.embed = nn.Embedding(n_actions, action_dim)
        nn.init.normal_(self.embed.weight, std=0.1)
        self.register_buffer("directions", action_features(n_actions))
        self.head = nn.Sequential(nn.Linear(hidden + action_dim + 3, hidden), nn.SiLU(), nn.Linear(hidden, 1))

    def model_config(self) -> dict[str, Any]:
        return dict(self._cfg)

    @classmethod
    def from_config(cls, d: dict[str, Any]) -> "QNetwork":
        return cls(**d)  # a config without "history" (before 2026-12-24) builds the network it was trained as

    def forward(self, f0: torch.Tensor, fn: torch.Tensor, tried: torch.Tensor | None = None) -> torch.Tensor:
        p = next(self.parameters())
        s = torch.cat([f0, fn], dim=-1).to(p.device, p.dtype)
        if self.history is None:
            h = self.state(s)  # (B, H)
        else:
            if tried is None:
                raise ConfigError("this Q network embeds the tried actions: pass their mask")
            m = self.history(tried.to(p.device, p.dtype))
            h = nn.functional.silu(self.state["proj"](torch.cat([self.state["norm"](s), m], dim=-1)))
        A = self.embed.num_embeddings
        e = torch.cat([self.embed.weight, self.directions], dim=-1)  # (A, E + 3)
        x = torch.cat([h[:, None].expand(-1, A, -1), e[None].expand(h.shape[0], -1, -1)], dim=-1)
        return self.head(x)[..., 0]


def masked_argmax(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """argmax over the allowed actions (mask True = tried, excluded); ties → lowest index."""
    return q.masked_fill(mask.to(q.device), float("-inf")).argmax(-1)


def dqn_loss(q_net: QNetwork, target: QNetwork, batch: dict[str, torch.Tensor], gamma: float) -> torch.Tensor:
    """Eq. 6: mean of [R + γ (1 − done) max_{a' ∉ M'} Q_target(s', a') − Q(s, a)]² over the batch
    (s carries M, s' carries M')."""
    a = batch["action"].to(torch.long)
    tried = batch["mask_next"].clone()  # M' = M ∪ {a}, a untried before: M is M' without a
    tried[torch.arange(len(a), device=tried.device), a] = False
    q = q_net(batch["f0"], batch["fn"], tried).gather(1, a[:, None])[:, 0]
    with torch.no_grad():
        qn = target(batch["f0"], batch["fn_next"], batch["mask_next"]).masked_fill(batch["mask_next"],
                                                                                    float("-inf")).amax(1)
        qn = torch.where(batch["done"] > 0, torch.zeros_like(qn), qn)
        y = batch["reward"] + gamma * qn
    return torch.mean((y - q) ** 2)


class ReplayBuffer:
    """Ring buffer of transitions (s, a, R, s', M', done) as CPU tensors; saved whole in checkpoints."""

    KEYS = ("f0", "fn", "action", "reward", "fn_next", "mask_next", "done")

    def __init__(self, capacity: int, feature_dim: int, n_actions: int):
        self.capacity, self.size, self.ptr = int(capacity), 0, 0
        self.data = {"f0": torch.zeros(capacity, feature_dim), "fn": torch.zeros(capacity, feature_dim),
                     "action": torch.zeros(capacity, dtype=torch.long), "reward": torch.zeros(capacity),
                     "fn_next": torch.zeros(capacity, feature_dim),
                     "mask_next": torch.zeros(capacity, n_actions, dtype=torch.bool), "done": torch.zeros(capacity)}

    def add(self, f0, fn, action: int, reward: float, fn_next, mask_next, done: bool) -> None:
        i = self.ptr
        self.data["f0"][i], self.data["fn"][i], self.data["fn_next"][i] = f0, fn, fn_next
        self.data["action"][i], self.data["reward"][i], self.data["done"][i] = int(action), float(reward), float(done)
        self.data["mask_next"][i] = torch.as_tensor(mask_next)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.size, (batch_size,), generator=generator)
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "size": self.size, "ptr": self.ptr,
                "data": {k: v[: self.size].clone() for k, v in self.data.items()}}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        if int(d["capacity"]) != self.capacity:
            raise CheckpointError(f"replay buffer capacity {d['capacity']} in the checkpoint, {self.capacity} asked")
        self.size, self.ptr = int(d["size"]), int(d["ptr"])
        for k, v in d["data"].items():
            self.data[k][: self.size] = v


def epsilon_at(episode: int, start: float, end: float, decay_episodes: int) -> float:
    """Linear ε schedule: start → end over ``decay_episodes`` episodes, then end."""
    if decay_episodes <= 0:
        return end
    return float(end + (start - end) * max(0.0, 1.0 - episode / decay_episodes))


def epsilon_greedy(q: torch.Tensor, mask: np.ndarray, eps: float, rng: np.random.Generator) -> int:
    """One action: uniform over the untried ones with probability ε, else the masked argmax of q (A,)."""
    allowed = np.flatnonzero(~mask)
    if not len(allowed):
        raise ConfigError("every action has been tried")
    if rng.random() < eps:
        return int(rng.choice(allowed))
    return int(masked_argmax(q[None], torch.as_tensor(mask)[None])[0])


def copy_target(q_net: QNetwork) -> QNetwork:
    t = copy.deepcopy(q_net)
    for p in t.parameters():
        p.requires_grad_(False)
    return t.eval()


# ---------------------------------------------------------------------------------------------------
# Policies
# ---------------------------------------------------------------------------------------------------
@dataclass
class EpisodeState:
    """One object's episode as a policy sees it."""

    recon: Any  # env.Reconstructor
    index: int
    budget: int
    seed: int
    actions: list[int] = field(default_factory=list)

    @property
    def untried(self) -> list[int]:
        tried = set(self.actions)
        return [a for a in range(self.recon.n_actions) if a not in tried]

    def rng(self, name: str) -> np.random.Generator:
        """The policy's generator for this object (seed, object id, policy name): same draws in every run."""
        oid = self.recon.ids[self.index]
        return np.random.default_rng([self.seed, zlib.crc32(oid.encode()), zlib.crc32(name.encode())])


class Policy:
    name = ""
    needs_cd = False  # the policy looks at the ground truth (Oracle)

    def start(self, st: EpisodeState) -> None:
        """Called once per object before the first select."""

    def select(self, st: EpisodeState) -> int:
        raise NotImplementedError


class RandomPolicy(Policy):
    name = "random"

    def start(self, st):
        self._rng = st.rng(self.name)

    def select(self, st):
        return int(self._rng.choice(st.untried))


class EvenPolicy(Policy):
    name = "even"

    def start(self, st):
        A = st.recon.n_actions
        off = int(st.rng(self.name).integers(A))
        plan = [(int(round(k * A / st.budget)) + off) % A for k in range(st.budget)]
        self._plan = list(dict.fromkeys(plan))

    def select(self, st):
        for a in self._plan:
            if a not in st.actions:
                return a
        return st.untried[0]


class OraclePolicy(Policy):
    """Greedy on the true CD: every untried candidate is reconstructed and scored, the best kept."""

    name = "oracle"
    needs_cd = True

    def select(self, st):
        cands = st.untried
        cds = st.recon.cds([(st.index, tuple(st.actions) + (a,)) for a in cands])
        return int(cands[int(np.argmin(cds))])


class LdiffOraclePolicy(Policy):
    """Greedy on Eq. 5's signal with the ground truth: every untried candidate's L_diff (the object's stored
    latent under the candidate set's condition, env.Reconstructor.losses) is computed and the lowest kept.
    Not a test-time policy (it reads the target latent): it bounds what a policy trained on the L_diff
    reward can learn to choose, as Oracle bounds what the CD can."""

    name = "oracle-ldiff"

    def select(self, st):
        cands = st.untried
        losses = st.recon.losses([(st.index, tuple(st.actions) + (a,)) for a in cands])
        return int(cands[int(np.argmin(losses))])


class RLPolicy(Policy):
    """A trained Q network (``t2s-train policy``): masked argmax of Q(s, ·)."""

    name = "rl"

    def __init__(self, q_net: QNetwork):
        self.q = q_net.eval()

    def select(self, st):
        rows = [(st.index, ()), (st.index, tuple(st.actions))]
        f = st.recon.features(rows)
        mask = torch.zeros(st.recon.n_actions, dtype=torch.bool)
        mask[st.actions] = True
        with torch.no_grad():
            q = self.q(f[:1], f[1:], mask[None])[0].cpu()
        return int(masked_argmax(q[None], mask[None])[0])


POLICIES: dict[str, type[Policy]] = {"random": RandomPolicy, "even": EvenPolicy, "oracle": OraclePolicy,
                                     "oracle-ldiff": LdiffOraclePolicy, "rl": RLPolicy}
"""Registry of grasp policies by name (``t2s-eval policy --policies``)."""


def rollout(policy: Policy, recon, index: int, budget: int, seed: int) -> list[int]:
    """The ``budget`` actions ``policy`` chooses for object ``index`` (each distinct)."""
    st = EpisodeState(recon, int(index), budget, seed)
    policy.start(st)
    for _ in range(budget):
        a = policy.select(st)
        if a in st.actions or not 0 <= a < recon.n_actions:
            raise ConfigError(f"policy {policy.name} chose action {a}, tried or out of range")
        st.actions.append(a)
    return st.actions


def make_policies(names: Sequence[str], q_net: QNetwork | None = None) -> list[Policy]:
    out = []
    for n in names:
        if n not in POLICIES:
            raise ConfigError(f"unknown policy {n!r}; available: {', '.join(POLICIES)}")
        if n == "rl":
            if q_net is None:
                raise ConfigError("policy rl needs a trained Q network: give --policy-run RUN (`t2s-train policy`)")
            out.append(RLPolicy(q_net))
        else:
            out.append(POLICIES[n]())
    return out
