"""Speed metrics (DESIGN §8): interactive inference FPS and train-step seconds.

- `interactive_fps`: batch 1, frame after frame with the KV cache (K passes + 1 cache write per
  frame; on the fast path the write runs inside the next frame's first pass, `InteractiveSampler._defer`,
  so a steady-state frame carries one write), each frame decoded to pixels by the tokenizer callback
  when one is given; after a warm-up
  that fills the context window (steady state of the sliding cache); FPS = 1 / median frame time.
  Actions come from a fixed cheap policy so the policy's cost is not measured. It measures whatever
  path the sampler streams on — by default the fast one (`sampling.fast`, compiled at batch 1); the
  result names it (`path`, `decode_path`) and the one-off compile time spent in its warm-up
  (`compile_s`, 0 when already compiled in this process).
- `recompute_frame_seconds`: the same frame without a KV cache — K passes over a window of
  `context` frames (the past frames as context plus the new one), the cost a cache-less sampler
  pays per frame. The cache speed-up at context C is the ratio of the two.
- `train_step_seconds`: median wall time of full optimizer steps (forward, backward, step) on a
  fixed batch, after warm-up.

Every result carries the device and thread count; timings on a shared machine are noisy, so
compare ratios measured in the same process (e.g. FPS at K=4 vs K=64).
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

import torch

from dreamer4.nn.stream import compile_seconds
from dreamer4.sampling import InteractiveSampler


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _machine(device: torch.device) -> dict:
    return {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "threads": torch.get_num_threads()}


@torch.inference_mode()
def interactive_fps(sampler: InteractiveSampler, frames: int = 32, warmup: int | None = None,
                    decode: bool = True, seed: int = 0) -> dict:
    """Median-frame FPS of interactive generation at batch 1 (see the module docstring).

    warmup: frames generated before timing; None = the model's context C (a full window)."""
    model = sampler.model
    device = next(model.parameters()).device
    decode = decode and sampler.decode is not None
    warmup = model.context if warmup is None else warmup
    g = torch.Generator(device=device).manual_seed(seed)
    compiled_before = compile_seconds()
    sampler.reset(1, generator=g, device=device)
    times = []
    action = None  # the first frame starts from nothing
    for t in range(warmup + frames):
        _sync(device)
        t0 = time.perf_counter()
        z = sampler.step(action, g)
        if decode:
            sampler.decode(z)
        _sync(device)
        if t >= warmup:
            times.append(time.perf_counter() - t0)
        action = t % model.space.components[0].size if model.space.components[0].kind == "categorical" else None
    median = statistics.median(times)
    return {"fps": 1.0 / median, "frame_s_median": median, "frames": frames, "warmup": warmup,
            "steps": sampler.steps, "decode": decode, "batch_size": 1, "path": sampler.path,
            "decode_path": getattr(sampler.decode, "path", None) if decode else None,
            "compile_s": compile_seconds() - compiled_before, **_machine(device)}


@torch.inference_mode()
def recompute_frame_seconds(sampler: InteractiveSampler, context: int, repeats: int = 5, warmup: int = 1) -> dict:
    """Median seconds of one frame without a KV cache: K passes over `context` frames."""
    model = sampler.model
    device = next(model.parameters()).device
    if context > model.context:
        raise ValueError(f"context={context} exceeds the model's window C={model.context}")
    g = torch.Generator(device=device).manual_seed(0)
    z = torch.randn(1, context, model.latent_tokens, model.latent_dim, generator=g, device=device)
    tau = torch.full((1, context), sampler.context_signal, device=device)
    d = torch.full((1, context), sampler.d_min, device=device)
    times = []
    for r in range(warmup + repeats):
        _sync(device)
        t0 = time.perf_counter()
        for i in range(sampler.steps):
            tau[:, -1] = i * sampler.d
            d[:, -1] = sampler.d_cond
            model(z, tau, d)
        _sync(device)
        if r >= warmup:
            times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {"frame_s_median": median, "fps": 1.0 / median, "context": context, "steps": sampler.steps,
            **_machine(device)}


@torch.inference_mode()
def cached_frame_seconds(sampler: InteractiveSampler, context: int, repeats: int = 5, warmup: int = 1) -> dict:
    """Median seconds of one frame with the KV cache holding `context − 1` past frames (no decode),
    its cache write included (a deferred one is flushed inside the timing)."""
    model = sampler.model
    device = next(model.parameters()).device
    if context > model.context:
        raise ValueError(f"context={context} exceeds the model's window C={model.context}")
    g = torch.Generator(device=device).manual_seed(0)
    past = torch.rand(1, context - 1, model.latent_tokens, model.latent_dim, generator=g, device=device) * 2 - 1
    times = []
    for r in range(warmup + repeats):
        sampler.reset(1, context=past if context > 1 else None, generator=g, device=device)
        _sync(device)
        t0 = time.perf_counter()
        sampler.step(None, g)
        sampler.flush()
        _sync(device)
        if r >= warmup:
            times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {"frame_s_median": median, "fps": 1.0 / median, "context": context, "steps": sampler.steps,
            **_machine(device)}


def train_step_seconds(step: Callable[[], None], steps: int = 5, warmup: int = 2,
                       device: torch.device | str = "cpu") -> dict:
    """Median wall time of `step()` (one full optimizer step) after `warmup` untimed calls."""
    device = torch.device(device)
    times = []
    for i in range(warmup + steps):
        _sync(device)
        t0 = time.perf_counter()
        step()
        _sync(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return {"train_step_s": statistics.median(times), "steps": steps, "warmup": warmup, **_machine(device)}


def dynamics_train_step(cfg, device: torch.device | str = "cpu") -> Callable[[], None]:
    """A closure doing one optimizer step of the dynamics objective at the profile's batch
    (`loader.batch_size` × `loader.seq_len`, 30%-style single images per `loader.single_image_frac`),
    under the profile's precision, on random latents (speed does not depend on the values)."""
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.objectives import dynamics_loss
    from dreamer4.train.loop import autocast, make_optimizer

    device = torch.device(device)
    torch.manual_seed(cfg.seed)
    model = DynamicsModel.from_config(cfg).to(device).train()
    opt = make_optimizer(model, cfg.optim)
    B, T = cfg.loader.batch_size, cfg.loader.seq_len
    z = torch.rand(B, T, model.latent_tokens, model.latent_dim, device=device) * 2 - 1
    action = torch.randint(0, 17, (B, T), device=device) if model.space.name == "crafter" else None
    mask = torch.ones(B, T, dtype=torch.bool, device=device)
    single = torch.arange(B, device=device) >= B - round(B * cfg.loader.single_image_frac)

    def step() -> None:
        with autocast(cfg.train.precision, device):
            out = dynamics_loss(lambda zz, tau, d: model(zz, tau, d, action, mask, single).pred.float(),
                                z, cfg.objective)
        out.terms["dynamics"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step
