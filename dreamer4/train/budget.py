"""Equal-compute training budgets: steps derived from a FLOP count of the config, never from the clock.

The paper trains every cascade row for the same 48 hours, so a design with cheaper steps trains for
more of them. Wall time is machine-dependent (a busy VM, an AVX2 CPU without native bf16), so the
suite states the budget in *training FLOPs* instead: `steps = floor(budget / flops_per_step(cfg))`,
a number fixed before training starts and the same on every machine. Wall time is measured and
reported beside, never decisive.

FLOPs per step (`dynamics_step_flops`) are counted by `torch.utils.flop_counter.FlopCounterMode`
(matmuls, attention, convolutions — element-wise work is not counted; forward + backward, the
shortcut objective's two teacher passes included) on one real training step of a freshly built model, per batch item and batch length, in
fp32 on the CPU with a fixed RNG — FLOPs depend on shapes only. The count scales linearly in the
items of a batch, so a step's count is E[sequence items] · F_seq(T) + E[single images] · F_img(T)
with the loader's expected split (`loader.single_image_frac` of the items are single images), and a
schedule's mean over one period of `loader.long_every` (T1 short batches, every n-th batch T2).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import torch

from dreamer4.config import Config
from dreamer4.errors import ConfigError
from dreamer4.io import atomic_write_json
from dreamer4.records import source_fingerprint, to_dict


def _count(cfg: Config, T: int, single: bool) -> int:
    """FLOPs of one training step (forward + backward) on one batch item of T frames."""
    from torch.utils.flop_counter import FlopCounterMode

    from dreamer4.dynamics import DynamicsModel
    from dreamer4.train.dynamics import LOSS_SCALES, make_step_fn
    from dreamer4.train.loop import RunningRMS

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = DynamicsModel.from_config(cfg).train()
        norm = RunningRMS(tuple(LOSS_SCALES), rate=cfg.objective.loss_rms_rate)
        step_fn = make_step_fn(model, cfg, norm, torch.device("cpu"))
        batch = {"z": torch.randn(1, T, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim),
                 "action": torch.zeros(1, T, dtype=torch.long), "action_mask": torch.ones(1, T, dtype=torch.bool),
                 "single_image": torch.tensor([single])}
        if cfg.dynamics.action_space != "crafter":  # keyboard/continuous spaces: all-unlabelled frames
            batch["action_mask"] = torch.zeros(1, T, dtype=torch.bool)
        with FlopCounterMode(display=False) as counter:
            step_fn(batch)["loss"].backward()
    return int(counter.get_total_flops())


def _shape_key(cfg: Config) -> str:
    """What FLOPs per step depend on: the model, whether the objective runs teacher passes, and the
    batch shapes — not lr, seed, or the prediction/loss space and weighting (element-wise work, which
    the counter does not count)."""
    d = to_dict(cfg)
    keep = {"dynamics": d["dynamics"], "shortcut": d["objective"]["shortcut"],
            "loader": {k: d["loader"][k] for k in ("batch_size", "seq_len", "long_seq_len", "long_every",
                                                   "length_schedule", "single_image_frac", "relevant_frac")}}
    keep["tokenizer"] = {k: d["tokenizer"][k] for k in ("num_latents", "bottleneck_dim", "latent_layout")}
    keep["agent_tokens"] = d["dynamics"]["agent_tokens"]
    return json.dumps(keep, sort_keys=True, default=list)


_FLOPS: dict[str, float] = {}  # shape key → FLOPs per step, per process (counting builds models)
CACHE_FILE = "flop-counts.json"  # in the runs folder: counts shared by the processes of one code version


def dynamics_step_flops(cfg: Config) -> float:
    """Mean training FLOPs per optimizer step of the dynamics model under `cfg` (module docstring).
    Counting builds and steps real models (seconds per count, minutes per spec), so counts are kept
    per process and in `<runs_dir>/flop-counts.json`, valid for one `source_fingerprint` (the
    package's source and torch version): the parallel jobs, `cascade table` and `cascade compare`
    of one `make` target count each shape once between them."""
    key = _shape_key(cfg)
    if key not in _FLOPS:
        path = cfg.path(cfg.runs_dir) / CACHE_FILE
        digest = hashlib.sha256(key.encode()).hexdigest()[:16]
        counts = _read_cache(path)
        if digest not in counts:
            counts = {**_read_cache(path), digest: _step_flops(cfg)}  # re-read: another job may have added some
            atomic_write_json(path, {"fingerprint": source_fingerprint(), "counts": counts})
        _FLOPS[key] = counts[digest]
    return _FLOPS[key]


def _read_cache(path: Path) -> dict[str, float]:
    """The counts stored for this code version (none for another version, or an unreadable file)."""
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(stored, dict) or stored.get("fingerprint") != source_fingerprint():
        return {}
    counts = stored.get("counts")
    return {k: float(v) for k, v in counts.items() if isinstance(v, (int, float))} if isinstance(counts, dict) else {}


def _step_flops(cfg: Config) -> float:
    lc = cfg.loader
    frac = lc.single_image_frac * (1.0 - lc.relevant_frac)  # single images are drawn from uniform items

    def step(T: int) -> float:
        per_seq = _count(cfg, T, False)
        per_img = _count(cfg, T, True) if frac > 0 else 0
        return lc.batch_size * ((1.0 - frac) * per_seq + frac * per_img)

    if lc.length_schedule == "long":
        return step(lc.long_seq_len)
    if lc.long_every == 0:
        return step(lc.seq_len)
    n = lc.long_every
    return ((n - 1) * step(lc.seq_len) + step(lc.long_seq_len)) / n


def steps_for_budget(cfg: Config, flops: float, where: str = "budget") -> int:
    """floor(flops / FLOPs per step); fewer steps than the warmup is an error naming the budget."""
    per_step = dynamics_step_flops(cfg)
    steps = math.floor(flops / per_step)
    warmup = cfg.optim.warmup_steps
    if steps < max(warmup, 1):
        raise ConfigError(f"{where}: {flops:.3g} FLOPs buy {steps} steps at {per_step:.3g} FLOPs per step, "
                          f"fewer than optim.warmup_steps={warmup}; raise the budget")
    return steps


def with_budget(cfg: Config, flops: float, where: str = "budget") -> Config:
    """`cfg` with `train.steps` derived from a FLOP budget."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps_for_budget(cfg, flops, where)))
