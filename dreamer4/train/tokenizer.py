"""Train the causal tokenizer: `dreamer4 train tokenizer --profile P [key=value ...]`.

Composes `dreamer4.tokenizer.Tokenizer` (network + raw loss terms), the LPIPS metric,
`RunningRMS` normalisation (`eq:tok`: MSE/RMS + 0.2·LPIPS/RMS) and the shared loop
(`dreamer4.train.loop`). Batches are `(tokenizer.batch_size, tokenizer.seq_len)` clips from the
train split, drawn by `dreamer4.data.loader.SequenceLoader` (batch i is a pure function of
(seed, i), so the loader's state is just the next index). Every `train.eval_every` steps the
run reconstructs a fixed set of holdout clips (no masking, fp32) and logs PSNR / SSIM
(`dreamer4.metrics.image`, uint8, per frame then averaged), per time position too: frame 0
has no temporal context, later frames may use the past.

Run folder (`runs/<profile>/tokenizer` unless `run_dir`): config.yaml, metrics.jsonl,
checkpoints/last.pt (resumable; also what `dreamer4 encode` loads), results.json.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from dreamer4.config import Config
from dreamer4.records import run_record
from dreamer4.metrics.perceptual import LPIPS
from dreamer4.tokenizer import Tokenizer, to_uint8
from dreamer4.train.distributed import is_main
from dreamer4.train.logging import RunDir, read_metrics
from dreamer4.train.loop import RunningRMS, autocast, resolve_device, train_loop, weighted_sum


class BatchStream:
    """Resumable iterator over a random-access batch function `batch_fn(i)`; state = next i."""

    def __init__(self, batch_fn: Callable[[int], dict], start: int = 0):
        self.batch_fn, self.index = batch_fn, start

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        batch = self.batch_fn(self.index)
        self.index += 1
        return batch

    def state_dict(self) -> dict:
        return {"index": self.index}

    def load_state_dict(self, state: dict) -> None:
        self.index = int(state["index"])


def loader_config(cfg: Config):
    """The tokenizer's clip sampler: fixed-length uniform windows, no mixtures or flags."""
    tc = cfg.tokenizer
    return dataclasses.replace(cfg.loader, batch_size=tc.batch_size, seq_len=tc.seq_len, long_every=0,
                               length_schedule="alternating", single_image_frac=0.0, relevant_frac=0.0,
                               seed=cfg.loader.seed)


def holdout_clips(loader, n: int, T: int) -> torch.Tensor:
    """`n` clips of T frames evenly spread over the loader's valid windows → uint8 (n, T, H, W, 3)."""
    w = loader.windows(T)
    total = int(w.cum[-1])
    ranks = np.linspace(0, total - 1, num=min(n, total)).round().astype(np.int64)
    ep = np.searchsorted(w.cum, ranks, side="right") - 1
    starts = loader.ep_start[ep] + (ranks - w.cum[ep])
    return torch.from_numpy(loader.image[starts[:, None] + np.arange(T)])


@torch.no_grad()
def reconstruct(tok: Tokenizer, frames: torch.Tensor, batch_size: int = 16,
                precision: str = "fp32") -> torch.Tensor:
    """uint8 clips (n, T, H, W, 3) → uint8 reconstructions (no masking), in chunks."""
    device = next(tok.parameters()).device
    out = []
    for i in range(0, len(frames), batch_size):
        x = frames[i:i + batch_size].to(device)
        with autocast(precision, device):
            out.append(to_uint8(tok.decode(tok.encode(x))).cpu())
    return torch.cat(out)


def evaluate(tok: Tokenizer, clips: torch.Tensor, perceptual: LPIPS | None = None,
             precision: str = "fp32") -> dict:
    """Holdout reconstruction quality: PSNR/SSIM (dB / [0,1]) overall, at frame 0 and the last."""
    from dreamer4.metrics.image import psnr, ssim

    recon = reconstruct(tok, clips, precision=precision)
    p, s = psnr(recon, clips, cap_db=100.0), ssim(recon, clips)  # (n, T) each
    out = {"psnr": float(p.mean()), "ssim": float(s.mean()),
           "psnr_first": float(p[:, 0].mean()), "psnr_last": float(p[:, -1].mean()),
           "ssim_first": float(s[:, 0].mean()), "ssim_last": float(s[:, -1].mean())}
    if perceptual is not None:
        device = next(perceptual.parameters()).device
        d = [perceptual(recon[i:i + 16].to(device).float() / 255, clips[i:i + 16].to(device).float() / 255)
             for i in range(0, len(clips), 16)]
        out["lpips"] = float(torch.cat(d).mean())
    return out


def fit_tokenizer(cfg: Config, run_dir: str | Path, batches: BatchStream, holdout: torch.Tensor,
                  device: torch.device | None = None) -> dict:
    """Train per `cfg` on `batches` (dicts with `image` (B, T, H, W, 3) uint8), evaluating on the
    uint8 `holdout` clips; resumes from `run_dir`. Returns the results record (also written)."""
    if cfg.tokenizer.lr is not None:  # the tokenizer's own peak learning rate
        cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=cfg.tokenizer.lr))
    device = device or resolve_device(cfg.train.device)
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    tc = cfg.tokenizer
    torch.manual_seed(cfg.seed)
    tok = Tokenizer(tc).to(device)
    # LPIPS is always built (holdout LPIPS is reported); it enters the loss only if lpips_weight > 0.
    perceptual = LPIPS(tc.lpips_backbone).to(device)
    loss_lpips = perceptual if tc.lpips_weight > 0 else None
    scales = {"mse": 1.0, **({"lpips": tc.lpips_weight} if loss_lpips is not None else {})}
    norm = RunningRMS(tuple(scales), rate=tc.loss_rms_rate).to(device)
    se, sd = tok.tokens_per_frame
    run = RunDir(run_dir)

    loss_fn = torch.compile(tok.loss) if cfg.train.compile else tok.loss

    def step_fn(batch: dict) -> dict:
        frames = batch["image"].to(device, non_blocking=True)
        terms = loss_fn(frames, loss_lpips, mask=True)
        loss = weighted_sum(norm(terms), scales)
        B, T = frames.shape[:2]
        return {"loss": loss, **{k: v.detach() for k, v in terms.items()},
                "psnr": -10.0 * torch.log10(terms["mse"].detach()), "tokens": B * T * (se + sd)}

    def run_eval() -> dict:
        return evaluate(tok, holdout, perceptual)

    t0 = time.perf_counter()
    summary = train_loop(cfg, run, tok, step_fn, batches, run_eval, extra_modules={"loss_norm": norm},
                         device=device, desc="tokenizer")
    evals = read_metrics(run.metrics_path, "eval")
    record = run_record(cfg, lpips_backbone=perceptual.backbone)
    record.update({
        "kind": "tokenizer",
        "params": tok.num_params(),
        "tokens_per_frame": {"encoder": se, "decoder": sd},
        "bottleneck": {"num_latents": tc.num_latents, "dim": tc.bottleneck_dim,
                       "floats_per_frame": tc.num_latents * tc.bottleneck_dim},
        "holdout_clips": list(holdout.shape[:2]),
        "steps": summary["step"], "train_time_s": summary["elapsed_s"], "stopped_by": summary["stopped_by"],
        "session_wall_s": time.perf_counter() - t0,
        "final": {k: v for k, v in summary["last_eval"].items() if k not in ("kind",)},
        "final_train": summary["last_train"],
        "curve": [{"step": e["step"], "time_s": e["time_s"], "psnr": e["psnr"], "ssim": e["ssim"]} for e in evals],
        "loss_rms": norm.rms(),
    })
    run.finish(record)
    return record


def train_tokenizer(cfg: Config, run_dir: str | Path | None = None, data_dir: str | Path | None = None) -> dict:
    """`dreamer4 train tokenizer`: train on the dataset at `data_dir` (default `cfg.data_dir`)."""
    from dreamer4.data.episodes import Dataset
    from dreamer4.data.loader import SequenceLoader

    run_dir = Path(run_dir) if run_dir is not None else cfg.path(cfg.runs_dir) / "tokenizer"
    ds = Dataset.open(data_dir if data_dir is not None else cfg.path(cfg.data_dir))
    lc = loader_config(cfg)
    train = SequenceLoader(ds, lc, "train")
    with warnings.catch_warnings():
        holdout_loader = SequenceLoader(ds, lc, "holdout")
    holdout = holdout_clips(holdout_loader, cfg.tokenizer.eval_clips, cfg.tokenizer.seq_len)
    del holdout_loader
    record = fit_tokenizer(cfg, run_dir, BatchStream(train.batch), holdout)
    final = record["final"]
    if is_main():  # one summary line per run, not per rank
        print(f"tokenizer: {record['steps']} steps in {record['train_time_s']:.0f}s; holdout "
              f"PSNR {final.get('psnr', float('nan')):.2f} dB, SSIM {final.get('ssim', float('nan')):.4f} "
              f"→ {run_dir}/results.json")
    return record
