"""I3D feature-extraction speed (clips/s, 16×224×224) and the bf16-vs-fp32 FVD check (DESIGN.md §8).

FVD dominates the evaluation cost of the cascade (13 rows × N clips), so this measures the
extractor as the FVD code runs it (`I3DFeatures`: preprocess 64×64 uint8 → 224, network, logits):
fp32 and bf16, eager at batch 1/4/8, and `torch.compile` (inductor, frozen weights) at batch 4,
interleaved in one test; it asserts the FVD protocol's choice (compiled fp32 beats eager fp32).
Compilation happens in the untimed warm-up round; rounds are few because a batch-8 fp32 round
takes ~20 s on 2 cores.

`test_bf16_fvd_close_to_fp32` embeds Crafter clips (random-action episodes, 64×64) with both
precisions and compares FVD between a reference set and a degraded "generated" set; it records
the result to results/metrics/i3d_bf16_fvd.json.

Run: `make bench`, or `.venv/bin/python -m pytest benchmarks/test_bench_i3d.py --benchmark-only
--benchmark-json /tmp/i3d_bench.json` (≈ 15–25 minutes on 2 busy cores; compiled cases compile
in their warm-up).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import torch

from dreamer4.io import atomic_write_json
from dreamer4.metrics.fvd import FVDStats, I3DFeatures, Precision, fvd_from_stats
from dreamer4.records import cpu_model

FVD_N = 32  # clips per set for the bf16 check (FVD at this N is biased, but both precisions share the bias)
BF16_FVD_RTOL = 0.02


def _clips(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 16, 64, 64, 3), dtype=np.uint8)


_EXTRACTORS: dict[tuple, I3DFeatures] = {}


def _extractor(precision: Precision, batch: int, compile: bool) -> I3DFeatures:
    key = (precision, batch, compile)
    if key not in _EXTRACTORS:
        _EXTRACTORS[key] = I3DFeatures(batch_size=batch, precision=precision, compile=compile)
    return _EXTRACTORS[key]


def test_speed_table_same_process(benchmark):
    """fp32 vs bf16 (eager, batch 1/4/8; compiled, batch 4), rounds interleaved so that load drift on
    a shared machine hits both precisions alike; records results/metrics/i3d_speed.json."""
    rounds, rows = 3, []

    def run():
        for batch, compiled in ((1, False), (4, False), (8, False), (4, True)):
            exts = {p: _extractor(p, batch, compiled) for p in Precision}
            clips = _clips(batch, 0)
            warm = {}
            for p, e in exts.items():
                t0 = time.perf_counter()
                e(clips)
                warm[p] = time.perf_counter() - t0
            times = {p: [] for p in Precision}
            for _ in range(rounds):
                for p, e in exts.items():
                    t0 = time.perf_counter()
                    e(clips)
                    times[p].append(time.perf_counter() - t0)
            for p in Precision:
                med = float(np.median(times[p]))
                rows.append({"precision": p.value, "batch": batch, "compiled": compiled, "clips_per_s": batch / med,
                             "median_batch_s": med, "warmup_s": warm[p], "load_avg_1min": os.getloadavg()[0]})

    benchmark.pedantic(run, rounds=1, iterations=1)
    out = {"rows": rows, "rounds": rounds, "clip": "16x64x64x3 uint8 -> preprocess -> 16x224x224x3",
           "threads": torch.get_num_threads(), "torch": torch.__version__, "cpu": cpu_model(),
           "date": time.strftime("%Y-%m-%d")}
    atomic_write_json(os.path.join(os.path.dirname(__file__), "..", "results", "metrics", "i3d_speed.json"), out)
    speed = {(r["precision"], r["batch"], r["compiled"]): r["clips_per_s"] for r in rows}
    # Goal: the FVD protocol's choice (`measure.PROTOCOLS`: fp32, `i3d_compile=True` at small and up) is the
    # faster one — compiled fp32 at batch 4 beats eager fp32 at batch 4 in this run (measured 1.47×).
    assert speed[("fp32", 4, True)] > speed[("fp32", 4, False)], rows


def _crafter_clips(n: int, seed: int) -> np.ndarray:
    """n clips of 16 consecutive 64×64 frames from random-action Crafter episodes."""
    import crafter

    rng = np.random.default_rng(seed)
    env = crafter.Env(size=64, seed=seed)
    frames = [env.reset()]
    while len(frames) < 16 * n:
        obs, _, done, _ = env.step(int(rng.integers(env.action_space.n)))
        frames.append(env.reset() if done else obs)
    return np.stack(frames).reshape(n, 16, 64, 64, 3)


def test_bf16_fvd_close_to_fp32(benchmark):
    ref = _crafter_clips(FVD_N, seed=1)
    gen = _crafter_clips(FVD_N, seed=2)
    # "generated": other episodes, with noise and a one-pixel smear like a blurry world model
    noise = np.random.default_rng(3).normal(0, 12, gen.shape)
    gen = np.clip(0.5 * gen + 0.5 * np.roll(gen, 1, axis=3) + noise, 0, 255).astype(np.uint8)

    def run():
        out = {}
        for p in Precision:
            ext = _extractor(p, 4, False)
            fr, fg = ext(ref), ext(gen)
            r = fvd_from_stats(FVDStats.from_features(fg, ext.extractor_id), FVDStats.from_features(fr, ext.extractor_id))
            out[p.value] = {"fvd": r.fvd, "n_gen": r.n_gen, "n_ref": r.n_ref, "extractor_id": r.extractor_id,
                            "features_ref": fr, "features_gen": fg}
        return out

    out = benchmark.pedantic(run, rounds=1, iterations=1)
    f32, b16 = out["fp32"], out["bf16"]
    feat_err = [np.abs(b16[k] - f32[k]).max(axis=1) / np.abs(f32[k]).max(axis=1) for k in ("features_ref", "features_gen")]
    # FVD of the same set against itself across precisions: how far bf16 features sit from fp32 ones
    s32 = FVDStats.from_features(f32["features_ref"], "x")
    s16 = FVDStats.from_features(b16["features_ref"], "x")
    cross = fvd_from_stats(s16, s32).fvd
    rel = abs(b16["fvd"] - f32["fvd"]) / f32["fvd"]
    result = {
        "n_per_set": FVD_N, "fvd_fp32": f32["fvd"], "fvd_bf16": b16["fvd"], "fvd_rel_err": rel,
        "fvd_ref_bf16_vs_ref_fp32": cross,
        "feature_rel_err_max": float(max(e.max() for e in feat_err)),
        "feature_rel_err_median": float(np.median(np.concatenate(feat_err))),
        "feature_rel_err_definition": "per clip max|bf16 - fp32| / max|fp32| over 400 logits",
        "clips": "random-action crafter.Env(size=64) episodes, ref seed 1, gen seed 2 + 1-px smear + N(0, 12) noise",
        "threads": torch.get_num_threads(), "date": time.strftime("%Y-%m-%d"),
    }
    atomic_write_json(os.path.join(os.path.dirname(__file__), "..", "results", "metrics", "i3d_bf16_fvd.json"), result)
    benchmark.extra_info.update({k: v for k, v in result.items() if isinstance(v, (int, float))})
    assert rel < BF16_FVD_RTOL, result
