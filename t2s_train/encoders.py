"""The diffusion's condition encoders initialised from contrastive runs (paper Eq. 3 → Eq. 2).

``init_touch_encoder`` copies a `t2s-train contrastive` run's touch query encoder into a
``LatentDiffusion``'s touch tokens (``--touch-encoder``), ``init_view_encoder`` a ``--modality view``
run's view tokenizer into its view tokens (``--view-encoder``). Both check that the run fits: the
modality, the latents' shape and VQ-VAE checkpoint, the token configs (and the chart count per grasp).
"""

from __future__ import annotations

from pathlib import Path

from .errors import CheckpointError, ConfigError
from .runs import load_run


def _query_encoder_for(diffusion_model, path: Path, modality: str, latent_shape, latent_sha256: str | None):
    """The contrastive run's query encoder to load into ``diffusion_model.encoders[modality]``, with its payload.

    The checks init_touch_encoder and init_view_encoder share: the diffusion has that condition, the
    run's queries are of that modality, its latents have the store's shape and VQ-VAE, the token
    configs are equal.
    """
    flag = f"--{modality}-encoder"
    if modality not in diffusion_model.encoders:
        need = "a touch condition (mode T or TV)" if modality == "touch" else "a view condition (mode V or TV)"
        raise ConfigError(f"{flag} needs {need}, the mode is {diffusion_model.mode}")
    run = load_run(path, kind="contrastive")
    cl, payload = run.model, run.payload
    if cl.modality != modality:
        raise CheckpointError(f"{flag} {path} is a contrastive {cl.modality} encoder, not a {modality} one; train "
                              f"one with `t2s-train contrastive --modality {modality}`")
    if list(payload.get("latent_shape", [])) != list(latent_shape):
        raise CheckpointError(f"{flag} {path} was trained on latents "
                              f"{tuple(payload.get('latent_shape', []))}, "
                              f"the store's are {tuple(latent_shape)}; train the contrastive encoder on this store")
    if latent_sha256 and payload.get("latent_sha256") and payload["latent_sha256"] != latent_sha256:
        raise CheckpointError(f"{flag} {path} was trained on latents of another VQ-VAE checkpoint "
                              f"(sha256 {payload['latent_sha256'][:12]}…, the store's {latent_sha256[:12]}…)")
    want, have = diffusion_model.encoders[modality].config.to_dict(), cl.query_encoder.config.to_dict()
    if want != have:
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        raise ConfigError(f"{flag} {path}: its {modality} encoder differs from the diffusion's {diff} "
                          "(CL, diffusion); train both with the same --config")
    return cl, payload


def init_touch_encoder(diffusion_model, path: Path, latent_shape, fingers: int, latent_sha256: str | None = None):
    """Load the CL touch encoder of ``path`` into ``diffusion_model.encoders["touch"]``; returns the checkpoint path.

    Refused (ConfigError / CheckpointError) when the diffusion has no touch condition, the run is a
    view encoder, it was trained on another touch mode (grasp / poke) than the diffusion's, the token configs differ (width, n_freqs, dim = the UNet's context_dim), or the CL
    was trained on latents of another size / another VQ-VAE or on charts with another finger count.
    """
    cl, payload = _query_encoder_for(diffusion_model, path, "touch", latent_shape, latent_sha256)
    cl_mode, mode = str(payload.get("touch_mode", "grasp")), diffusion_model.touch_mode
    if cl_mode != mode:
        raise CheckpointError(f"--touch-encoder {path} was trained on {cl_mode} touches, the diffusion reads {mode} "
                              f"touches; train it with `t2s-train contrastive --touch-mode {mode}`")
    if int(payload.get("fingers", fingers)) != int(fingers):
        raise CheckpointError(f"--touch-encoder {path} was trained on charts of {payload.get('fingers')} fingers per "
                              f"grasp, the store has {fingers}")
    diffusion_model.encoders["touch"].load_state_dict(cl.touch.state_dict())
    return Path(payload["path"])


def init_view_encoder(diffusion_model, path: Path, latent_shape, latent_sha256: str | None = None):
    """Load the CL view encoder of ``path`` (``--modality view``) into ``diffusion_model.encoders["view"]``.

    Returns the checkpoint path. Refused (ConfigError / CheckpointError) when the diffusion has no
    view condition (mode T), the run is a touch encoder, the view token configs differ (width,
    stages, image_size, token_grid, dim = the UNet's context_dim), or the CL was trained on latents
    of another size / another VQ-VAE checkpoint (``latent_sha256``: the store's
    ``latent.attrs["checkpoint_sha256"]``).
    """
    cl, payload = _query_encoder_for(diffusion_model, path, "view", latent_shape, latent_sha256)
    diffusion_model.encoders["view"].load_state_dict(cl.view.state_dict())
    return Path(payload["path"])
