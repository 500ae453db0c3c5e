"""Tokenizer speed benchmarks (pytest-benchmark), each asserting the goal it exists for:

- `test_decode_is_a_minor_share_of_an_interactive_frame`: streaming decode at batch 1 (`decode_step`
  with the KV cache, steady state of a full window) takes at most `DECODE_SHARE` of an interactive
  frame of the profile (dynamics K passes + cache write + that decode, `interactive_fps`), both timed
  in this test: the decoder must not be what limits play (measured 16% at small on an AMX Xeon:
  3.8 ms of 23 ms, docs/tokenizer.md "Speed").
- `test_bf16_is_no_slower_where_native`: batched encode + decode under bf16 autocast is no slower than
  fp32 where bf16 runs natively (AMX / AVX-512 BF16; skipped elsewhere, where `precision: auto` is fp32).

Run: `make bench` (or `.venv/bin/python -m pytest -q benchmarks/test_bench_tokenizer.py --benchmark-only`).
Profile: `DREAMER4_BENCH_PROFILE` (default `small`). Threads: `DREAMER4_BENCH_THREADS` (default 1: on a
shared 2-core machine one thread is faster and steadier than two).
"""

from __future__ import annotations

import os
import statistics
import time

import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.dynamics import DynamicsModel
from dreamer4.metrics.speed import interactive_fps
from dreamer4.sampling import InteractiveSampler, StreamDecoder
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.loop import autocast
from dreamer4.train.precision import bf16_native

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))
CPU = torch.device("cpu")
DECODE_SHARE = 0.35


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(THREADS)
    cfg = load_config(PROFILE)
    torch.manual_seed(0)
    return cfg, Tokenizer(cfg.tokenizer).eval()


def _frames(B, T, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, T, H, W, 3), dtype=torch.uint8, generator=g)


def test_decode_is_a_minor_share_of_an_interactive_frame(benchmark, setup):
    cfg, tok = setup
    C = cfg.tokenizer.decoder.context
    x = _frames(1, 1, tok.height, tok.width)
    cache = tok.init_cache(1)
    with torch.no_grad():
        z = tok.encode(x)[:, 0]
        for _ in range(C):  # fill the window: steady state of the sliding cache
            tok.decode_step(z, cache)
    benchmark.pedantic(lambda: tok.decode_step(z, cache), rounds=20, warmup_rounds=2, iterations=1)
    decode_s = benchmark.stats.stats.median
    model = DynamicsModel.from_config(cfg).eval()
    sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tok))
    frame_s = statistics.median(1.0 / interactive_fps(sampler, frames=8, seed=r)["fps"] for r in range(3))
    share = decode_s / frame_s
    benchmark.extra_info.update(profile=PROFILE, threads=THREADS, decode_ms=1e3 * decode_s,
                                frame_ms=1e3 * frame_s, share=share, steps=sampler.steps)
    assert share <= DECODE_SHARE, f"decode takes {100 * share:.0f}% of an interactive frame " \
                                  f"({1e3 * decode_s:.1f} of {1e3 * frame_s:.1f} ms)"


def test_bf16_is_no_slower_where_native(benchmark, setup):
    if not bf16_native(CPU):
        pytest.skip("bf16 is emulated on this CPU (precision auto resolves to fp32 here)")
    cfg, tok = setup
    x = _frames(16, cfg.tokenizer.seq_len, tok.height, tok.width)

    def run(precision):
        with torch.no_grad(), autocast(precision, CPU):
            tok.decode(tok.encode(x))

    seconds = {}
    for precision in ("fp32", "bf16", "fp32", "bf16"):  # interleaved: load drift hits both
        run(precision)
        t0 = time.perf_counter()
        run(precision)
        seconds.setdefault(precision, []).append(time.perf_counter() - t0)
    best = {k: min(v) for k, v in seconds.items()}
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    benchmark.extra_info.update(profile=PROFILE, threads=THREADS, seconds=best,
                                frames_per_s={k: x.shape[0] * x.shape[1] / v for k, v in best.items()})
    assert best["bf16"] <= 1.1 * best["fp32"], best
