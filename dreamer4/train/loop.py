"""The shared training loop: AdamW + warmup/cosine, grad clipping, bf16 autocast, a step budget,
periodic eval and checkpoints, exact resume. Also the running-RMS loss normaliser (paper §3).

A trainer (e.g. `dreamer4.train.tokenizer`) supplies

- `model` — the module whose parameters are optimised and whose state_dict is checkpointed;
- `step_fn(batch) -> dict` — computes the loss under autocast; must return `loss` (a scalar
  tensor to minimise) and may return more scalar metrics and `tokens` (count, for throughput);
- `batches` — an iterator with `state_dict()` / `load_state_dict()` (its position is part of
  the checkpoint, so a resumed run sees the same batches);
- `evaluate() -> dict` — optional holdout metrics (runs in eval mode under its own RNG fork,
  so evaluating never changes the training trajectory);
- `extra_modules` — more stateful modules to checkpoint (loss normalisers).

Schedule. Linear warmup over `optim.warmup_steps`, then cosine from `optim.lr` to
`optim.lr * optim.min_lr_ratio` by progress `step / train.steps`. Training length is a step count
(never wall time), so a run is bit-reproducible on one machine and resume is exact (tested); wall
time is measured and reported beside.

Precision. `train.precision` is `auto` (bf16 where the device runs it natively, else fp32;
`dreamer4.train.precision`), or forced `fp32` / `bf16`. bf16 wraps `step_fn` in
`torch.autocast(bfloat16)`; parameters, optimizer state and the loss reduction stay fp32.

Scaling out (`dreamer4.train.distributed`, docs/scaling.md). Under torchrun the loop wraps the
model (DDP or FSDP per `train.parallel`), runs `step_fn` *through the wrapper* (never on the bare
module: that would train one model per rank), gives each rank its B/N rows of every global batch,
averages the logged metrics (and the RunningRMS statistics) over ranks, and writes checkpoints and
logs on rank 0 only.
With one process all of this reduces to the plain loop above.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any, Callable, Protocol

import torch
from torch import nn

from dreamer4.train import distributed
from dreamer4.train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from dreamer4.train.logging import Progress, RunDir
from dreamer4.train.precision import resolve_precision


class ResumableIterator(Protocol):
    def __next__(self) -> Any: ...
    def state_dict(self) -> dict: ...
    def load_state_dict(self, state: dict) -> None: ...


# --------------------------------------------------------------------------- loss normaliser


class RunningRMS(nn.Module):
    """Divide each named loss term by a running estimate of its root-mean-square.

    For a term with batch value L_k at update k: `m_k = β m_{k-1} + (1-β) L_k²` with
    `β = 1 - rate`, bias-corrected `m̂_k = m_k / (1 - β^k)` (so the first update gives
    m̂ = L²), and the normalised term is `L_k / max(sqrt(m̂_k), eps)` with the denominator
    detached (a scale, not a gradient path). The estimate is updated *before* normalising, in
    training mode only. `rate=0.01` (≈ 100-step memory): slow enough that one batch cannot
    rescale its own gradient much, fast enough to follow the loss as it falls by orders of
    magnitude during a short run. The state lives in buffers, so it is checkpointed.
    """

    def __init__(self, names: tuple[str, ...] | list[str], rate: float = 0.01, eps: float = 1e-8):
        super().__init__()
        assert 0.0 < rate <= 1.0, f"rate must lie in (0, 1], got {rate}"
        self.names = tuple(names)
        self.rate, self.eps = rate, eps
        self.register_buffer("mean_sq", torch.zeros(len(self.names), dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.int64))

    def rms(self) -> dict[str, float]:
        if int(self.count) == 0:
            return {n: float("nan") for n in self.names}
        debias = 1.0 - (1.0 - self.rate) ** int(self.count)
        return {n: math.sqrt(float(self.mean_sq[i]) / debias) for i, n in enumerate(self.names)}

    def forward(self, terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        assert set(terms) == set(self.names), f"loss terms {sorted(terms)} != normalised terms {sorted(self.names)}"
        if self.training:
            values = torch.stack([terms[n].detach().double() for n in self.names])
            values = distributed.all_reduce_mean(values)  # the global batch's terms: ranks scale alike
            self.mean_sq.mul_(1.0 - self.rate).add_(self.rate * values.square())
            self.count.add_(1)
        scales = self.rms()
        return {n: terms[n] / max(scales[n], self.eps) for n in self.names}


def weighted_sum(terms: dict[str, torch.Tensor], scales: dict[str, float]) -> torch.Tensor:
    """Σ scale_k · term_k; the key sets must match (a missing or extra scale is a bug)."""
    assert set(terms) == set(scales), f"loss terms {sorted(terms)} != loss scales {sorted(scales)}"
    return sum(scales[k] * terms[k] for k in terms)


# --------------------------------------------------------------------------- optimiser & schedule


def make_optimizer(model: nn.Module, optim_cfg) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices only (norm gains and biases are not decayed)."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": optim_cfg.weight_decay},
              {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=optim_cfg.lr, betas=tuple(optim_cfg.betas), eps=optim_cfg.eps)


def learning_rate(optim_cfg, step: int, progress: float) -> float:
    """Warmup (by steps) then cosine (by progress in [0, 1]) to `lr * min_lr_ratio`."""
    if step < optim_cfg.warmup_steps:
        return optim_cfg.lr * (step + 1) / optim_cfg.warmup_steps
    if optim_cfg.schedule == "constant":
        return optim_cfg.lr
    lo = optim_cfg.lr * optim_cfg.min_lr_ratio
    p = min(max(progress, 0.0), 1.0)
    return lo + 0.5 * (optim_cfg.lr - lo) * (1.0 + math.cos(math.pi * p))


def autocast(precision: str, device: torch.device):
    """`torch.autocast(bfloat16)` when `precision` (auto / fp32 / bf16) resolves to bf16 on `device`."""
    if resolve_precision(precision, device) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def resolve_device(name: str) -> torch.device:
    """`train.device` → this process's device; under torchrun this joins the process group first
    (one GPU per local rank)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device='cuda' but no CUDA device is available")
    distributed.init(name)
    if name == "cuda" and distributed.world_size() > 1:
        return torch.device("cuda", distributed.local_rank())
    return torch.device(name)


# --------------------------------------------------------------------------- the loop


def train_loop(
    cfg,
    run: RunDir,
    model: nn.Module,
    step_fn: Callable[[Any], dict],
    batches: ResumableIterator,
    evaluate: Callable[[], dict] | None = None,
    extra_modules: dict[str, nn.Module] | None = None,
    device: torch.device = torch.device("cpu"),
    desc: str = "train",
) -> dict:
    """Train `model` per `cfg.optim` / `cfg.train`, resuming from `run.last_ckpt` if present.

    Returns `{"step", "elapsed_s", "stopped_by", "last_train", "last_eval", "step_s"}`; `step_s`
    holds the wall time of every step this process ran, by the step's `seq_len` output ("all"
    without one): logged steps alone can be a biased sample (with `log_every = long_every` every
    logged step is a long batch).
    Under torchrun `batches` yields global batches (each rank keeps its rows) and every rank
    returns the same summary; see the module docstring.
    """
    tc = cfg.train
    extra_modules = extra_modules or {}
    distributed.init(device.type)
    par = distributed.wrap(model, tc.parallel, cfg.profile, device)  # before the optimizer (FSDP)
    batches = distributed.shard_batches(batches)
    distributed.seed_rank_stream(cfg.seed)  # ranks > 0 draw their own noise
    optimizer = make_optimizer(model, cfg.optim)
    metrics = run.open(cfg)
    step, elapsed = 0, 0.0
    if run.last_ckpt.exists():
        # FSDP: every rank reads the full state to CPU (memory-mapped) and keeps its shards.
        fsdp = par.mode == "fsdp"
        ckpt = load_checkpoint(run.last_ckpt, map_location="cpu" if fsdp else device, mmap=fsdp)
        par.load(ckpt["model"], optimizer, ckpt.get("optimizer"))
        step = int(ckpt["step"])
        distributed.restore_rng(ckpt, cfg.seed, set_rng_state)
        for name, module in extra_modules.items():
            module.load_state_dict(ckpt["extra"][name])
        batches.load_state_dict(ckpt["loader"])
        elapsed = float(ckpt["schedule"]["elapsed_s"])
        metrics.truncate_after(step)
        del ckpt
    distributed.barrier()  # every rank has decided fresh-vs-resume before anyone writes

    def checkpoint() -> None:
        # Gathering is collective (FSDP; every rank's RNG state); writing is rank 0's.
        model_state, optim_state = par.model_state(), par.optimizer_state(optimizer)
        rank_rng = distributed.gather_rng_states(rng_state())
        if distributed.is_main():
            save_checkpoint(run.last_ckpt, step=step, model=model_state, optimizer=optim_state,
                            schedule={"elapsed_s": elapsed}, loader=batches.state_dict(),
                            extra={k: m.state_dict() for k, m in extra_modules.items()}, rank_rng=rank_rng)
        distributed.barrier()

    def run_eval() -> dict:
        if evaluate is None:
            return {}
        model.eval()
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []), torch.no_grad():
            result = par.evaluate(evaluate)
        model.train()
        return metrics.write(step, "eval", time_s=elapsed, **result)

    step_s: dict[str, list[float]] = {}
    bar = Progress(tc.steps, initial=step, desc=desc)
    last_train, last_eval = {}, {}
    model.train()
    for m in extra_modules.values():
        m.train()
    while step < tc.steps:
        t0 = time.perf_counter()
        batch = next(batches)
        lr = learning_rate(cfg.optim, step, step / tc.steps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        with autocast(tc.precision, device):
            out = par(step_fn, batch)  # through the DDP/FSDP wrapper, so gradients synchronise
        loss = out["loss"]
        if not distributed.all_true(bool(torch.isfinite(loss))):  # every rank stops together
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {step}; metrics: "
                                     f"{ {k: float(v) for k, v in out.items() if torch.is_tensor(v) and v.numel() == 1} }")
        loss.backward()
        grad_norm = par.clip_grad_norm_(cfg.optim.grad_clip)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        step += 1
        dt = time.perf_counter() - t0
        elapsed += dt
        step_s.setdefault(str(int(out["seq_len"])) if "seq_len" in out else "all", []).append(dt)
        if step % tc.log_every == 0 or step == tc.steps:
            values = {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in out.items()}
            values = distributed.reduce_metrics(values, sum_keys=("tokens",))  # mean over ranks
            if "tokens" in values:
                values["tokens_per_s"] = values.pop("tokens") / dt  # all ranks' tokens
            last_train = metrics.write(step, "train", time_s=elapsed, lr=lr, grad_norm=float(grad_norm),
                                       step_s=dt, **values)
            bar.update(step, loss=values["loss"], lr=lr)
        t1 = time.perf_counter()
        if evaluate is not None and step % tc.eval_every == 0:
            last_eval = run_eval()
            bar.update(step, **{k: v for k, v in last_eval.items() if k not in ("step", "kind", "time_s")})
        if step % tc.ckpt_every == 0:
            checkpoint()
        elapsed += time.perf_counter() - t1  # wall time of the run (reported, never decisive)
    if evaluate is not None and last_eval.get("step") != step:
        last_eval = run_eval()
    checkpoint()
    bar.close()
    metrics.close()
    distributed.barrier()  # rank 0's files are complete before any rank returns
    return {"step": step, "elapsed_s": elapsed, "stopped_by": "steps",
            "last_train": last_train, "last_eval": last_eval, "step_s": step_s}
