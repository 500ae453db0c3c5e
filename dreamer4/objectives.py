"""Dynamics objectives: diffusion forcing and shortcut forcing (paper §2, §3.2 `eq:dyn`).

Everything here is a pure function of a network callable `f(z_tau, tau, d) -> out` and tensors;
the objective owns no parameters. The cascade rows of `tab:ablations` are config values of
`ObjectiveConfig`, each resolved through one dispatch table:

  row                      | field                  | table
  -------------------------|------------------------|---------------------------------------
  diffusion forcing        | shortcut=False         | OBJECTIVES[False] = diffusion_forcing
  + shortcut model         | shortcut=True          | OBJECTIVES[True]  = shortcut_forcing
  + x-prediction           | prediction="x"         | PARAMETERIZATIONS["x"]
  + x-loss                 | loss_space="x"         | FLOW_LOSSES["x"], BOOTSTRAP_LOSSES["x"]
  + ramp weight            | ramp=True              | WEIGHTS[True] = ramp_weight

Conventions (the paper's): signal level τ ∈ [0, 1], τ = 0 pure noise, τ = 1 clean;
`z_τ = (1 − τ)·z0 + τ·z1`; velocity `v = z1 − z0`; step size d; K_max = 64, d_min = 1/K_max.

Notable choices
- τ and d are drawn per frame (diffusion forcing): d = 1/k with k ~ U{1, 2, 4, …, K_max} and
  τ ~ U{0, d, 2d, …, 1 − d}. The paper's formula writes the grid with 1/d; that is a typo
  (DESIGN §6). Without the shortcut model every frame uses d = d_min, so τ lives on the same
  K_max grid and the discrete τ embedding is shared by all rows.
- Bootstrap target from two half steps under `torch.no_grad` (= stop-gradient). The two teacher
  passes run on the whole sequence, as `eq:dyn` writes it; frames trained by the flow term
  (d = d_min, whose half step is off the K_max grid) are passed through unchanged (same z_τ, τ, d)
  so they still serve as identical context.
- x-prediction converts v̂ = (ẑ1 − z_τ)/(1 − τ); 1 − τ is clamped at `ONE_MINUS_TAU_MIN` so τ → 1
  cannot divide by zero (training τ never exceeds 1 − d_min, sampling never exceeds 1 − d).
- The x-space bootstrap term is (1 − τ)²‖v̂ − sg(b′ + b″)/2‖² (`eq:dyn`); at d = d_min the loss is
  exactly the x-space flow loss ‖ẑ1 − z1‖².
- ‖·‖² is a mean over tokens and channels (a constant rescaling of the paper's sum), giving one
  loss per frame; frame losses are weighted by w(τ) and averaged over the (optionally masked) frames.
- The whole dynamics loss is one named term `dynamics`; flow and bootstrap parts are summed raw
  (the (1 − τ)² factor exists to put them on one scale) and reported separately as metrics.
  The trainer divides each named term by a running RMS estimate (paper §3;
  `dreamer4.train.loop.RunningRMS`), so the objective stays a pure function.

Shapes: B batch, T time, N tokens per frame, D channels per token. z tensors are (B, T, N, D);
τ, d and per-frame quantities are (B, T).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from dreamer4.config import ObjectiveConfig, check_sampling_steps

# (z_tau, tau, d) -> network output, (B, T, N, D). tau and d are (B, T) floats on the K_max grid.
Network = Callable[[Tensor, Tensor, Tensor], Tensor]

ONE_MINUS_TAU_MIN = 1e-3  # guard for x-prediction's division by (1 − τ) as τ → 1


# --------------------------------------------------------------------------- (τ, d) schedule


def check_k_max(k_max: int) -> None:
    if k_max < 1 or k_max & (k_max - 1):
        raise ValueError(f"objective.k_max={k_max} must be a power of two (d = 1/k, k ∈ {{1, 2, 4, …}})")


def check_steps(steps: int, k_max: int) -> None:
    """K sampling steps need d = 1/K on the d grid and τ = i/K on the K_max grid (the K | K_max rule is
    `config.check_sampling_steps`, which `load_config` applies too; raises `ConfigError`)."""
    check_k_max(k_max)
    check_sampling_steps(steps, k_max)


def sample_tau_d(shape: tuple[int, ...], cfg: ObjectiveConfig, generator: torch.Generator | None = None,
                 device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
    """Per-frame (τ, d). Shortcut: k ~ U{1, 2, …, K_max}, d = 1/k, τ ~ U{0, d, …, 1 − d}; with
    `cfg.bootstrap_frac` = β: d = d_min with probability 1 − β, else k ~ U{1, 2, …, K_max/2}.
    Diffusion forcing: d = d_min, τ ~ U{0, d_min, …, 1 − d_min}."""
    check_k_max(cfg.k_max)
    levels = int(math.log2(cfg.k_max)) + 1
    if cfg.shortcut and cfg.bootstrap_frac is not None and levels > 1:
        coarse = torch.randint(0, levels - 1, shape, generator=generator, device=device)
        is_boot = torch.rand(shape, generator=generator, device=device) < cfg.bootstrap_frac
        j = torch.where(is_boot, coarse, torch.full_like(coarse, levels - 1))
    elif cfg.shortcut:
        j = torch.randint(0, levels, shape, generator=generator, device=device)
    else:
        j = torch.full(shape, levels - 1, dtype=torch.long, device=device)
    k = 2 ** j  # steps per unit signal: d = 1/k
    # τ = i/k with i ~ U{0, …, k − 1}: draw a uniform and floor, exact for powers of two.
    u = torch.rand(shape, generator=generator, device=device)
    i = torch.minimum((u * k).floor().long(), k - 1)
    return i.float() / k.float(), 1.0 / k.float()


def corrupt(z1: Tensor, z0: Tensor, tau: Tensor) -> Tensor:
    """z_τ = (1 − τ)·z0 + τ·z1 with per-frame τ (B, T) broadcast over tokens and channels."""
    t = tau[..., None, None]
    return (1 - t) * z0 + t * z1


# --------------------------------------------------------------------------- parameterizations


def _frame(x: Tensor) -> Tensor:
    return x[..., None, None]


def _v_from_v(out: Tensor, z: Tensor, tau: Tensor) -> Tensor:
    return out


def _x_from_v(out: Tensor, z: Tensor, tau: Tensor) -> Tensor:
    return z + _frame(1 - tau) * out


def _v_from_x(out: Tensor, z: Tensor, tau: Tensor) -> Tensor:
    return (out - z) / _frame((1 - tau).clamp_min(ONE_MINUS_TAU_MIN))


def _x_from_x(out: Tensor, z: Tensor, tau: Tensor) -> Tensor:
    return out


@dataclass(frozen=True)
class Parameterization:
    """How a network output maps to a velocity v̂ and a clean estimate ẑ1 at (z_τ, τ)."""

    to_v: Callable[[Tensor, Tensor, Tensor], Tensor]
    to_x: Callable[[Tensor, Tensor, Tensor], Tensor]


PARAMETERIZATIONS = {
    "v": Parameterization(to_v=_v_from_v, to_x=_x_from_v),
    "x": Parameterization(to_v=_v_from_x, to_x=_x_from_x),
}


# --------------------------------------------------------------------------- per-frame losses


def _mse(a: Tensor, b: Tensor) -> Tensor:
    """Mean over tokens and channels: (B, T, N, D) → (B, T)."""
    return (a - b).pow(2).mean(dim=(-2, -1))


def flow_loss_v(v_hat: Tensor, x_hat: Tensor, z0: Tensor, z1: Tensor, tau: Tensor) -> Tensor:
    """‖v̂ − (z1 − z0)‖² per frame."""
    return _mse(v_hat, z1 - z0)


def flow_loss_x(v_hat: Tensor, x_hat: Tensor, z0: Tensor, z1: Tensor, tau: Tensor) -> Tensor:
    """‖ẑ1 − z1‖² per frame."""
    return _mse(x_hat, z1)


def bootstrap_loss_v(v_hat: Tensor, target: Tensor, tau: Tensor) -> Tensor:
    """‖v̂ − sg(b′ + b″)/2‖² per frame."""
    return _mse(v_hat, target)


def bootstrap_loss_x(v_hat: Tensor, target: Tensor, tau: Tensor) -> Tensor:
    """(1 − τ)²‖v̂ − sg(b′ + b″)/2‖² per frame (`eq:dyn`): the v-space error scaled into x-space."""
    return (1 - tau).pow(2) * _mse(v_hat, target)


FLOW_LOSSES = {"v": flow_loss_v, "x": flow_loss_x}
BOOTSTRAP_LOSSES = {"v": bootstrap_loss_v, "x": bootstrap_loss_x}


def uniform_weight(tau: Tensor) -> Tensor:
    return torch.ones_like(tau)


def ramp_weight(tau: Tensor) -> Tensor:
    """w(τ) = 0.9τ + 0.1: more weight on high signal levels, where the learning signal is."""
    return 0.9 * tau + 0.1


WEIGHTS = {False: uniform_weight, True: ramp_weight}


# --------------------------------------------------------------------------- objectives


@dataclass
class LossOutput:
    """Named loss terms (scalars with grad) and detached metrics (scalars)."""

    terms: dict[str, Tensor]
    metrics: dict[str, Tensor]


def _reduce(per_frame: Tensor, weight: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(per_frame.dtype)
    return (weight * per_frame * m).sum() / m.sum().clamp_min(1.0)


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(x.dtype)
    return (x.detach() * m).sum() / m.sum().clamp_min(1.0)


def _check(z1: Tensor, z0: Tensor, tau: Tensor, d: Tensor, frame_mask: Tensor | None) -> Tensor:
    assert z1.ndim == 4, f"z1 must be (B, T, N, D), got {tuple(z1.shape)}"
    assert z0.shape == z1.shape, f"noise {tuple(z0.shape)} must match z1 {tuple(z1.shape)}"
    assert tau.shape == d.shape == z1.shape[:2], \
        f"tau {tuple(tau.shape)} and d {tuple(d.shape)} must be (B, T) = {tuple(z1.shape[:2])}"
    if frame_mask is None:
        return torch.ones_like(tau, dtype=torch.bool)
    assert frame_mask.shape == tau.shape, f"frame_mask {tuple(frame_mask.shape)} must be (B, T)"
    return frame_mask.bool()


def diffusion_forcing(f: Network, z1: Tensor, z0: Tensor, tau: Tensor, d: Tensor, cfg: ObjectiveConfig,
                      frame_mask: Tensor | None = None) -> LossOutput:
    """Diffusion forcing: every frame is trained by the flow term at its own τ (d = d_min)."""
    mask = _check(z1, z0, tau, d, frame_mask)
    par = PARAMETERIZATIONS[cfg.prediction]
    z_tau = corrupt(z1, z0, tau)
    out = f(z_tau, tau, d)
    per_frame = FLOW_LOSSES[cfg.loss_space](par.to_v(out, z_tau, tau), par.to_x(out, z_tau, tau), z0, z1, tau)
    weight = WEIGHTS[cfg.ramp](tau)
    flow = _masked_mean(per_frame, mask)
    return LossOutput(terms={"dynamics": _reduce(per_frame, weight, mask)},
                      metrics={"flow": flow, "bootstrap": torch.zeros_like(flow),
                               "flow_frac": _masked_mean(torch.ones_like(tau), mask)})


@torch.no_grad()
def bootstrap_target(f: Network, z_tau: Tensor, tau: Tensor, d: Tensor, boot: Tensor,
                     par: Parameterization) -> Tensor:
    """sg(b′ + b″)/2 from two half steps of size d/2 (frames where `boot` is False pass through)."""
    half = torch.where(boot, d / 2, d)
    b1 = par.to_v(f(z_tau, tau, half), z_tau, tau)
    step = torch.where(boot, d / 2, torch.zeros_like(d))
    z_mid = z_tau + _frame(step) * b1
    tau_mid = tau + step
    b2 = par.to_v(f(z_mid, tau_mid, half), z_mid, tau_mid)
    return (b1 + b2) / 2


def shortcut_forcing(f: Network, z1: Tensor, z0: Tensor, tau: Tensor, d: Tensor, cfg: ObjectiveConfig,
                     frame_mask: Tensor | None = None) -> LossOutput:
    """Shortcut forcing: flow term at d = d_min, bootstrap term from two half steps otherwise."""
    mask = _check(z1, z0, tau, d, frame_mask)
    par = PARAMETERIZATIONS[cfg.prediction]
    d_min = 1.0 / cfg.k_max
    is_flow = d <= d_min * (1 + 1e-6)
    boot = ~is_flow
    z_tau = corrupt(z1, z0, tau)
    out = f(z_tau, tau, d)
    v_hat, x_hat = par.to_v(out, z_tau, tau), par.to_x(out, z_tau, tau)
    flow = FLOW_LOSSES[cfg.loss_space](v_hat, x_hat, z0, z1, tau)
    if bool((boot & mask).any()):
        target = bootstrap_target(f, z_tau, tau, d, boot, par)
        bootstrap = BOOTSTRAP_LOSSES[cfg.loss_space](v_hat, target, tau)
    else:
        bootstrap = torch.zeros_like(flow)
    per_frame = torch.where(is_flow, flow, bootstrap)
    weight = WEIGHTS[cfg.ramp](tau)
    return LossOutput(terms={"dynamics": _reduce(per_frame, weight, mask)},
                      metrics={"flow": _masked_mean(flow, is_flow & mask),
                               "bootstrap": _masked_mean(bootstrap, boot & mask),
                               "flow_frac": _masked_mean(is_flow.float(), mask)})


OBJECTIVES = {False: diffusion_forcing, True: shortcut_forcing}


def dynamics_loss(f: Network, z1: Tensor, cfg: ObjectiveConfig, generator: torch.Generator | None = None,
                  frame_mask: Tensor | None = None) -> LossOutput:
    """Draw noise and per-frame (τ, d), then apply the configured objective."""
    z0 = torch.randn(z1.shape, generator=generator, device=z1.device, dtype=z1.dtype)
    tau, d = sample_tau_d(z1.shape[:2], cfg, generator=generator, device=z1.device)
    return OBJECTIVES[cfg.shortcut](f, z1, z0, tau.to(z1.dtype), d.to(z1.dtype), cfg, frame_mask)


def step_condition(cfg: ObjectiveConfig, d: float) -> float:
    """The step size the network is conditioned on when sampling with step d. A diffusion-forcing
    model was only ever trained at d_min, so it is always told d_min (= no step conditioning)."""
    return d if cfg.shortcut else 1.0 / cfg.k_max
