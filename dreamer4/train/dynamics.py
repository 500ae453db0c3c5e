"""Train the dynamics model on cached tokenizer latents: `dreamer4 train dynamics --profile P [k=v ...]`.

Composes `dreamer4.dynamics.DynamicsModel` (network), `dreamer4.objectives` (the configured
objective, pure), `RunningRMS` loss normalisation and the shared loop (`dreamer4.train.loop`:
AdamW + warmup/cosine, bf16 autocast, time budget, atomic checkpoints, exact resume).

Batches (dicts): `z` (B, T, N_b, D_b) float latents, `action` (B, T) int64, `action_mask` (B, T) bool,
`single_image` (B,) bool — plus whatever else the loader adds (ignored). `fit_dynamics` takes any
resumable iterator of such dicts; `train_dynamics` builds one from a latent cache.

Batch lengths. The paper alternates many short batches (T1) with occasional long ones (T2 > C)
and finetunes on long batches only at the end (§3.4 "Sequence length"). The schedule is the
loader's (`loader.seq_len`, `loader.long_seq_len`, `loader.long_every`, `loader.length_schedule`;
batch i is long iff `(i + 1) % long_every == 0`); long-only finetuning is a second run resumed from
the first one's checkpoint with `loader.length_schedule=long` (`init_from`). Whenever long batches
are drawn, T2 must exceed the context C (else the model always sees a start frame in its window).

Evaluation every `train.eval_every` steps (fixed holdout windows, fixed noise, fp32):
- `holdout_loss`: the training objective on holdout windows (same (τ, d) draws every time);
- rollouts: `sampling.eval_rollouts` windows; the first `sampling.eval_context` frames are context,
  the next `sampling.eval_frames` are generated with the KV cache from the true actions;
  `rollout_mse` (latent MSE to the ground truth, mean over frames) plus first/last frame.

`train.compile=true` compiles the transformer for the training forwards
(`DynamicsModel.compile_for_training`): 1.7× faster steps on 2 CPU cores (0.14 vs 0.24 s, DF + context
skip at small); the cold compile (≈ 100 s) is part of the time budget.

Run folder (`runs/<profile>/dynamics` unless `run_dir`): config.yaml, metrics.jsonl,
checkpoints/last.pt, results.json (train-step seconds median, params, final metrics).

Latent cache layout (what `train_dynamics` reads; see `latent_file`): one `.npy` of shape
(frames, N_b, D_b) per episode, at `<latents_dir>/<episode file>` with the suffix `.npy`,
next to the dataset whose manifest lists the episodes (actions, splits, events come from it).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from dreamer4.config import Config, check_context_lengths
from dreamer4.errors import ConfigError
from dreamer4.records import run_record
from dreamer4.dynamics import DynamicsModel
from dreamer4.objectives import dynamics_loss
from dreamer4.sampling import InteractiveSampler
from dreamer4.train.checkpoint import load_checkpoint
from dreamer4.train.distributed import is_main
from dreamer4.train.logging import RunDir, read_metrics
from dreamer4.train.loop import RunningRMS, resolve_device, train_loop, weighted_sum
from dreamer4.train.tokenizer import BatchStream

LOSS_SCALES = {"dynamics": 1.0}
SKIP_INIT_BATCHES = 8  # batches whose latents set the context-skip gain of a fresh model


# --------------------------------------------------------------------------- checks


def check_lengths(cfg: Config) -> None:
    """T2 > C whenever long batches are drawn (paper §3.4); `config.check_context_lengths`, which
    `load_config` applies too (kept for configs built with `dataclasses.replace`)."""
    check_context_lengths(cfg)


# --------------------------------------------------------------------------- step and eval


def _action_to(action, device):
    """An action value (tensor, or dict per component: `dreamer4.actions`) on `device`."""
    return {k: v.to(device) for k, v in action.items()} if isinstance(action, dict) else action.to(device)


def _action_slice(action, sl: slice):
    """Frames `sl` (dim 1) of an action value."""
    return {k: v[:, sl] for k, v in action.items()} if isinstance(action, dict) else action[:, sl]


def make_step_fn(model: DynamicsModel, cfg: Config, norm: RunningRMS, device: torch.device):
    S = model.tokens_per_frame

    def step_fn(batch: dict) -> dict:
        z1 = batch["z"].to(device, non_blocking=True).float()
        action = _action_to(batch["action"], device)
        mask = batch["action_mask"].to(device)
        single = batch["single_image"].to(device)

        def f(z, tau, d):
            return model(z, tau, d, action, mask, single).pred.float()

        out = dynamics_loss(f, z1, cfg.objective)  # noise and (τ, d) from the global RNG (checkpointed)
        loss = weighted_sum(norm(out.terms), LOSS_SCALES)
        B, T = z1.shape[:2]
        return {"loss": loss, **{k: v.detach() for k, v in out.terms.items()},
                **{k: v.detach() for k, v in out.metrics.items()}, "seq_len": T, "tokens": B * T * S}

    return step_fn


@torch.no_grad()
def evaluate(model: DynamicsModel, cfg: Config, holdout: dict, device: torch.device) -> dict:
    """Holdout objective and action-conditioned rollouts (see the module docstring)."""
    z = holdout["z"].to(device).float()
    action, mask = _action_to(holdout["action"], device), holdout["action_mask"].to(device)
    g = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    f = lambda zz, tau, d: model(zz, tau, d, action, mask).pred.float()  # noqa: E731
    out = dynamics_loss(f, z, cfg.objective, generator=g)
    result = {"holdout_loss": float(out.terms["dynamics"]), **{f"holdout_{k}": float(v) for k, v in out.metrics.items()}}
    sc = cfg.sampling
    Tc = sc.eval_context
    sampler = InteractiveSampler(model, cfg.objective, sc)
    gen = sampler.generate(sc.eval_frames, context=z[:, :Tc] if Tc else None,
                           context_action=_action_slice(action, slice(None, Tc)) if Tc else None,
                           context_mask=mask[:, :Tc] if Tc else None,
                           actions=_action_slice(action, slice(Tc, Tc + sc.eval_frames)), generator=g)
    err = (gen["z"] - z[:, Tc:Tc + sc.eval_frames]).pow(2).mean(dim=(0, 2, 3))  # per generated frame
    result.update(rollout_mse=float(err.mean()), rollout_mse_first=float(err[0]), rollout_mse_last=float(err[-1]))
    return result


# --------------------------------------------------------------------------- fit


def fit_dynamics(cfg: Config, run_dir: str | Path, batches, holdout: dict, device: torch.device | None = None,
                 init_from: str | Path | None = None) -> dict:
    """Train per `cfg` on `batches` (resumable iterator of batch dicts), evaluating on `holdout`
    (a batch dict of (n, eval_context + eval_frames) windows); resumes from `run_dir`.
    `init_from`: a checkpoint whose model weights start a fresh run (e.g. long-only finetuning)."""
    check_lengths(cfg)
    device = device or resolve_device(cfg.train.device)
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.seed)
    model = DynamicsModel.from_config(cfg).to(device)
    run = RunDir(run_dir)
    if init_from is not None and not run.last_ckpt.exists():
        model.load_state_dict(load_checkpoint(init_from, map_location=device)["model"])
    elif model.context_skip and not run.last_ckpt.exists():
        # data-dependent init from the stream's first batches, read without advancing it
        if not isinstance(batches, BatchStream):
            raise TypeError("dynamics.context_skip=true initialises from the data: batches must be a BatchStream")
        zs = [batches.batch_fn(i)["z"].float() for i in range(SKIP_INIT_BATCHES)]
        T = min(z.shape[1] for z in zs)  # short and long batches alike (the schedule may draw both)
        model.init_context_skip(torch.cat([z[:, :T] for z in zs]))
    if cfg.train.compile:
        model.compile_for_training()  # the compile (a minute or two on 2 cores) counts toward the time budget
    norm = RunningRMS(tuple(LOSS_SCALES), rate=cfg.objective.loss_rms_rate).to(device)
    t0 = time.perf_counter()
    summary = train_loop(cfg, run, model, make_step_fn(model, cfg, norm, device), batches,
                         lambda: evaluate(model, cfg, holdout, device), extra_modules={"loss_norm": norm},
                         device=device, desc="dynamics")
    evals = read_metrics(run.metrics_path, "eval")
    by_len = summary["step_s"]  # every step of this process, by batch length
    steps_s = [dt for v in by_len.values() for dt in v]
    record = run_record(cfg)
    record.update({
        "kind": "dynamics",
        "params": model.num_params(),
        "tokens_per_frame": model.tokens_per_frame,
        "layout": repr(model.layout),
        "steps": summary["step"], "train_time_s": summary["elapsed_s"], "stopped_by": summary["stopped_by"],
        "session_wall_s": time.perf_counter() - t0,
        # medians over every step this process ran (after a resume: the resumed part)
        "train_step_s": statistics.median(steps_s) if steps_s else None,
        "train_step_s_by_len": {k: statistics.median(v) for k, v in sorted(by_len.items(), key=lambda kv: int(kv[0]))},
        "final": {k: v for k, v in summary["last_eval"].items() if k != "kind"},
        "final_train": summary["last_train"],
        "curve": [{k: e.get(k) for k in ("step", "time_s", "holdout_loss", "rollout_mse")} for e in evals],
        "loss_rms": norm.rms(),
        "init_from": str(init_from) if init_from is not None else None,
    })
    run.finish(record)
    return record


# --------------------------------------------------------------------------- latent cache


def latent_file(latents_dir: str | Path, episode_file: str) -> Path:
    """Where the cached latents of one dataset episode live (see the module docstring)."""
    return Path(latents_dir) / Path(episode_file).with_suffix(".npy")


def latent_loader(data_dir: str | Path, latents_dir: str | Path, loader_cfg, split: str, latent_shape):
    """A `SequenceLoader` whose per-frame array is the latent cache instead of pixels: windows,
    lengths, single-image flags and action masks are the data loader's; batches carry `z`."""
    from dreamer4.data.loader import SequenceLoader

    class LatentSequenceLoader(SequenceLoader):
        def _load(self) -> None:
            # The pixel array is replaced by latents; everything else is loaded as usual. Reading an
            # episode still decodes its frames once (transiently), which keeps this in step with
            # the loader's own validation.
            super()._load()
            n = int(self.ep_start[-1])
            self.image = np.empty((n, *latent_shape), np.float32)
            for i, info in enumerate(self.episodes):
                path = latent_file(latents_dir, info.file)
                if not path.is_file():
                    raise FileNotFoundError(f"no cached latents for episode {info.file!r} at {str(path)!r}; "
                                            f"run `dreamer4 encode` first")
                z = np.load(path, mmap_mode="r")
                if z.shape != (info.frames, *latent_shape):
                    raise ValueError(f"{str(path)!r} holds latents {z.shape}, expected "
                                     f"{(info.frames, *latent_shape)} (frames, N_b, D_b)")
                self.image[self.ep_start[i]:self.ep_start[i + 1]] = z

        def batch(self, index: int) -> dict:
            b = super().batch(index)
            b["z"] = b.pop("image")
            return b

    return LatentSequenceLoader(data_dir, loader_cfg, split)


def holdout_windows(loader, n: int, T: int) -> dict:
    """`n` fixed holdout windows of T frames, evenly spread, with labels (a batch dict)."""
    w = loader.windows(T)
    total = int(w.cum[-1])
    ranks = np.linspace(0, total - 1, num=min(n, total)).round().astype(np.int64)
    ep = np.searchsorted(w.cum, ranks, side="right") - 1
    idx = (loader.ep_start[ep] + (ranks - w.cum[ep]))[:, None] + np.arange(T)
    mask = loader.action_mask_frames[idx]
    from dreamer4.data.loader import to_torch

    return {"z": torch.from_numpy(loader.image[idx]), "action": to_torch(loader.action_value(idx, mask)),
            "action_mask": torch.from_numpy(mask), "single_image": torch.zeros(len(idx), dtype=torch.bool)}


def train_dynamics(cfg: Config, run_dir: str | Path | None = None, latents_dir: str | Path | None = None,
                   data_dir: str | Path | None = None, init_from: str | Path | None = None) -> dict:
    """`dreamer4 train dynamics`: train on the latent cache at `latents_dir` (default
    `<runs_dir>/latents`) of the dataset at `data_dir` (default `cfg.data_dir`)."""
    import warnings

    run_dir = Path(run_dir) if run_dir is not None else cfg.path(cfg.runs_dir) / "dynamics"
    data_dir = Path(data_dir) if data_dir is not None else cfg.path(cfg.data_dir)
    latents_dir = Path(latents_dir) if latents_dir is not None else cfg.path(cfg.runs_dir) / "latents"
    check_lengths(cfg)
    shape = (cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim)
    train = latent_loader(data_dir, latents_dir, cfg.loader, "train", shape)
    if train.action_space.name != cfg.dynamics.action_space:
        raise ConfigError(f"dynamics.action_space={cfg.dynamics.action_space} but the dataset {str(data_dir)!r} "
                          f"holds {train.action_space.name} actions")
    sc = cfg.sampling
    hold_cfg = dataclasses.replace(cfg.loader, seq_len=sc.eval_context + sc.eval_frames, long_every=0,
                                   length_schedule="alternating", single_image_frac=0.0, relevant_frac=0.0)
    with warnings.catch_warnings():
        holdout_loader = latent_loader(data_dir, latents_dir, hold_cfg, "holdout", shape)
    holdout = holdout_windows(holdout_loader, sc.eval_rollouts, sc.eval_context + sc.eval_frames)
    del holdout_loader
    record = fit_dynamics(cfg, run_dir, BatchStream(train.batch), holdout, init_from=init_from)
    final = record["final"]
    if is_main():  # one summary line per run, not per rank
        print(f"dynamics: {record['steps']} steps in {record['train_time_s']:.0f}s "
              f"(median step {record['train_step_s'] or float('nan'):.3f}s); holdout loss "
              f"{final.get('holdout_loss', float('nan')):.4f}, rollout MSE {final.get('rollout_mse', float('nan')):.4f} "
              f"→ {run_dir}/results.json")
    return record
