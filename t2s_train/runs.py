"""One loader for every run folder: ``load_run(path)`` → a typed run (model in eval mode + its checkpoint).

A run folder (or one of its ``step-*.ckpt`` files) is recognised by its checkpoint's ``model_name``
(written by each recipe's ``save_checkpoint``; a checkpoint without one is a VQ-VAE, as before
``model_name`` existed):

    model_name    run class        model                                  recipe
    "vqvae"       VQVAERun         models.vqvae.VQVAE                     t2s-train vqvae
    "touchcnn"    TouchCNNRun      models.touchcnn.TouchCNN               t2s-train touch-cnn
    "contrastive" ContrastiveRun   models.contrastive.TouchShapeMoCo      t2s-train contrastive
    "diffusion"   DiffusionRun     models.latent_diffusion.LatentDiffusion t2s-train diffusion (+ .scheduler)
    "fusion"      FusionRun        models.fusion.FusionDecoder            t2s-train fusion
    "policy"      PolicyRun        policy.agents.QNetwork                 t2s-train policy

Every run has ``.path`` (the resolved checkpoint file), ``.payload`` (the checkpoint dict as saved),
``.model`` (on ``device``, eval mode), ``.config`` (the payload's ``model_config``) and
``.train_config`` (its ``train_config``, {} when absent). The payload format is unchanged: this module
only reads what the recipes write. ``load_run(path, kind="fusion")`` refuses a run of another kind
with a CheckpointError naming the recipe to run.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch

from .checkpoint import list_checkpoints, load_checkpoint, resolve_checkpoint, sha256_file
from .errors import CheckpointError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Run:
    """A loaded checkpoint: ``path`` (the .ckpt file), ``payload`` (as saved), ``model`` (eval mode)."""

    path: Path
    payload: dict[str, Any]
    model: torch.nn.Module

    kind: ClassVar[str] = ""
    label: ClassVar[str] = ""  # what a refusal calls it: "… holds a 'x' model, not a <label>"

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def config(self) -> dict[str, Any]:
        """The model config of the checkpoint (``model_config``: the model's ``from_config`` / ``from_dict`` input)."""
        return self.payload["model_config"]

    @property
    def train_config(self) -> dict[str, Any]:
        """The recipe's config (``train_config``, the run folder's config.json at that step); {} if not recorded."""
        return dict(self.payload.get("train_config") or {})

    @property
    def step(self) -> int | None:
        return None if self.payload.get("step") is None else int(self.payload["step"])


@dataclass(frozen=True)
class VQVAERun(Run):
    kind: ClassVar[str] = "vqvae"
    label: ClassVar[str] = "VQ-VAE"


@dataclass(frozen=True)
class TouchCNNRun(Run):
    kind: ClassVar[str] = "touchcnn"
    label: ClassVar[str] = "TouchCNN"


@dataclass(frozen=True)
class ContrastiveRun(Run):
    kind: ClassVar[str] = "contrastive"
    label: ClassVar[str] = "contrastive touch / view encoder (`t2s-train contrastive`)"


@dataclass(frozen=True)
class DiffusionRun(Run):
    """A diffusion run: ``model`` a LatentDiffusion, ``scheduler`` its DDIMScheduler (the stored schedule)."""

    scheduler: Any = None
    kind: ClassVar[str] = "diffusion"
    label: ClassVar[str] = "diffusion model"

    @property
    def vqvae_checkpoint(self) -> Path | None:
        """The VQ-VAE checkpoint whose latents the diffusion was trained on (as recorded; may have moved)."""
        p = self.payload.get("vqvae_checkpoint")
        return Path(p) if p else None

    @property
    def latent_shape(self) -> tuple[int, ...]:
        """(C, r, r, r) of the latents it samples (recorded, else from the UNet config)."""
        u = self.model.unet.config
        return tuple(self.payload.get("latent_shape") or (u.out_channels,) + (u.latent_size,) * 3)


@dataclass(frozen=True)
class FusionRun(Run):
    kind: ClassVar[str] = "fusion"
    label: ClassVar[str] = "fusion decoder (`t2s-train fusion`)"


@dataclass(frozen=True)
class PolicyRun(Run):
    kind: ClassVar[str] = "policy"
    label: ClassVar[str] = "grasp policy (`t2s-train policy`)"


RUN_TYPES: dict[str, type[Run]] = {c.kind: c for c in (VQVAERun, TouchCNNRun, ContrastiveRun, DiffusionRun,
                                                         FusionRun, PolicyRun)}
"""Run classes by checkpoint ``model_name``."""

_MISSING_HINT = {  # kinds whose missing run folder names the recipe that makes it
    "fusion": ("fusion", "`t2s-train fusion --store S --vqvae RUN --out {p}`"),
    "contrastive": ("contrastive", "`t2s-train contrastive --store S --vqvae RUN --out {p}`"),
    "policy": ("policy run", "`t2s-train policy --store S --diffusion RUN --out {p}`"),
}


def _build(kind: str, payload: dict[str, Any]) -> tuple[torch.nn.Module, dict[str, Any]]:
    """(model with the payload's weights, kind-specific Run fields) of a checked payload."""
    extra: dict[str, Any] = {}
    if kind == "vqvae":
        from .models.vqvae import VQVAE, VQVAEConfig

        model = VQVAE(VQVAEConfig.from_dict(payload["model_config"]))
    elif kind == "touchcnn":
        from .models.touchcnn import TouchCNN, TouchCNNConfig

        model = TouchCNN(TouchCNNConfig.from_dict(payload["model_config"]))
    elif kind == "contrastive":
        from .models.contrastive import TouchShapeMoCo

        model = TouchShapeMoCo.from_config(payload["model_config"])
    elif kind == "diffusion":
        from .diffusion import DDIMScheduler, ScheduleConfig
        from .models.latent_diffusion import LatentDiffusion

        model = LatentDiffusion.from_config(payload["model_config"])
        extra["scheduler"] = DDIMScheduler(ScheduleConfig.from_dict(payload["schedule"]))
    elif kind == "fusion":
        from .models.fusion import FusionDecoder

        model = FusionDecoder.from_config(payload["model_config"])
    elif kind == "policy":
        from .policy.agents import QNetwork

        model = QNetwork.from_config(payload["model_config"])
    else:  # pragma: no cover - RUN_TYPES and this table are kept together
        raise CheckpointError(f"no loader for model_name {kind!r}")
    model.load_state_dict(payload.get("ema") or payload["model"])  # the EMA weights when the run kept them
    return model, extra


def load_run(path: Path, device: str | torch.device = "cpu", kind: str | None = None) -> Run:
    """The run of a run folder (its latest checkpoint) or of a ``step-*.ckpt`` file, model on ``device`` in eval mode.

    ``kind`` (a ``RUN_TYPES`` key): refuse any other kind of run (CheckpointError). Unreadable,
    missing or foreign checkpoints raise CheckpointError with the command that makes the right one.
    TouchCNN checkpoints are also checked against this version's chart (``check_payload``).
    """
    p = Path(path).expanduser()
    if kind is not None and kind not in RUN_TYPES:
        raise CheckpointError(f"unknown run kind {kind!r}; available: {', '.join(RUN_TYPES)}")
    if kind in _MISSING_HINT and not p.exists():
        what, hint = _MISSING_HINT[kind]
        raise CheckpointError(f"{what} checkpoint {p} does not exist; train it with {hint.format(p=p)}")
    p = resolve_checkpoint(p)
    payload = load_checkpoint(p, map_location="cpu")
    name = payload.get("model_name", "vqvae")
    if kind == "touchcnn" or (kind is None and name == "touchcnn"):
        from .models.touchcnn import check_payload

        check_payload(payload, p)
    if kind is not None and name != kind:
        raise CheckpointError(f"{p} holds a {name!r} model, not a {RUN_TYPES[kind].label}")
    if name not in RUN_TYPES:
        raise CheckpointError(f"{p} holds a {name!r} model, which no t2s loader knows "
                              f"(model_name one of {', '.join(RUN_TYPES)} expected)")
    model, extra = _build(name, payload)
    if name in ("contrastive", "policy"):  # their callers report which checkpoint they used
        payload["path"] = str(p)
    log.debug("loaded %s run %s", name, p)
    return RUN_TYPES[name](path=p, payload=payload, model=model.to(device).eval(), **extra)


def vqvae_for_latents(vqvae: Path, attrs: dict[str, Any]) -> Path:
    """The checkpoint of run/file ``vqvae`` that encoded a store's latents (``attrs`` = `latent`'s attrs,
    matched by their ``checkpoint_sha256``); the latest one when the attrs record none. CheckpointError if none."""
    want = attrs.get("checkpoint_sha256")
    p = Path(vqvae).expanduser()
    cands = [c for _, c in list_checkpoints(p)] if p.is_dir() else [resolve_checkpoint(p)]
    if not cands:
        resolve_checkpoint(p)  # raises with the fix
    if want is None:
        return cands[-1]
    for c in reversed(cands):
        if sha256_file(c) == want:
            return c
    raise CheckpointError(f"the store's latents were encoded with VQ-VAE checkpoint sha256 {want[:12]}… "
                          f"({attrs.get('checkpoint', '?')}); --vqvae {vqvae} holds no such checkpoint. Give that "
                          "run, or re-encode with `t2s-data encode --force --checkpoint RUN`")


def check_latent_compat(vq_config, latent_shape, store: Path) -> None:
    """CheckpointError unless the VQ-VAE config's latent shape is the store's latents' (C, r, r, r)."""
    if tuple(vq_config.latent_shape) != tuple(latent_shape):
        raise CheckpointError(f"the VQ-VAE's latent is {tuple(vq_config.latent_shape)}, store {store} holds latents "
                              f"{tuple(latent_shape)}; give the run that encoded them")


_STAGE_MODELS: dict[tuple[str, str, str, str], Any] = {}  # per (worker) process: the one model in use


def stage_model(ckpt: str | Path, sha: str, device: str, kind: str):
    """The eval-mode model of checkpoint ``ckpt`` for a store stage's tasks (``t2s-data charts`` /
    ``encode``), loaded once per process; CheckpointError if the file changed since the stage read its
    SHA-256 (``sha``)."""
    from t2s_data.runfolder import sha256_file

    key = (str(ckpt), sha, str(device), kind)
    if key not in _STAGE_MODELS:
        if sha256_file(Path(ckpt)) != sha:
            raise CheckpointError(f"checkpoint {ckpt} changed during the run (SHA-256 differs); rerun the stage")
        _STAGE_MODELS.clear()
        _STAGE_MODELS[key] = load_run(Path(ckpt), device, kind=kind).model
    return _STAGE_MODELS[key]
