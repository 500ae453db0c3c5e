"""Dynamics speed benchmarks (pytest-benchmark): the speed ratios the design asks for, all measured in
this process (DESIGN §8: compare ratios, not absolutes). Absolute interactive FPS is gated by
`make regress` (benchmarks/test_bench_regress.py), not here.

Run: `make bench` (or `.venv/bin/python -m pytest -q benchmarks/test_bench_dynamics.py --benchmark-only`).
Profile: `DREAMER4_BENCH_PROFILE` (default `small`). Threads: `DREAMER4_BENCH_THREADS` (default 1,
which is more stable than 2 on a shared 2-core machine).

Goals checked here (dynamics only; the tokenizer decoder's share is asserted in test_bench_tokenizer.py):
- FPS(K=4) / FPS(K=64) ≥ 10 without decode; the decode-included ratio is in `extra_info`.
- the KV cache ≥ 3× faster per frame than recomputing a 32-frame window.
- `train.precision: auto` no slower than fp32.
"""

import os

import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.dynamics import DynamicsModel
from dreamer4.metrics.speed import (
    cached_frame_seconds,
    dynamics_train_step,
    interactive_fps,
    recompute_frame_seconds,
)
from dreamer4.sampling import InteractiveSampler, StreamDecoder
from dreamer4.tokenizer import Tokenizer

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(THREADS)
    cfg = load_config(PROFILE)
    torch.manual_seed(0)
    model = DynamicsModel.from_config(cfg).eval()
    decoder = StreamDecoder(Tokenizer(cfg.tokenizer).eval())
    return cfg, model, decoder


def test_fps_ratio_k4_vs_k64(benchmark, setup):
    cfg, model, decoder = setup
    out = {}
    for steps in (4, 64):
        sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=decoder, steps=steps)
        frames = 12 if steps == 4 else 4
        out[steps] = {"decode": interactive_fps(sampler, frames=frames, warmup=model.context)["fps"],
                      "no_decode": interactive_fps(sampler, frames=frames, warmup=model.context, decode=False)["fps"]}
    ratio = out[4]["no_decode"] / out[64]["no_decode"]
    benchmark.extra_info.update(fps=out, ratio_no_decode=ratio, ratio_with_decode=out[4]["decode"] / out[64]["decode"])
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    assert ratio >= 10, f"FPS(K=4)/FPS(K=64) = {ratio:.1f} < 10 (dynamics only): {out}"


def test_cache_speedup_at_context_32(benchmark, setup):
    # no long batches are drawn here; with them the profile's T2 (32 at small) would have to exceed C
    cfg = load_config(PROFILE, overrides=["dynamics.transformer.context=32", "loader.long_every=0"])
    torch.manual_seed(0)
    model = DynamicsModel.from_config(cfg).eval()
    sampler = InteractiveSampler(model, cfg.objective, cfg.sampling)
    cached = cached_frame_seconds(sampler, 32, repeats=5)["frame_s_median"]
    recompute = recompute_frame_seconds(sampler, 32, repeats=3)["frame_s_median"]
    benchmark.extra_info.update(cached_s=cached, recompute_s=recompute, speedup=recompute / cached)
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    assert recompute / cached >= 3, f"cache speed-up {recompute / cached:.1f}× < 3× at context 32"


def test_auto_precision_is_no_slower_than_fp32(benchmark):
    """`train.precision: auto` must never pick an emulated bf16 (AVX2: ~10× slower steps): the profile's
    train step under auto vs forced fp32, in this run. Goal: auto ≤ 1.15 × fp32 (equal on AVX2, where auto
    is fp32; faster on AMX / AVX-512 BF16, where auto is bf16)."""
    from dreamer4.metrics.speed import train_step_seconds
    from dreamer4.train.precision import precision_record

    torch.set_num_threads(THREADS)
    seconds = {}
    for precision in ("fp32", "auto"):
        cfg = load_config(PROFILE, overrides=[f"train.precision={precision}"])
        seconds[precision] = train_step_seconds(dynamics_train_step(cfg), steps=4, warmup=1)["train_step_s"]
    rec = precision_record("auto", "cpu")
    benchmark.extra_info.update(profile=PROFILE, threads=THREADS, auto_resolved=rec["resolved"],
                                detected_by=rec["detected_by"], fp32_step_s=seconds["fp32"],
                                auto_step_s=seconds["auto"], ratio=seconds["auto"] / seconds["fp32"])
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    assert seconds["auto"] <= 1.15 * seconds["fp32"], (rec, seconds)
