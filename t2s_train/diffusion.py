"""Diffusion scheduler: the noise schedule, forward noising, the eps target, the DDIM step, guidance.

One algorithm, no model code (diffusers' scheduler/model split). Tensors follow their inputs' device
and dtype; the schedule itself is kept in float64 and cast where it is used.

Notation (Ho et al. 2020, "DDPM"; Song et al. 2021, "DDIM")
-----------------------------------------------------------
    T                    number of training timesteps (1000, PROTOCOLS.md)
    β_t, t = 0 … T−1     variance schedule; "linear" = (linspace(√β_start, √β_end, T))²,
                         β_start = 0.00085, β_end = 0.012 (PROTOCOLS.md; LDM's "linear", a
                         linspace in √β space, not diffusers' plain "linear")
    α_t = 1 − β_t,  ᾱ_t = ∏_{s ≤ t} α_s      (DDIM writes ᾱ_t as α_t; we keep DDPM's bar)
    x_0                  clean sample (here the scaled VQ-VAE latent)
    ε ~ N(0, I)          noise; ε_θ(x_t, t, c) the network's prediction
    x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε                                  (DDPM Eq. 4, ``q_sample``)
    L = ‖ε − ε_θ(x_t, t, c)‖²                                       (DDPM Eq. 14, eps-prediction)

Timesteps are 0-based (t = 0 is the least noisy); ᾱ_{−1} := 1 (the "set_alpha_to_one" of
diffusers' DDIMScheduler), so the last DDIM step lands on x_0 itself.

Options beyond PROTOCOLS.md (the CPU presets use them; the paper's defaults are eps, leading, no rescale):

    prediction "v"       v = √ᾱ_t ε − √(1 − ᾱ_t) x_0 (Salimans & Ho 2022, "progressive distillation",
                         Sec. 4); from a prediction v̂: x̂_0 = √ᾱ_t x_t − √(1 − ᾱ_t) v̂,
                         ε̂ = √(1 − ᾱ_t) x_t + √ᾱ_t v̂
    zero_terminal_snr    √ᾱ_t shifted and scaled so that √ᾱ_{T−1} = 0 and √ᾱ_0 is unchanged
                         (Lin et al. 2024, "Common diffusion noise schedules and sample steps are
                         flawed", Algorithm 1). With PROTOCOLS.md's schedule √ᾱ_999 = 0.068: over a
                         3 × 16³ latent that much signal names a training object from x_999 alone, so
                         a model trained on it meets pure noise only at sampling time and returns a
                         blend (docs/models.md, "Why samples shrank"). Needs prediction "v" (ε-prediction
                         cannot give x̂_0 where ᾱ = 0).
    timestep_spacing     "leading": τ = (S−1, …, 0)·⌊T/S⌋ (starts at T − ⌊T/S⌋); "trailing": τ_i =
                         round(T − i·T/S) − 1 (starts at T − 1; Lin et al. Sec. 3.3)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

SCHEDULES = ("linear", "linear_beta")
PREDICTIONS = ("eps", "v")
SPACINGS = ("leading", "trailing")


@dataclass(frozen=True)
class ScheduleConfig:
    """Constructor arguments of DDIMScheduler (stored in checkpoints)."""

    num_train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012
    beta_schedule: str = "linear"  # "linear": linspace in √β (PROTOCOLS.md); "linear_beta": linspace in β
    prediction: str = "eps"  # what the network predicts: "eps" (PROTOCOLS.md) or "v"
    zero_terminal_snr: bool = False  # rescale √ᾱ so that ᾱ_{T−1} = 0 (needs prediction "v")
    timestep_spacing: str = "leading"  # DDIM timesteps: "leading" (diffusers' default) or "trailing"

    def validate(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(PREDICTIONS)}, got {self.prediction!r}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {', '.join(SPACINGS)}, got {self.timestep_spacing!r}")
        if self.zero_terminal_snr and self.prediction != "v":
            raise ValueError("zero_terminal_snr needs prediction 'v': with ᾱ_{T−1} = 0 an ε-prediction gives no x̂_0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ScheduleConfig":
        # keys absent from older checkpoints keep their defaults (= the schedule those checkpoints used)
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def make_betas(cfg: ScheduleConfig) -> torch.Tensor:
    """β_t (T,) float64 of a schedule config; ValueError naming the argument if out of range."""
    if cfg.num_train_timesteps < 2:
        raise ValueError(f"num_train_timesteps must be ≥ 2, got {cfg.num_train_timesteps}")
    if not 0 < cfg.beta_start < cfg.beta_end < 1:
        raise ValueError(f"need 0 < beta_start < beta_end < 1, got {cfg.beta_start}, {cfg.beta_end}")
    T = cfg.num_train_timesteps
    if cfg.beta_schedule == "linear":
        return torch.linspace(math.sqrt(cfg.beta_start), math.sqrt(cfg.beta_end), T, dtype=torch.float64) ** 2
    if cfg.beta_schedule == "linear_beta":
        return torch.linspace(cfg.beta_start, cfg.beta_end, T, dtype=torch.float64)
    raise ValueError(f"beta_schedule must be one of {', '.join(SCHEDULES)}, got {cfg.beta_schedule!r}")


def rescale_zero_terminal_snr(betas: torch.Tensor) -> torch.Tensor:
    """β of the schedule whose √ᾱ is √ᾱ shifted to end at 0 and scaled to keep √ᾱ_0 (Lin et al., Alg. 1)."""
    sab = torch.cumprod(1.0 - betas, 0).sqrt()
    first, last = sab[0].clone(), sab[-1].clone()
    sab = (sab - last) * first / (first - last)
    ab = sab ** 2
    alphas = torch.cat([ab[:1], ab[1:] / ab[:-1]])
    return 1.0 - alphas


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) or () schedule values → shape (B, 1, 1, …) on like's device and dtype."""
    v = v.to(device=like.device, dtype=like.dtype)
    return v.reshape(v.shape + (1,) * (like.ndim - v.ndim)) if v.ndim else v


class DDIMScheduler:
    """The schedule of PROTOCOLS.md with DDPM noising and DDIM sampling steps."""

    def __init__(self, config: ScheduleConfig | None = None):
        self.config = config or ScheduleConfig()
        self.config.validate()
        self.betas = make_betas(self.config)
        if self.config.zero_terminal_snr:
            self.betas = rescale_zero_terminal_snr(self.betas)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, 0)
        self.final_alpha_cumprod = torch.tensor(1.0, dtype=torch.float64)  # ᾱ_{−1} = 1
        self.T = self.config.num_train_timesteps

    # -- training ---------------------------------------------------------------------------------
    def q_sample(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε   (DDPM Eq. 4); t (B,) int64 in [0, T)."""
        ab = self.alphas_cumprod[t.cpu()]
        return _bcast(ab.sqrt(), x0) * x0 + _bcast((1 - ab).sqrt(), x0) * noise

    add_noise = q_sample  # diffusers' name

    def training_target(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """What the network regresses onto: ε (eps-prediction, DDPM Eq. 14; PROTOCOLS.md) or
        v = √ᾱ_t ε − √(1 − ᾱ_t) x_0 (prediction "v")."""
        if self.config.prediction == "eps":
            return noise
        ab = self.alphas_cumprod[t.cpu()]
        return _bcast(ab.sqrt(), noise) * noise - _bcast((1 - ab).sqrt(), x0) * x0

    def split(self, output: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x̂_0, ε̂) of a network output at x_t, t (B,) int64 (per row), in the schedule's parametrisation."""
        ab = self.alphas_cumprod[t.cpu()]
        return self._x0_eps(output, x_t, _bcast(ab.sqrt(), x_t), _bcast((1 - ab).sqrt(), x_t))

    def _x0_eps(self, output, x_t, a, s):
        """(x̂_0, ε̂) from the output with a = √ᾱ_t, s = √(1 − ᾱ_t) (floats or broadcastable tensors):
        ε-prediction x̂_0 = (x_t − s ε̂) / a (DDPM Eq. 4 inverted); v: x̂_0 = a x_t − s v̂, ε̂ = s x_t + a v̂."""
        if self.config.prediction == "v":
            return a * x_t - s * output, s * x_t + a * output
        return (x_t - s * output) / a, output

    def sample_timesteps(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """t ~ U{0, …, T−1} (n,) int64 on the CPU."""
        return torch.randint(0, self.T, (n,), generator=generator)

    # -- sampling ---------------------------------------------------------------------------------
    def timesteps(self, num_inference_steps: int) -> torch.Tensor:
        """Descending DDIM timesteps τ (S,) int64: (S−1, …, 1, 0) · ⌊T / S⌋ (diffusers' "leading" spacing)."""
        if not 1 <= num_inference_steps <= self.T:
            raise ValueError(f"num_inference_steps must be in [1, {self.T}], got {num_inference_steps}")
        if self.config.timestep_spacing == "trailing":
            ts = torch.round(torch.arange(self.T, 0, -self.T / num_inference_steps, dtype=torch.float64)) - 1
            return ts.to(torch.int64)[:num_inference_steps]
        ratio = self.T // num_inference_steps
        return (torch.arange(num_inference_steps, dtype=torch.int64) * ratio).flip(0)

    def _alpha_bar(self, t: int) -> torch.Tensor:
        return self.alphas_cumprod[t] if t >= 0 else self.final_alpha_cumprod

    def step(self, eps: torch.Tensor, t: int, x_t: torch.Tensor, prev_t: int, eta: float = 0.0,
             generator: torch.Generator | None = None, noise: torch.Tensor | None = None):
        """One DDIM step x_t → x_{prev_t} (Song et al. 2021, Eq. 12). Returns (x_prev, x0_pred).

        eps : the network's output at (x_t, t) (same shape as x_t): ε_θ, or v̂ with prediction "v";
        t > prev_t ≥ −1 (−1 = the clean sample);
        eta : η ≥ 0 (0 = deterministic DDIM, PROTOCOLS.md; 1 = DDPM's posterior variance);
        noise : the z of step 5 (default: drawn from ``generator``), only used when η > 0.
        """
        if not t > prev_t >= -1:
            raise ValueError(f"need t > prev_t ≥ −1, got t={t}, prev_t={prev_t}")
        if eta < 0:
            raise ValueError(f"eta must be ≥ 0, got {eta}")
        # 1. ᾱ_t and ᾱ_{t−1} (here t−1 means prev_t, ᾱ_{−1} = 1)
        ab_t, ab_prev = self._alpha_bar(t), self._alpha_bar(prev_t)
        # 2. predicted x_0 = (x_t − √(1 − ᾱ_t) ε_θ) / √ᾱ_t        (Eq. 12, "predicted x_0"; DDPM Eq. 4 inverted)
        #    (with prediction "v": x̂_0 and ε̂ from v̂, ``_x0_eps``)
        x0_pred, eps = self._x0_eps(eps, x_t, math.sqrt(float(ab_t)), math.sqrt(float(1 - ab_t)))
        # 3. σ_t(η) = η √((1 − ᾱ_{t−1}) / (1 − ᾱ_t)) √(1 − ᾱ_t / ᾱ_{t−1})                (Eq. 16)
        sigma = eta * math.sqrt(float((1 - ab_prev) / (1 - ab_t))) * math.sqrt(max(float(1 - ab_t / ab_prev), 0.0))
        # 4. direction pointing to x_t: √(1 − ᾱ_{t−1} − σ_t²) ε_θ                        (Eq. 12, middle term)
        direction = math.sqrt(max(float(1 - ab_prev) - sigma ** 2, 0.0)) * eps
        # 5. x_{t−1} = √ᾱ_{t−1} x̂_0 + direction + σ_t z,  z ~ N(0, I)                    (Eq. 12)
        x_prev = math.sqrt(ab_prev) * x0_pred + direction
        if sigma > 0:
            if noise is None:
                noise = torch.randn(x_t.shape, generator=generator, dtype=x_t.dtype, device="cpu").to(x_t.device)
            x_prev = x_prev + sigma * noise
        return x_prev, x0_pred


def classifier_free_guidance(eps_uncond: torch.Tensor, eps_cond: torch.Tensor, scale: float) -> torch.Tensor:
    """ε = ε_u + s (ε_c − ε_u)  (Ho & Salimans 2022, Eq. 6 in ε form; PROTOCOLS.md). s = 1: conditional only."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


def start_timestep(scheduler: DDIMScheduler, num_inference_steps: int, start_t: int | None) -> int:
    """The first DDIM timestep of a chain of ``num_inference_steps`` that starts at or below ``start_t``
    (None: the chain's first, T − 1 with trailing spacing)."""
    ts = scheduler.timesteps(num_inference_steps).tolist()
    if start_t is None:
        return ts[0]
    kept = [t for t in ts if t <= start_t]
    if not kept:
        raise ValueError(f"no DDIM timestep of {num_inference_steps} steps is ≤ start_t {start_t}")
    return kept[0]


def ddim_sample(eps_fn, shape, scheduler: DDIMScheduler, num_inference_steps: int = 100, eta: float = 0.0,
                generator: torch.Generator | None = None, x_T: torch.Tensor | None = None,
                device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                start_t: int | None = None) -> torch.Tensor:
    """Run the DDIM chain from x_T ~ N(0, I) (or the given x_T) to x_0 with ``eps_fn(x_t, t (B,) int64)``.

    ``start_t``: begin at ``start_timestep(…, start_t)`` instead (SDEdit-style partial denoising), x_T
    then being x at that timestep (e.g. ``q_sample`` of a known latent)."""
    x = torch.randn(shape, generator=generator, dtype=dtype).to(device) if x_T is None else x_T
    ts = scheduler.timesteps(num_inference_steps).tolist()
    if start_t is not None:
        ts = ts[ts.index(start_timestep(scheduler, num_inference_steps, start_t)):]
    for i, t in enumerate(ts):
        prev = ts[i + 1] if i + 1 < len(ts) else -1
        tt = torch.full((x.shape[0],), t, dtype=torch.int64, device=x.device)
        x, _ = scheduler.step(eps_fn(x, tt), t, x, prev, eta=eta, generator=generator)
    return x
