"""Tokenizer speed benchmarks (pytest-benchmark): encode+decode frames/s, batched and streaming,
and training throughput (tokens/s, achieved FLOP/s) against this machine's measured matmul peak.

Run: `make bench` (or `.venv/bin/python -m pytest -q benchmarks/test_bench_tokenizer.py --benchmark-only`).
Profile: `DREAMER4_BENCH_PROFILE` (default `small`). Threads: `DREAMER4_BENCH_THREADS` (default 1: on a shared 2-core machine one thread is faster and
steadier than two, whose OpenMP barriers stall whenever a core is taken).

- `batched`: encode+decode of (16 clips × seq_len frames) in one pass, fp32 and bf16 autocast.
- `streaming`: batch 1, frame after frame with the KV caches (`encode_step` + `decode_step`) in
  the steady state of a full window — the per-frame cost inside interactive generation is the
  `decode_step` part alone, reported separately.
- `train`: one optimizer step of `tokenizer.batch_size × seq_len` frames (MSE + LPIPS, MAE), fp32
  and bf16 autocast; `extra_info` holds tokens/s, achieved FLOP/s (3× the forward FLOPs of
  `Tokenizer.flops_per_frame`, LPIPS not counted) and the ratio to the measured peak of a
  (4096 × D) · (D × 4·D) matmul at the model width, in the same precision, in this process.

Numbers on a shared machine are noisy: compare ratios measured in the same run (DESIGN §8).
"""

from __future__ import annotations

import os
import time

import pytest
import torch

from dreamer4.config import load_config
from dreamer4.metrics.perceptual import LPIPS
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.loop import RunningRMS, autocast, make_optimizer, weighted_sum

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(THREADS)
    cfg = load_config(PROFILE)
    torch.manual_seed(0)
    return cfg, Tokenizer(cfg.tokenizer)


def matmul_peak(width: int, precision: str, seconds: float = 1.0) -> float:
    """Best FLOP/s of a (4096, D) @ (D, 4D) matmul at the model width (what the MLPs do)."""
    a, b = torch.randn(4096, width), torch.randn(width, 4 * width)
    best = 0.0
    with torch.no_grad(), autocast(precision, CPU):
        for _ in range(3):
            a @ b
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t = time.perf_counter()
            a @ b
            best = max(best, 2 * 4096 * width * 4 * width / (time.perf_counter() - t))
    return best


def _frames(B, T, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, T, H, W, 3), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_encode_decode_batched(benchmark, setup, precision):
    cfg, tok = setup
    tok.eval()
    B, T = 16, cfg.tokenizer.seq_len
    x = _frames(B, T, tok.height, tok.width)

    def run():
        with torch.no_grad(), autocast(precision, CPU):
            tok.decode(tok.encode(x))

    benchmark.pedantic(run, rounds=5, warmup_rounds=1, iterations=1)
    fps = B * T / benchmark.stats.stats.median
    benchmark.extra_info.update(profile=PROFILE, threads=THREADS, precision=precision, frames=B * T,
                                frames_per_s=fps, params=tok.num_params())


@pytest.mark.parametrize("part", ["encode+decode", "decode"])
def test_streaming_frame_by_frame(benchmark, setup, part):
    cfg, tok = setup
    tok.eval()
    C = cfg.tokenizer.decoder.context
    x = _frames(1, C + 8, tok.height, tok.width)
    cache = tok.init_cache(1)
    with torch.no_grad():
        z = tok.encode(x[:, :1])[:, 0]
        for t in range(C):  # fill the window: steady state of the sliding caches
            tok.decode_step(tok.encode_step(x[:, t], cache), cache)
    state = {"t": C}

    def frame():
        t = state["t"] % x.shape[1]
        state["t"] += 1
        zt = tok.encode_step(x[:, t], cache) if part == "encode+decode" else z
        tok.decode_step(zt, cache)

    benchmark.pedantic(frame, rounds=20, warmup_rounds=2, iterations=1)
    benchmark.extra_info.update(profile=PROFILE, threads=THREADS, precision="fp32", part=part,
                                frames_per_s=1.0 / benchmark.stats.stats.median)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_train_step_throughput(benchmark, setup, precision):
    cfg, tok = setup
    tok.train()
    tc = cfg.tokenizer
    perceptual = LPIPS(tc.lpips_backbone) if tc.lpips_weight > 0 else None
    scales = {"mse": 1.0, **({"lpips": tc.lpips_weight} if perceptual is not None else {})}
    norm = RunningRMS(tuple(scales))
    opt = make_optimizer(tok, cfg.optim)
    x = _frames(tc.batch_size, tc.seq_len, tok.height, tok.width)

    def step():
        with autocast(precision, CPU):
            loss = weighted_sum(norm(tok.loss(x, perceptual)), scales)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(tok.parameters(), cfg.optim.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)

    benchmark.pedantic(step, rounds=5, warmup_rounds=1, iterations=1)
    sec = benchmark.stats.stats.median
    frames = tc.batch_size * tc.seq_len
    flops = 3 * tok.flops_per_frame(tc.seq_len) * frames / sec
    peak = matmul_peak(tc.encoder.width, precision)
    benchmark.extra_info.update(
        profile=PROFILE, threads=THREADS, precision=precision, step_s=sec, frames_per_s=frames / sec,
        tokens_per_s=frames * sum(tok.tokens_per_frame) / sec, achieved_flops=flops, matmul_peak_flops=peak,
        fraction_of_peak=flops / peak, lpips=perceptual is not None)
