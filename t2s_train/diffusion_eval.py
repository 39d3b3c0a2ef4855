"""Does the diffusion use its condition? The held-out loss of a trained model under chosen conditions.

For an object i with latent z_0 (scaled by the model's ``latent_scale``) the loss under a condition c is

    L(i, c) = mean_k ‖target(z_0, ε_k, t_k) − f_θ(z_{t_k}, t_k, c)‖²          (k = 1 … draws)

with the target of the schedule's parametrisation (ε or v, ``DDIMScheduler.training_target``) and the
same (t_k, ε_k) for every condition of the object: t stratified over [0, T) (one uniform draw in each
of ``draws`` equal bins), ε ~ N(0, I), both from a generator seeded by (seed, i) (``loss_draws``; the
policy's Reconstructor draws its Eq. 5 pairs with it too, from its own per-object seeds). Conditions: ``grasps`` = n → the touch
condition of the first n actions' charts (``inference.touch_condition``; 0 = no chart, which is not
the null condition), None → the learned null condition; the view (modes V, TV) is the object's own.
``condition_of[i]`` takes object i's condition from another object (the "other object's grasps" check).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch


def loss_draws(generator_seed: int, draws: int, T: int, latent_shape: Sequence[int]
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """(t (draws,) int64 stratified over [0, T), ε (draws, *latent_shape) float32), both drawn from a CPU
    generator seeded with ``generator_seed``."""
    gen = torch.Generator().manual_seed(int(generator_seed))
    t = ((torch.arange(draws, dtype=torch.float64) + torch.rand(draws, generator=gen, dtype=torch.float64))
         * T / draws).long()
    eps = torch.randn((draws,) + tuple(latent_shape), generator=gen)
    return t.clamp_(0, T - 1), eps


def _condition(model, g, index: int, grasps: int | None, actions: Sequence[int] | None = None
               ) -> dict[str, np.ndarray] | None:
    from .inference import touch_condition
    from .models.latent_diffusion import MODES, condition_source

    if grasps is None:
        return None
    cond: dict[str, np.ndarray] = {}
    if "touch" in MODES[model.mode]:  # `charts`, or `charts_poke` for a poke model (grasps = pokes)
        charts = condition_source("touch", getattr(model, "touch_mode", "grasp")).array
        acts = list(range(grasps)) if actions is None else [int(a) for a in actions]
        cond["touch"] = touch_condition(np.asarray(g[charts][index]), acts, int(model.token_cfg["max_grasps"]))[None]
    if "view" in MODES[model.mode]:
        cond["view"] = np.asarray(g["view/rgb"][index])[None]
    return cond


@torch.no_grad()
def condition_losses(model, scheduler, store: Path | Any, rows: Sequence[int], grasps: int | None = 5,
                     draws: int = 16, seed: int = 0, condition_of: Sequence[int] | None = None,
                     actions_of: Sequence[Sequence[int]] | None = None) -> np.ndarray:
    """L(i, c) (len(rows),) float64 of the module docstring for the objects ``rows`` of a store (path or
    open group) holding `latent` and the model's conditions. ``actions_of[k]``: the actions whose charts
    condition row k (default: the first ``grasps``; ignored for the null condition, ``grasps=None``)."""
    import zarr

    g = store if hasattr(store, "array_keys") else zarr.open_group(str(store), mode="r")
    was_training = model.training
    model.eval()
    p = next(model.parameters())
    rows = [int(i) for i in rows]
    cond_rows = rows if condition_of is None else [int(j) for j in condition_of]
    if len(cond_rows) != len(rows):
        raise ValueError(f"condition_of has {len(cond_rows)} entries for {len(rows)} rows")
    if actions_of is not None and len(actions_of) != len(rows):
        raise ValueError(f"actions_of has {len(actions_of)} entries for {len(rows)} rows")
    out = np.zeros(len(rows))
    try:
        for k, (i, j) in enumerate(zip(rows, cond_rows)):
            z0 = torch.from_numpy(np.asarray(g["latent"][i], np.float32))[None].to(p.device) * model.latent_scale
            t, eps = loss_draws(int(seed) * 1_000_003 + i * 7 + 2, draws, scheduler.T, z0.shape[1:])
            z0, eps = z0.expand(draws, *z0.shape[1:]), eps.to(p.device)
            cond = _condition(model, g, j, grasps, None if actions_of is None else actions_of[k])
            ctx = None
            if cond is not None:
                ctx = model.context({n: torch.as_tensor(v) for n, v in cond.items()}).repeat_interleave(draws)
            pred = model(scheduler.q_sample(z0, eps, t), t.to(p.device), ctx)
            out[k] = float(((pred.float() - scheduler.training_target(z0, eps, t).float()) ** 2).mean())
    finally:
        model.train(was_training)
    return out
