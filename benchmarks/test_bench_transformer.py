"""Benchmarks of the block-causal transformer (`dreamer4.nn`): training throughput and streaming.

- `test_train_step`: forward + backward tokens/s of a small tokenizer-like config (width 192,
  depth 4, 4 heads, 64 patch tokens on an 8×8 grid + 32 latents, B=2, T=8, C=16), for dense
  attention in every layer vs time-only attention every 4th layer, soft cap on/off, fp32 vs
  bf16 autocast.
- `test_stream_step`: one generated frame at context C=32 (batch 1, 22 tokens per frame:
  action, shortcut, 4 registers, 16 spatial), reading a KV cache that holds 31 frames vs
  recomputing the whole 32-frame window without a cache.

Run: `make bench` or `.venv/bin/python -m pytest benchmarks/test_bench_transformer.py --benchmark-only`.
Each result's `extra_info` carries tokens/s, FLOPs per token, achieved GFLOP/s and the thread
count. Compare rows as ratios within one run: the CPU is shared.
"""

from __future__ import annotations

import pytest
import torch

from dreamer4.nn import Group, TokenLayout, Transformer

MODES = {"dense": (1, "dense"), "time4": (4, "time")}


def _model(mode, softcap, context, kv_heads=4):
    every, kind = MODES[mode]
    torch.manual_seed(0)
    return Transformer(192, 4, 4, kv_heads, softcap=softcap, temporal_every=every, temporal_mode=kind,
                       context=context)


def _autocast(precision):
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


@pytest.mark.parametrize("mode,softcap,precision", [
    ("dense", 50.0, "fp32"), ("dense", 50.0, "bf16"), ("dense", None, "bf16"),
    ("time4", 50.0, "fp32"), ("time4", 50.0, "bf16"), ("time4", None, "bf16"),
])
def test_train_step(benchmark, mode, softcap, precision):
    layout = TokenLayout([Group("patches", 64, (8, 8)), Group("latents", 32)],
                         {"patches": ["patches"], "latents": ["patches", "latents"]})
    B, T = 2, 8
    model = _model(mode, softcap, context=16).train()
    x = torch.randn(B, T, layout.size, model.width)

    def step():
        with _autocast(precision):
            y = model(x, layout)
        y.float().square().mean().backward()

    benchmark.pedantic(step, rounds=5, warmup_rounds=1)
    seconds = benchmark.stats.stats.min  # best round: the least disturbed by other load
    tokens = B * T * layout.size
    flops = 3 * model.flops_per_token(layout.size, T) * tokens  # fwd + bwd ≈ 3 × fwd
    benchmark.extra_info.update(tokens_per_s=tokens / seconds, gflops_per_s=flops / seconds / 1e9,
                                flops_per_token_fwd=model.flops_per_token(layout.size, T),
                                params=model.num_params(), threads=torch.get_num_threads())


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("method", ["cache", "recompute"])
@pytest.mark.parametrize("mode", ["dense", "time4"])
def test_stream_step(benchmark, mode, method, precision):
    C = 32
    layout = TokenLayout([("actions", 1), ("shortcut", 1), ("registers", 4), ("spatial", 16)])
    model = _model(mode, 50.0, context=C, kv_heads=2).eval()
    x = torch.randn(1, C, layout.size, model.width)
    with torch.no_grad(), _autocast(precision):
        if method == "cache":
            cache = model.init_cache(1)
            model(x[:, : C - 1], layout, cache=cache, write=True)  # prefill: the cache holds C − 1 frames
            assert cache.frames == C - 1

            def step():  # one pass for the newest frame (a sampler runs K of these per frame)
                with torch.no_grad(), _autocast(precision):
                    return model(x[:, C - 1 :], layout, cache=cache)
        else:

            def step():
                with torch.no_grad(), _autocast(precision):
                    return model(x, layout)[:, -1:]

    benchmark.pedantic(step, rounds=20, warmup_rounds=2)
    seconds = benchmark.stats.stats.min  # best round: the least disturbed by other load
    flops = model.flops_per_token(layout.size) * layout.size if method == "cache" else \
        model.flops_per_token(layout.size, C) * layout.size * C
    benchmark.extra_info.update(ms_per_frame_pass=seconds * 1e3, gflops_per_s=flops / seconds / 1e9,
                                threads=torch.get_num_threads())
