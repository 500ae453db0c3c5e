"""Benchmarks of the block-causal transformer (`dreamer4.nn`), each asserting the goal it exists for:

- `test_time_layers_train_faster_than_dense`: forward + backward of a small tokenizer-like config
  (width 192, depth 4, 4 heads, 64 patch tokens on an 8×8 grid + 32 latents, B=2, T=8, C=16): long
  context only every 4th layer (`time4`) must train ≥ 1.25× faster than dense attention in every
  layer — the efficiency the cascade row "time-factorized long context" is there for (measured 1.9×
  fp32 on an AMX Xeon, docs/transformer.md).
- `test_stream_step`: one generated frame at context C=32 (batch 1, 22 tokens per frame: action,
  shortcut, 4 registers, 16 spatial), reading a KV cache that holds 31 frames must be ≥ 3× faster
  than recomputing the whole 32-frame window without a cache.

Run: `make bench` or `.venv/bin/python -m pytest benchmarks/test_bench_transformer.py --benchmark-only`.
`extra_info` carries tokens/s or ms per pass, achieved GFLOP/s and the thread count. Both sides of
each ratio are timed in the same test (the CPU is shared).
"""

from __future__ import annotations

import time

import pytest
import torch

from dreamer4.nn import Group, TokenLayout, Transformer

MODES = {"dense": (1, "dense"), "time4": (4, "time")}


def _model(mode, softcap, context, kv_heads=4):
    every, kind = MODES[mode]
    torch.manual_seed(0)
    return Transformer(192, 4, 4, kv_heads, softcap=softcap, temporal_every=every, temporal_mode=kind,
                       context=context)


def _best(fn, rounds: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def test_time_layers_train_faster_than_dense(benchmark):
    layout = TokenLayout([Group("patches", 64, (8, 8)), Group("latents", 32)],
                         {"patches": ["patches"], "latents": ["patches", "latents"]})
    B, T = 2, 8
    x = torch.randn(B, T, layout.size, 192)
    seconds, flops = {}, {}
    for mode in MODES:
        model = _model(mode, 50.0, context=16).train()

        def step():
            model(x, layout).float().square().mean().backward()

        seconds[mode] = _best(step, rounds=4)  # best round: the least disturbed by other load
        flops[mode] = 3 * model.flops_per_token(layout.size, T) * B * T * layout.size
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    ratio = seconds["dense"] / seconds["time4"]
    benchmark.extra_info.update(step_s=seconds, gflops_per_s={m: flops[m] / seconds[m] / 1e9 for m in MODES},
                                tokens_per_s={m: B * T * layout.size / seconds[m] for m in MODES},
                                speedup=ratio, threads=torch.get_num_threads())
    assert ratio >= 1.25, f"time-every-4 trains only {ratio:.2f}× faster than dense: {seconds}"


@pytest.mark.parametrize("mode", ["dense", "time4"])
def test_stream_step(benchmark, mode):
    C = 32
    layout = TokenLayout([("actions", 1), ("shortcut", 1), ("registers", 4), ("spatial", 16)])
    model = _model(mode, 50.0, context=C, kv_heads=2).eval()
    x = torch.randn(1, C, layout.size, model.width)
    with torch.no_grad():
        cache = model.init_cache(1)
        model(x[:, : C - 1], layout, cache=cache, write=True)  # prefill: the cache holds C − 1 frames
        assert cache.frames == C - 1

        def cached():  # one pass for the newest frame (a sampler runs K of these per frame)
            return model(x[:, C - 1 :], layout, cache=cache)

        def recompute():
            return model(x, layout)[:, -1:]

        seconds = {"cache": _best(cached, rounds=20), "recompute": _best(recompute, rounds=5)}
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    flops = {"cache": model.flops_per_token(layout.size) * layout.size,
             "recompute": model.flops_per_token(layout.size, C) * layout.size * C}
    benchmark.extra_info.update(ms_per_frame_pass={k: 1e3 * v for k, v in seconds.items()},
                                gflops_per_s={k: flops[k] / seconds[k] / 1e9 for k in seconds},
                                threads=torch.get_num_threads())
    speedup = seconds["recompute"] / seconds["cache"]
    assert speedup >= 3, f"cache speed-up {speedup:.1f}× < 3× at context {C} ({mode}): {seconds}"
