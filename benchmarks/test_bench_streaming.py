"""Streaming speed (pytest-benchmark): the fast interactive path vs the eager reference path (issue 19).

The interactive step — K passes + cache write + decode, batch 1 — on the default fast path
(`sampling.fast`: `DynamicsStream` / `DecodeStream` on `dreamer4.nn.stream`, compiled at batch 1) against
`sampling.fast=false`, interleaved repeat by repeat in one process (the CPU is shared: compare ratios),
at the benchmark profile and at a peer-like size (`PEER`). Checked: the same frames (latents and pixels
within float tolerance — an inductor miscompile would show here) and fast ≥ 1.5 × eager (a regression
guard). The issue's goals (≥ 3× and ≥ 60 FPS at small, ≥ 30 FPS peer-like) are reported in `extra_info`
(`goals`), with the one-off compile seconds, the paths, the thread count and (1 thread) per-frame thread
CPU time (`cpu_ms`: min / median of 60 interleaved frames, also for the fast path without compile — the
cost insensitive to a busy machine).

Run: `.venv/bin/python -m pytest -q benchmarks/test_bench_streaming.py --benchmark-only -s`.
Profile: `DREAMER4_BENCH_PROFILE` (default `small`). Threads: `DREAMER4_BENCH_THREADS` (default 1).
"""

import os
import statistics
import time

import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.dynamics import DynamicsModel
from dreamer4.metrics.speed import interactive_fps
from dreamer4.nn.stream import compile_seconds
from dreamer4.sampling import InteractiveSampler, StreamDecoder
from dreamer4.tokenizer import Tokenizer

PROFILE = os.environ.get("DREAMER4_BENCH_PROFILE", "small")
THREADS = int(os.environ.get("DREAMER4_BENCH_THREADS", "1"))

# The size of a public PyTorch Dreamer 4 port (DESIGN §8, "peer-like"): tokenizer width 128 × 4 layers, patch 4,
# 16 latents × 32; dynamics width 192 × 6 layers, 4 heads without GQA, 8 spatial tokens × 64, 4 registers, a time
# layer every 4, context 16. What the port does not fix (tokenizer heads, its temporal layers) follows `small`.
PEER = ["tokenizer.patch=4", "tokenizer.pad=[0,0]", "tokenizer.num_latents=16", "tokenizer.bottleneck_dim=32",
        "tokenizer.latent_layout=free", *(f"tokenizer.{side}.{kv}" for side in ("encoder", "decoder")
                                          for kv in ("width=128", "depth=4", "heads=4", "kv_heads=4")),
        "dynamics.spatial_tokens=8", "dynamics.registers=4", "dynamics.transformer.width=192",
        "dynamics.transformer.depth=6", "dynamics.transformer.heads=4", "dynamics.transformer.kv_heads=4",
        "dynamics.transformer.temporal_every=4", "dynamics.transformer.temporal_mode=time",
        "dynamics.transformer.context=16"]
GOALS = {"profile": {"fps": 60.0, "speedup": 3.0}, "peer": {"fps": 30.0}}


def _cpu_ms(samplers: dict, frames: int = 60) -> dict:
    """Per-frame thread CPU time (ms; min and median) of a frame and of its step, the paths interleaved frame
    by frame: what a frame costs this process, insensitive to waiting for a core on a shared machine
    (1 thread only: `thread_time` counts the calling thread)."""
    g = {f: torch.Generator().manual_seed(5) for f in samplers}
    out = {f: {"frame": [], "step": []} for f in samplers}  # by path name
    with torch.inference_mode():
        for f, s in samplers.items():
            s.reset(1, generator=g[f])
            for t in range(s.model.context):  # a full window first
                s.decode(s.step(t % 17, g[f]))
        for t in range(frames):
            for f, s in samplers.items():
                t0 = time.thread_time()
                z = s.step(t % 17, g[f])
                t1 = time.thread_time()
                s.decode(z)
                out[f]["frame"].append(time.thread_time() - t0)
                out[f]["step"].append(t1 - t0)
    return {f: {k: {"min": 1e3 * min(v), "median": 1e3 * statistics.median(v)} for k, v in d.items()}
            for f, d in out.items()}


@pytest.mark.parametrize("size", ["profile", "peer"])
def test_fast_vs_eager_streaming(benchmark, size):
    """Interactive FPS (batch 1, K = 4, decode included), fast vs eager, interleaved."""
    torch.set_num_threads(THREADS)
    cfg = load_config(PROFILE, overrides=PEER if size == "peer" else [])
    torch.manual_seed(0)
    model = DynamicsModel.from_config(cfg).eval()
    tok = Tokenizer(cfg.tokenizer).eval()
    with torch.no_grad():  # untrained weights are fine for speed; non-zero heads make the equality check bite
        torch.nn.init.normal_(tok.to_pixels.weight, std=0.02)
        torch.nn.init.normal_(model.spatial_out.weight, std=0.02)
    samplers = {fast: InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tok),
                                         steps=4, fast=fast) for fast in (False, True)}
    fused = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tok), steps=4, compile=False)
    t0, c0 = time.perf_counter(), compile_seconds()
    frames = model.context + 4  # past the window: the fast path's ring wraps
    ref = [samplers[f].generate(frames, actions=torch.arange(frames)[None] % 17,
                                generator=torch.Generator().manual_seed(1), decode=True) for f in (False, True)]
    first_s = time.perf_counter() - t0
    torch.testing.assert_close(ref[1]["z"], ref[0]["z"], rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(ref[1]["pixels"], ref[0]["pixels"], rtol=1e-3, atol=1e-4)
    fps = {False: [], True: []}
    for r in range(3):
        for fast in (False, True):
            fps[fast].append(interactive_fps(samplers[fast], frames=24, seed=r)["fps"])
    eager, fast = statistics.median(fps[False]), statistics.median(fps[True])
    achieved = {"fps": fast, "speedup": fast / eager}
    cpu = _cpu_ms({"eager": samplers[False], "fused": fused, "compiled": samplers[True]}) if THREADS == 1 else None
    benchmark.extra_info.update(
        profile=PROFILE, size=size, threads=THREADS, precision="fp32", steps=4, decode=True, batch_size=1,
        path=samplers[True].path, decode_path=samplers[True].decode.path, fps_eager=eager, fps_fast=fast,
        speedup=fast / eager, fps_eager_repeats=fps[False], fps_fast_repeats=fps[True],
        compile_s=compile_seconds() - c0, first_generate_s=first_s, cpu_ms=cpu,
        params={"dynamics": model.num_params(), "tokenizer": tok.num_params()},
        goals={k: {"goal": v, "achieved": achieved[k], "met": achieved[k] >= v} for k, v in GOALS[size].items()})
    print(f"\n{size}: eager {eager:.1f} FPS, fast ({samplers[True].path}) {fast:.1f} FPS, {fast / eager:.2f}×, "
          f"compile {compile_seconds() - c0:.1f} s, {THREADS} thread(s); CPU ms/frame (min/median) " +
          ("" if cpu is None else ", ".join(f"{k} {v['frame']['min']:.1f}/{v['frame']['median']:.1f} "
                                            f"(step {v['step']['min']:.1f})" for k, v in cpu.items())))
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    assert fast >= 1.5 * eager, f"fast path {fast:.1f} FPS < 1.5 × eager {eager:.1f} FPS ({size}, {THREADS} threads)"


@pytest.mark.parametrize("mode", ["dense", "time4"])
def test_stream_pass_fast_vs_kv_cache(benchmark, mode):
    """One transformer pass for the newest frame at C = 32 (batch 1, width 192, depth 4, 4 heads / 2 KV heads,
    soft cap 50, S = 22: action, shortcut, 4 registers, 16 spatial; 31 frames held), as in
    benchmarks/test_bench_transformer.py: `KVCache` + `Transformer.forward` vs `StreamingPass` eager
    (fused) and compiled, interleaved; only the 16 spatial outputs are read. Checked: equal outputs."""
    from dreamer4.nn import TokenLayout, Transformer
    from dreamer4.nn.stream import StreamingPass

    torch.set_num_threads(THREADS)
    C, every, kind = 32, *{"dense": (1, "dense"), "time4": (4, "time")}[mode]
    torch.manual_seed(0)
    model = Transformer(192, 4, 4, 2, softcap=50.0, temporal_every=every, temporal_mode=kind, context=C).eval()
    layout = TokenLayout([("actions", 1), ("shortcut", 1), ("registers", 4), ("spatial", 16)])
    spatial = layout.slice("spatial")
    x = torch.randn(1, C, layout.size, model.width)
    with torch.inference_mode():
        cache = model.init_cache(1)
        model(x[:, : C - 1], layout, cache=cache, write=True)
        passes = {"kv_cache": lambda: model(x[:, C - 1:], layout, cache=cache)[:, 0, spatial]}
        c0 = compile_seconds()
        for name, compile in (("fused", False), ("compiled", True)):
            sp = StreamingPass(model, layout, 1, outputs=spatial, compile=compile)
            for t in range(C - 1):
                sp(x[:, t], write=True, output=False)
            passes[name] = (lambda sp=sp: sp(x[:, C - 1], write=False))
        ref = passes["kv_cache"]()
        for name in ("fused", "compiled"):
            torch.testing.assert_close(passes[name](), ref, rtol=1e-4, atol=1e-5)
        times = {name: [] for name in passes}
        for _ in range(30):
            for name, f in passes.items():
                t0 = time.perf_counter()
                f()
                times[name].append(time.perf_counter() - t0)
    ms = {name: 1e3 * min(v) for name, v in times.items()}  # best round: the least disturbed by other load
    benchmark.extra_info.update(mode=mode, threads=THREADS, precision="fp32", ms_per_pass_min=ms,
                                ms_per_pass_median={k: 1e3 * statistics.median(v) for k, v in times.items()},
                                compile_s=compile_seconds() - c0)
    print(f"\n{mode}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items()))
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    assert ms["compiled"] < ms["kv_cache"] and ms["fused"] < ms["kv_cache"], ms
