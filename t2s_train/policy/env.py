"""The grasp environment of the exploration policy (paper Section 3.3) over a t2s store.

Notation (one object, budget b grasps, A actions of the store's grasp sphere):

    a_1 … a_n          the grasps tried so far (distinct action indices in [0, A))
    c_n                the diffusion's condition from those grasps' stored charts (`charts`,
                       order-free: the touch tokens enter cross-attention without a position, so
                       the grasps are put in ascending order and a set has one condition)
    z^n                the denoised latent: DDIM (``sample_steps``, η = 0, guidance s) from the
                       object's own x_T (seeded by the object id: every policy and every candidate
                       action of one object starts from the same noise, so two grasp sets differ
                       only by their condition); z^0 uses no grasp
    L_diff(n)          ‖ε − ε_θ(√ᾱ_t z_0 + √(1 − ᾱ_t) ε, t, c_n)‖² averaged over ``loss_draws``
                       fixed (t, ε) pairs of the object (t stratified over [0, T)), z_0 its
                       stored `latent` (Eq. 2 evaluated, not sampled); with a v-prediction
                       schedule the target is v instead of ε (``DDIMScheduler.training_target``)
    state s_n          (g(z^0), g(z^n)): the contrastive latent encoder g (``encode_latent`` of a
                       `t2s-train contrastive` run) on the initial and current denoised latents;
                       the Q network adds an embedding of the tried actions and of each action (agents.QNetwork)
    reward (Eq. 5)     R_n = 1 if L_diff(n − 1) − L_diff(n) ≥ 0 else 0
    mask               tried actions cannot be chosen again
    CD(n)              Chamfer of the decoded z^n against the ground truth (ActiveVT units
                       when the store has its sim transforms, else L2 in the canonical frame); the
                       decoder is the VQ-VAE, or the fusion decoder fed the touch points of the grasp
                       set (``ReconSettings.touch_points``: sampled on the predicted charts by
                       default, the ground-truth contact patches only as the named oracle)

Everything an object and a grasp set determine is cached in ``Reconstructor`` (latent, loss,
feature, CD), keyed by (object index, sorted actions). Rows of different objects and sets are
batched together. Grasps come from the store (`charts`, `touch/grasp/…`); with ``simulate`` (a
``SimulateConfig``, `--simulate-missing`) an object the store has none for gets its 50 grasps
simulated in pybullet on first use, by the render-touch and charts stages run in memory
(t2s_train/policy/simulate.py), otherwise it is refused.
"""

from __future__ import annotations

import logging
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

import numpy as np
import torch

from ..choices import REWARDS, STARTS
from ..errors import CheckpointError, ConfigError, StoreError

if TYPE_CHECKING:
    from .simulate import SimulateConfig

log = logging.getLogger(__name__)

Key = tuple[int, tuple[int, ...]]


"""Where z^n's denoising starts: pure noise (evaluation: the target is unknown) or the target's latent
noised to ``start_t`` (the paper's training, Sec. 3.3: z noised and denoised under the touch condition)."""


def key_of(index: int, actions: Iterable[int]) -> Key:
    return int(index), tuple(sorted(int(a) for a in actions))


@dataclass(frozen=True)
class ReconSettings:
    """How a grasp set becomes a reconstruction and a score (docs/models.md, "Exploration policy")."""

    sample_steps: int = 10  # DDIM steps (PROTOCOLS.md uses 100–200; 10 keeps Oracle affordable on CPU)
    guidance: float = 1.0  # classifier-free guidance s (1 = conditional only)
    loss_draws: int = 4  # (t, ε) pairs of L_diff per object
    points: int = 2000  # surface samples per shape for the CD
    draws: int = 1  # CD averaged over this many seeded draws
    seed: int = 0  # of x_T, the loss draws and the CD samples
    batch_size: int = 8  # rows per UNet / decoder call
    refine_steps: int = 0  # touch-consistency refinement before decoding (t2s_train.inference.refine_latent)
    refine_lr: float = 0.05
    refine_prior: float = 1.0
    touch_points: str = "charts"  # fusion / refinement input (t2s_train.data.TOUCH_POINTS); "oracle" = GT patches
    start: str = "noise"  # z^n from: "noise" (x_T, the target unknown) or "target" (its latent noised to start_t)
    start_t: int = 600  # "target": the timestep the target's latent is noised to before the denoising
    precision: str = "fp32"  # sampling and decoding (choices.INFERENCE_PRECISIONS; L_diff stays fp32)

    def validate(self) -> None:
        from ..data import check_touch_points
        from ..inference import check_inference_precision

        check_touch_points(self.touch_points)
        if self.start not in STARTS:
            raise ConfigError(f"start must be one of {', '.join(STARTS)}, got {self.start!r}")
        if self.start_t < 0:
            raise ConfigError(f"start_t must be ≥ 0, got {self.start_t}")
        check_inference_precision(self.precision)
        if self.refine_steps < 0:
            raise ConfigError(f"--refine-steps must be ≥ 0, got {self.refine_steps}")
        for k in ("sample_steps", "loss_draws", "points", "draws", "batch_size"):
            if getattr(self, k) < 1:
                raise ConfigError(f"--{k.replace('_', '-')} must be ≥ 1, got {getattr(self, k)}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["precision"] == "fp32":  # absent = fp32 (reports and policy runs written before the option)
            del d["precision"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ReconSettings":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


class PooledLatent(torch.nn.Module):
    """State encoder without a contrastive run: the scaled latent average-pooled to 2³ cells (C · 8 features)."""

    def __init__(self, latent_scale: float):
        super().__init__()
        self.register_buffer("latent_scale", torch.tensor(float(latent_scale)))

    @torch.no_grad()
    def encode_latent(self, latent: torch.Tensor) -> torch.Tensor:
        z = torch.as_tensor(latent).float().to(self.latent_scale.device) * self.latent_scale
        return torch.nn.functional.adaptive_avg_pool3d(z, 2).flatten(1)


def load_state_encoder(contrastive: Path | None, latent_shape: Sequence[int], latent_scale: float,
                       latent_sha256: str | None, device) -> tuple[torch.nn.Module, int, str]:
    """(encoder with ``encode_latent``, feature dim, description) of a contrastive run, or the pooled fallback."""
    if contrastive is None:
        enc = PooledLatent(latent_scale).to(device)
        return enc, int(latent_shape[0]) * 8, "latent average-pooled to 2³ (no --contrastive)"
    from ..runs import load_run

    run = load_run(contrastive, device, kind="contrastive")
    cl, payload = run.model, run.payload
    if list(payload.get("latent_shape", [])) != list(latent_shape):
        raise CheckpointError(f"--contrastive {contrastive} was trained on latents {tuple(payload.get('latent_shape', []))}"
                              f", the diffusion's are {tuple(latent_shape)}; train it on this store's latents")
    if latent_sha256 and payload.get("latent_sha256") and payload["latent_sha256"] != latent_sha256:
        raise CheckpointError(f"--contrastive {contrastive} was trained on latents of another VQ-VAE checkpoint than "
                              "the diffusion's")
    return cl, int(cl.latent.config.dim), f"contrastive latent encoder {payload['path']}"


class Reconstructor:
    """A store + a diffusion run: per (object, grasp set) the latent z^n, L_diff, state feature and CD, cached.

    ``need_decoder``: load the VQ-VAE (for CDs / T-SDFs); training the policy needs only losses and
    features. ``contrastive``: the state encoder's run (None: ``PooledLatent``).
    """

    def __init__(self, store: Path, diffusion: Path, settings: ReconSettings | None = None,
                 contrastive: Path | None = None, vqvae: Path | None = None, need_decoder: bool = True,
                 device: str | torch.device = "cpu", simulate: "SimulateConfig | None" = None,
                 fusion: Path | None = None):
        from t2s_data.hand import FINGERS
        from t2s_data.sphere import N_ACTIONS
        from t2s_data.store import OK, open_store

        from ..inference import Touch2ShapePipeline
        from ..runs import load_run

        self.settings = settings or ReconSettings()
        self.settings.validate()
        self.store, self.device = Path(store), torch.device(device)
        g = self.g = open_store(self.store, "r")
        self.diffusion_path = Path(diffusion)
        # the diffusion alone first: a mode without touch is refused before any VQ-VAE / fusion is read
        d_run = load_run(diffusion, self.device, kind="diffusion")
        pipe = Touch2ShapePipeline(d_run.model, d_run.scheduler, diffusion_payload=d_run.payload)
        self.model, self.sched, self.payload = pipe.diffusion, pipe.scheduler, pipe.diffusion_payload
        self.mode, self.sources, self.max_grasps = pipe.mode, pipe.sources, pipe.max_grasps
        if "touch" not in self.sources:
            raise ConfigError(f"--diffusion {diffusion} is a mode-{self.mode} model without touch: a grasp policy "
                              "needs a touch-conditioned diffusion (mode T or TV)")
        self.simulate = simulate
        if simulate is not None:
            simulate.validate()
        if "charts" not in g and simulate is None:
            raise StoreError(f"store {self.store} has no `charts`; run `t2s-data render-touch --store {self.store} "
                             f"--mode grasp` and `t2s-data charts --store {self.store} --checkpoint RUN` first, or "
                             "simulate the grasps on the fly (--simulate-missing)")
        if "latent" not in g:
            raise StoreError(f"store {self.store} has no `latent`; run `t2s-data encode --store {self.store} "
                             "--checkpoint RUN` (the VQ-VAE the diffusion was trained on) first")
        pipe.check_store(g, self.store, fingers=len(FINGERS))
        want_sha, have_sha = self.payload.get("latent_sha256"), g["latent"].attrs.get("checkpoint_sha256")
        if want_sha and have_sha and want_sha != have_sha:
            raise CheckpointError(f"the store's latents come from another VQ-VAE checkpoint than the diffusion's "
                                  f"(sha256 {have_sha[:12]}… vs {want_sha[:12]}…); use the store it was trained on")
        self.n_actions = int(g["charts"].shape[1]) if "charts" in g else N_ACTIONS
        self.ids = [str(x) for x in g["ids"][:]]
        self.splits = np.asarray([str(x) for x in g["split"][:]])
        ok = np.ones(len(self.ids), bool)
        for st in ("sdf", "encode") + (("view",) if "view" in self.sources else ()):
            if f"status/{st}" in g:
                ok &= g[f"status/{st}"][:] == OK
        # objects whose grasps are read from the store; the others are simulated on first use (``simulate``)
        self.stored_grasps = ok.copy() if "charts" in g else np.zeros(len(self.ids), bool)
        if "status/charts" in g:
            self.stored_grasps &= g["status/charts"][:] == OK
        self.ok = ok if simulate is not None else self.stored_grasps
        ucfg = self.model.unet.config
        self.latent_shape = (ucfg.out_channels,) + (ucfg.latent_size,) * 3
        if tuple(g["latent"].shape[1:]) != self.latent_shape:
            raise CheckpointError(f"the diffusion samples latents {self.latent_shape}, store {self.store} holds "
                                  f"{tuple(g['latent'].shape[1:])}")
        self.encoder, self.feature_dim, self.encoder_desc = load_state_encoder(
            contrastive, self.latent_shape, float(self.model.latent_scale), want_sha, self.device)
        self.contrastive = contrastive
        if fusion is not None and not need_decoder:
            raise ConfigError("a fusion decoder needs the Reconstructor's VQ-VAE (need_decoder=True)")
        if need_decoder:  # the same diffusion with its VQ-VAE and optional fusion decoder (Eq. 4)
            from ..data import require_touch_points, touch_points_label

            pipe = Touch2ShapePipeline.from_runs(d_run, fusion=fusion, vqvae=vqvae, device=self.device)
            if (pipe.fusion is not None or self.settings.refine_steps > 0) and simulate is None:
                require_touch_points(g, self.store, self.settings.touch_points)
            if pipe.fusion is not None and pipe.fusion_touch_mode != "grasp":
                raise ConfigError(f"--fusion {fusion} is trained on {pipe.fusion_touch_mode} touches; a grasp "
                                  "policy needs a grasp fusion decoder")
            if pipe.fusion is not None and pipe.fusion_touch_points != self.settings.touch_points:
                log.warning("the fusion decoder %s was trained on %s; the reconstructions give it %s", fusion,
                            touch_points_label(pipe.fusion_touch_points), touch_points_label(self.settings.touch_points))
        self.pipeline = pipe
        pipe.precision = self.settings.precision
        self.vqvae, self.fusion = pipe.vqvae, pipe.fusion
        self._gt: dict[int, tuple[list[np.ndarray], Any]] = {}
        self._lat: dict[Key, torch.Tensor] = {}
        self._loss: dict[Key, float] = {}
        self._feat: dict[Key, torch.Tensor] = {}
        self._cd: dict[Key, float] = {}
        self._charts: dict[int, np.ndarray] = {}
        self._simulated: dict[int, Any] = {}
        self.counts = {"samples": 0, "loss_rows": 0, "decodes": 0}
        has_sim = all(k in g for k in ("norm_center", "norm_scale", "sim_center", "sim_scale"))
        self.frame, self.units = ("sim", "activevt") if has_sim else ("canonical", "l2")

    # ------------------------------------------------------------------ objects
    def objects(self, split: str) -> np.ndarray:
        """Indices of the ok objects of ``split`` (a comma list of train, val, test, or all)."""
        from ..data import SPLITS

        names = [s.strip() for s in split.split(",") if s.strip()]
        sel = np.zeros(len(self.ids), bool)
        for s in names:
            if s == "all":
                sel[:] = True
            elif s in SPLITS:
                sel |= np.isin(self.splits, SPLITS[s])
            else:
                raise ConfigError(f"unknown split {s!r}; available: {', '.join([*SPLITS, 'all'])} (comma-separated)")
        return np.flatnonzero(sel & self.ok).astype(np.int64)

    def check_object(self, index: int) -> None:
        if not self.ok[index]:
            raise StoreError(f"object {self.ids[index]} of {self.store} has no ok T-SDF, latent and charts (grasps "
                             "are read from the store: run `t2s-data render-touch` and `t2s-data charts` for it, or "
                             "simulate them on the fly with --simulate-missing)")

    def unit(self) -> str:
        from ..shape_metrics import UNITS

        return UNITS[self.units] + ("" if self.units == "activevt" else " (canonical frame)")

    def _seed(self, index: int, what: int) -> int:
        return int(np.random.SeedSequence([self.settings.seed, zlib.crc32(self.ids[index].encode()), what])
                   .generate_state(1)[0])

    def _grasps(self, index: int):
        """The on-the-fly simulated grasps of an object the store has none for (cached)."""
        from .simulate import simulate_grasps

        if index not in self._simulated:
            self._simulated[index] = simulate_grasps(self.g, index, self.simulate)
            self.counts["simulated"] = self.counts.get("simulated", 0) + 1
        return self._simulated[index]

    def _object_charts(self, index: int) -> np.ndarray:
        if index not in self._charts:
            self._charts[index] = (np.asarray(self.g["charts"][index], np.float32) if self.stored_grasps[index]
                                   else self._grasps(index).charts)
        return self._charts[index]

    def touch_points(self, index: int, actions: Sequence[int]) -> np.ndarray:
        """Touch points (P, 3) canonical of the valid touches of ``actions`` (stored or simulated): sampled on
        the predicted charts, or with ``touch_points`` "oracle" the ground-truth contact points."""
        from ..data import points_of, touch_points

        source = self.settings.touch_points
        if source == "charts":
            return points_of(self._object_charts(index), actions, source)
        if self.stored_grasps[index]:
            return touch_points(self.g, index, actions, source)
        s = self._grasps(index)
        return points_of(s.points, actions, source, s.status)

    def condition(self, rows: Sequence[Key]) -> dict[str, Any]:
        """The raw condition of rows (object, sorted actions) (``Touch2ShapePipeline.condition``)."""
        for i, acts in rows:
            if len(acts) > self.max_grasps:
                raise ConfigError(f"{len(acts)} grasps: the diffusion {self.diffusion_path} was trained with at most "
                                  f"{self.max_grasps}; lower --budget")
            if any(not 0 <= a < self.n_actions for a in acts):
                raise ConfigError(f"actions {acts} out of range [0, {self.n_actions})")
        view = np.stack([np.asarray(self.g["view/rgb"][i]) for i, _ in rows]) if "view" in self.sources else None
        return self.pipeline.condition([self._object_charts(i) for i, _ in rows], view, [list(a) for _, a in rows])

    # ------------------------------------------------------------------ latents z^n
    def _sample(self, rows: Sequence[Key]) -> torch.Tensor:
        """z^n of rows: DDIM from each object's own x_T (seeded by its id), no other draw; with ``start``
        "target", x_T is the object's stored latent noised (by that same draw) to ``start_t`` and the
        chain starts there."""
        s = self.settings
        x_T = torch.cat([torch.randn((1,) + self.latent_shape, generator=torch.Generator().manual_seed(self._seed(i, 1)))
                         for i, _ in rows]).to(self.device)
        start_t = None
        if s.start == "target":
            from ..diffusion import start_timestep

            start_t = start_timestep(self.sched, s.sample_steps, s.start_t)
            z0 = torch.stack([torch.from_numpy(np.asarray(self.g["latent"][i], np.float32)) for i, _ in rows])
            z0 = z0.to(self.device) * self.model.latent_scale
            x_T = self.sched.q_sample(z0, x_T, torch.full((len(rows),), start_t, dtype=torch.int64))
        z = self.pipeline.sample(self.condition(rows), steps=s.sample_steps, guidance=s.guidance, seed=None, x_T=x_T,
                                 start_t=start_t)
        self.counts["samples"] += len(rows)
        return z

    def latents(self, rows: Sequence[Key]) -> list[torch.Tensor]:
        """z^n (C, r, r, r) in the store's latent units, per row (i, sorted actions)."""
        rows = [key_of(*r) for r in rows]
        todo = list(dict.fromkeys(r for r in rows if r not in self._lat))
        bs = self.settings.batch_size
        for b in range(0, len(todo), bs):
            part = todo[b:b + bs]
            for k, z in zip(part, self._sample(part)):
                self._lat[k] = z.cpu()
        return [self._lat[r] for r in rows]

    # ------------------------------------------------------------------ L_diff (reward, Eq. 5)
    def _loss_draws(self, index: int):
        from ..diffusion_eval import loss_draws

        return loss_draws(self._seed(index, 2), self.settings.loss_draws, self.sched.T, self.latent_shape)

    @torch.no_grad()
    def losses(self, rows: Sequence[Key]) -> list[float]:
        """L_diff of each row (its object's K fixed (t, ε) pairs, conditional model)."""
        rows = [key_of(*r) for r in rows]
        todo = list(dict.fromkeys(r for r in rows if r not in self._loss))
        K = self.settings.loss_draws
        per = max(1, self.settings.batch_size // K) if K <= self.settings.batch_size else 1
        for b in range(0, len(todo), per):
            part = todo[b:b + per]
            z0s, ts, epss = [], [], []
            for i, _ in part:
                t, eps = self._loss_draws(i)
                z0s.append(torch.from_numpy(np.asarray(self.g["latent"][i], np.float32))[None].expand(K, -1, -1, -1, -1))
                ts.append(t)
                epss.append(eps)
            z0 = torch.cat(z0s).to(self.device) * self.model.latent_scale
            t, eps = torch.cat(ts), torch.cat(epss).to(self.device)
            ctx = self.model.context({k: torch.as_tensor(v) for k, v in self.condition(part).items()}, train=False)
            ctx = ctx.repeat_interleave(K, dim=0)
            pred = self.model(self.sched.q_sample(z0, eps, t), t.to(self.device), ctx)
            target = self.sched.training_target(z0, eps, t)  # ε, or v for a v-prediction schedule
            err = ((pred - target) ** 2).flatten(1).mean(1).view(len(part), K).mean(1)
            self.counts["loss_rows"] += len(part) * K
            for k, v in zip(part, err.cpu().tolist()):
                self._loss[k] = float(v)
        return [self._loss[r] for r in rows]

    # ------------------------------------------------------------------ state features
    @torch.no_grad()
    def features(self, rows: Sequence[Key]) -> torch.Tensor:
        """g(z^n) (n_rows, feature_dim) float32 on the CPU."""
        rows = [key_of(*r) for r in rows]
        todo = list(dict.fromkeys(r for r in rows if r not in self._feat))
        if todo:
            z = torch.stack(self.latents(todo))
            f = self.encoder.encode_latent(z.to(self.device)).float().cpu()
            for k, v in zip(todo, f):
                self._feat[k] = v
        return torch.stack([self._feat[r] for r in rows]) if rows else torch.zeros(0, self.feature_dim)

    # ------------------------------------------------------------------ decoded shapes and CD
    def _require_decoder(self):
        if self.vqvae is None:
            raise ConfigError("this Reconstructor was built without the VQ-VAE (need_decoder=False)")
        return self.vqvae

    def sdfs(self, rows: Sequence[Key]) -> np.ndarray:
        """Decoded T-SDFs (n, R, R, R) float32 (not cached: 1 MB each at 64³), through the pipeline's decoder."""
        from ..data import grid_of
        from ..inference import RefineSettings

        self._require_decoder()
        z = torch.stack(self.latents(rows)) if rows else torch.zeros((0,) + self.latent_shape)
        out = []
        s = self.settings
        refine = RefineSettings(s.refine_steps, s.refine_lr, s.refine_prior)  # t2s_train.inference.refine_latent
        origin, voxel, _ = grid_of(self.g)
        for b in range(0, len(z), s.batch_size):
            part = [key_of(*r) for r in rows[b:b + s.batch_size]]
            need_pts = s.refine_steps > 0 or self.fusion is not None
            pts = [self.touch_points(int(i), list(a)) for i, a in part] if need_pts else None
            out.append(self.pipeline.decode(z[b:b + s.batch_size], pts, (origin, voxel), refine))
            self.counts["decodes"] += len(out[-1])
        return np.concatenate(out) if out else np.zeros((0,) * 4, np.float32)

    def _gt_points(self, index: int):
        """(GT samples per draw in the score frame, canonical → frame map)."""
        if index not in self._gt:
            from ..metric_eval import Degenerate, StoreSource

            src = StoreSource(self.store)
            oid = self.ids[index]
            try:
                shape = src.load(oid)
            except Degenerate as exc:
                raise StoreError(f"ground truth of {oid} is unusable: {exc}") from None
            to_frame = src.transform(oid, shape, self.frame)
            pts = [to_frame(shape.sample(self.settings.points, np.random.default_rng(self._seed(index, 10 + d))))
                   for d in range(self.settings.draws)]
            self._gt[index] = (pts, to_frame)
        return self._gt[index]

    def score_sdf(self, index: int, sdf: np.ndarray) -> float:
        """CD of one predicted T-SDF of object ``index`` (penalty of metric_eval for an empty mesh)."""
        from t2s_data.preview import marching_cubes_mesh

        from ..metric_eval import MetricConfig, penalty_value
        from ..metrics import sample_surface
        from ..shape_metrics import CHAMFER_SCALE, chamfer_l2

        gts, to_frame = self._gt_points(index)
        a = self.g["sdf"].attrs
        R = sdf.shape[0]
        origin = np.asarray(a.get("grid_origin", [-1.0, -1.0, -1.0]), np.float64)
        voxel = float(a.get("voxel_size", 2.0 / (R - 1))) * (self.g["sdf"].shape[1] - 1) / (R - 1)
        scale = CHAMFER_SCALE if self.units == "activevt" else 1.0
        try:
            v, f = marching_cubes_mesh(sdf, origin, voxel)
            vals = []
            for d, g in enumerate(gts):
                p = to_frame(sample_surface(v, f, self.settings.points, np.random.default_rng(self._seed(index, 20 + d))))
                vals.append(scale * chamfer_l2(p, g))
        except ValueError:  # no zero crossing / no area: metric_eval's documented penalty
            cfg = MetricConfig("cd", Path("."), Path("."), units=self.units)
            vals = [penalty_value(cfg, g) for g in gts]
        return float(np.mean(vals))

    def cds(self, rows: Sequence[Key]) -> list[float]:
        """CD(n) of each row (decoded, meshed, scored), cached."""
        rows = [key_of(*r) for r in rows]
        todo = list(dict.fromkeys(r for r in rows if r not in self._cd))
        bs = self.settings.batch_size
        for b in range(0, len(todo), bs):
            part = todo[b:b + bs]
            for k, s in zip(part, self.sdfs(part)):
                self._cd[k] = self.score_sdf(k[0], s)
        return [self._cd[r] for r in rows]


# ---------------------------------------------------------------------------------------------------
@dataclass
class Observation:
    """What the agent sees of one object after n grasps: (g(z^0), g(z^n)) and the tried actions."""

    index: int
    actions: tuple[int, ...]
    f0: torch.Tensor  # (D,)
    fn: torch.Tensor  # (D,)
    mask: np.ndarray  # (A,) bool, True = tried (not allowed)


class GraspEnv:
    """Episodes of ``budget`` grasps over objects of a Reconstructor, stepped together (one batch per step).

    ``reset(indices)`` starts one episode per index; ``step(actions)`` applies one action per
    running episode and returns (observations, rewards, done). Choosing a tried action or one out
    of range raises ConfigError (the policy must respect the mask).

    Rewards (``REWARDS``): "ldiff" is Touch2Shape's Eq. 5 (1 when the diffusion loss of the object's
    latent under the new condition does not increase); "cd" is ActiveVT's kind of reward, the drop
    of the reconstruction's Chamfer distance against the ground truth relative to CD(0),
    (CD(n − 1) − CD(n)) / CD(0) — available while training on objects whose ground truth is known,
    and it needs the Reconstructor's decoder.
    """

    def __init__(self, recon: Reconstructor, budget: int, reward: str = "ldiff"):
        if reward not in REWARDS:
            raise ConfigError(f"--reward must be one of {', '.join(REWARDS)}, got {reward!r}")
        if reward == "cd":
            recon._require_decoder()
        self.reward = reward
        if budget < 1:
            raise ConfigError(f"--budget must be ≥ 1, got {budget}")
        if budget > recon.max_grasps:
            raise ConfigError(f"--budget {budget}: the diffusion was trained with at most {recon.max_grasps} grasps")
        if budget > recon.n_actions:
            raise ConfigError(f"--budget {budget} exceeds the store's {recon.n_actions} actions")
        self.recon, self.budget = recon, budget
        self.obs: list[Observation] = []

    def _observe(self, rows: Sequence[Key]) -> list[Observation]:
        f0 = self.recon.features([(i, ()) for i, _ in rows])
        fn = self.recon.features(rows)
        out = []
        for k, (i, acts) in enumerate(rows):
            m = np.zeros(self.recon.n_actions, bool)
            m[list(acts)] = True
            out.append(Observation(int(i), tuple(acts), f0[k], fn[k], m))
        return out

    def reset(self, indices: Sequence[int]) -> list[Observation]:
        for i in indices:
            self.recon.check_object(int(i))
        self.obs = self._observe([(int(i), ()) for i in indices])
        return self.obs

    def step(self, actions: Sequence[int]) -> tuple[list[Observation], list[float], bool]:
        if len(actions) != len(self.obs):
            raise ConfigError(f"{len(actions)} actions for {len(self.obs)} running episodes")
        rows_prev, rows_next = [], []
        for o, a in zip(self.obs, actions):
            a = int(a)
            if not 0 <= a < self.recon.n_actions or o.mask[a]:
                raise ConfigError(f"action {a} is out of range or already tried for object {self.recon.ids[o.index]}")
            rows_prev.append(key_of(o.index, o.actions))
            rows_next.append((o.index, o.actions + (a,)))
        if self.reward == "cd":
            c0 = self.recon.cds([(i, ()) for i, _ in rows_prev])
            c_prev, c_next = self.recon.cds(rows_prev), self.recon.cds(rows_next)
            rewards = [cd_reward(cp, cn, z) for cp, cn, z in zip(c_prev, c_next, c0)]
        else:
            l_prev, l_next = self.recon.losses(rows_prev), self.recon.losses(rows_next)
            rewards = [reward(lp, ln) for lp, ln in zip(l_prev, l_next)]
        self.obs = self._observe(rows_next)
        return self.obs, rewards, len(self.obs[0].actions) >= self.budget if self.obs else True




def reward(loss_prev: float, loss_next: float) -> float:
    """Eq. 5: R = 1 if L_diff(n − 1) − L_diff(n) ≥ 0 else 0."""
    return 1.0 if loss_prev - loss_next >= 0 else 0.0


def cd_reward(cd_prev: float, cd_next: float, cd_0: float) -> float:
    """The relative Chamfer drop (CD(n − 1) − CD(n)) / CD(0) (GraspEnv reward "cd"; 0 when CD(0) is 0)."""
    return float((cd_prev - cd_next) / cd_0) if cd_0 > 0 else 0.0
