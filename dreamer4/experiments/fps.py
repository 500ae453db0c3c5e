"""Normalized interactive FPS: the measurement of the FPS regression gate (`dreamer4.experiments.regress`,
`dreamer4 regress fps`; its baseline is `benchmarks/test_bench_regress.py`'s output).

The profile's final model (`load_config(profile)`, untrained weights: speed does not depend on them)
generates at batch 1, K = `FPS_STEPS`, KV cache, each frame decoded to pixels (an `InteractiveSampler` +
`StreamDecoder`, frame after frame after a full-window warm-up, as `metrics.speed.interactive_fps`). Raw
FPS moves with the machine and its load, so it is judged as a ratio to a fixed reference workload timed
in the same process, interleaved with it: ref, fps, ref, fps, …, ref. Both sides take the *fastest* of
their timings (one frame, one reference unit): on a shared CPU every slower timing is the same work
plus time the process did not have, and the fastest is the least disturbed — medians moved the ratio by
20 % between two runs at load 4–5 (the reference and the model lose their time slices differently),
minima keep it steady. Per FPS repeat r the normalized FPS is `fps[r] × mean(ref_s[r], ref_s[r + 1])`
(the reference timings just before and after it), a dimensionless "frames per reference unit"; the
gated number is its median over repeats. The reference
is plain torch (`ReferenceWorkload`: a small fp32 transformer, functional ops, fixed seeded weights),
never project code, so a project slow-down cannot slow the reference too and cancel out.

The ratio is not the same on every CPU kind (AVX2 and AVX-512/AMX kernels speed the reference and the
model up by different factors), so a baseline belongs to one `machine_class()` — architecture, the ISA
ATen dispatches to (plus AMX, which oneDNN uses), and the CPU vendor (MKL takes other paths on AMD).
`machine_class` also keys the quality gate's stored values (`dreamer4.experiments.quality`).
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import statistics
import time
from dataclasses import dataclass
from typing import Iterable

from dreamer4.config import Config
from dreamer4.config_load import load_config
from dreamer4.records import canonical, to_dict

FPS_STEPS = 4  # K of the gated FPS (the final design's K)
MODEL_SECTIONS = ("dynamics", "tokenizer", "objective", "sampling")  # what the FPS model is built from


@dataclass(frozen=True)
class FPSProtocol:
    """Sizes of the FPS gate per profile (each FPS repeat also generates C warm-up frames first)."""

    frames: int  # timed frames per FPS repeat
    repeats: int  # FPS repeats, each bracketed by reference timings
    ref_runs: int  # timed reference units per bracket (their median)


FPS_PROTOCOLS = {
    "smoke": FPSProtocol(frames=2, repeats=2, ref_runs=2),
    "small": FPSProtocol(frames=16, repeats=9, ref_runs=5),  # 9: per-repeat ratios spread ±20 % at load 3–5
    "gpu": FPSProtocol(frames=64, repeats=5, ref_runs=5),
}

# One reference unit: `passes` forwards of a `blocks`-deep pre-norm transformer over 1 × `tokens`, fp32.
# The shape class of the interactive model's per-frame work (small matmuls, attention, norms at batch 1).
# Change any field and every FPS baseline goes stale (it is compared as a whole). Version 2: fastest
# timings instead of medians (module docstring).
REFERENCE = {"version": 2, "width": 128, "heads": 4, "mlp": 512, "tokens": 64, "blocks": 4, "passes": 8,
             "dtype": "float32"}


def _cpuinfo() -> tuple[set[str], str]:
    """(flags, vendor id) of the first CPU in /proc/cpuinfo; empty where there is none (not Linux)."""
    flags, vendor = set(), ""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return flags, vendor
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "flags" and not flags:
            flags = set(value.split())
        elif key == "vendor_id" and not vendor:
            vendor = value.strip()
    return flags, vendor


def machine_class() -> str:
    """The CPU kind a baseline or an exact hash belongs to, e.g. `x86_64-avx2-amd`, `x86_64-avx512-amx-intel`.

    Parts: the architecture; the ISA level ATen dispatches its kernels to (`torch.backends.cpu`, which
    also honours `ATEN_CPU_CAPABILITY`), with `-amx` where the CPU has AMX tiles (oneDNN's bf16/fp32
    matmuls differ there); the vendor, because MKL runs other code paths on AMD than on Intel CPUs."""
    import torch

    flags, vendor = _cpuinfo()
    isa = torch.backends.cpu.get_cpu_capability().lower()
    if "amx_tile" in flags:
        isa += "-amx"
    vendor = {"GenuineIntel": "intel", "AuthenticAMD": "amd"}.get(vendor, vendor.lower() or "unknown")
    name = f"{platform.machine().lower() or 'unknown'}-{isa}-{vendor}"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


class ReferenceWorkload:
    """The fixed reference unit of `REFERENCE` in plain torch, with weights drawn from a fixed seed."""

    def __init__(self, device="cpu"):
        import torch

        r = REFERENCE
        self.device = torch.device(device)
        D, M = r["width"], r["mlp"]
        g = torch.Generator().manual_seed(0)

        def w(rows: int, cols: int):
            return (torch.randn(rows, cols, generator=g) / math.sqrt(cols)).to(self.device)

        self.layers = [(w(3 * D, D), w(D, D), w(M, D), w(D, M)) for _ in range(r["blocks"])]
        self.x = torch.randn(1, r["tokens"], D, generator=g).to(self.device)  # (B=1, T, D)

    def run(self):
        import torch
        import torch.nn.functional as F

        r = REFERENCE
        T, D, H = r["tokens"], r["width"], r["heads"]
        with torch.inference_mode():
            for _ in range(r["passes"]):
                x = self.x
                for qkv, out, up, down in self.layers:
                    q, k, v = F.linear(F.layer_norm(x, (D,)), qkv).view(1, T, 3, H, D // H).permute(2, 0, 3, 1, 4)
                    a = F.scaled_dot_product_attention(q, k, v, is_causal=True)  # (1, H, T, D/H)
                    x = x + F.linear(a.transpose(1, 2).reshape(1, T, D), out)
                    x = x + F.linear(F.silu(F.linear(F.layer_norm(x, (D,)), up)), down)
        return x

    def seconds(self, runs: int) -> float:
        """Fastest seconds of one reference unit over `runs` timed units (module docstring)."""
        import torch

        times = []
        for _ in range(runs):
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            t0 = time.perf_counter()
            self.run()
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            times.append(time.perf_counter() - t0)
        return min(times)


def normalized_fps(fps: list[float], ref_s: list[float]) -> list[float]:
    """Per FPS repeat r: fps[r] × mean(ref_s[r], ref_s[r + 1]), frames per reference unit (the timings
    interleave ref, fps, ref, …, ref: one more reference timing than FPS repeats)."""
    if len(ref_s) != len(fps) + 1:
        raise ValueError(f"{len(fps)} FPS repeats need {len(fps) + 1} bracketing reference timings, got {len(ref_s)}")
    return [f * (ref_s[r] + ref_s[r + 1]) / 2 for r, f in enumerate(fps)]


def model_hash(cfg: Config) -> str:
    """Hash of the config sections the FPS model is built from (other sections do not stale the baseline),
    in canonical form: a field added to the config later, at its default, or one that only chooses how
    frames are computed (`config.EXECUTION_ONLY`) leaves the hash — and the baseline — as it was."""
    d = canonical(to_dict(cfg), Config)
    blob = json.dumps({s: d[s] for s in MODEL_SECTIONS}, sort_keys=True, default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _device(cfg: Config):
    import torch

    name = cfg.train.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device='cuda' but no CUDA device is available")
    return torch.device(name)


def frame_seconds(sampler, frames: int, warmup: int | None = None, seed: int = 0) -> list[float]:
    """Wall seconds of each of `frames` interactive frames (one sampler step + its decode, batch 1) after
    `warmup` untimed ones (default: the model's context, a full window); actions as
    `metrics.speed.interactive_fps` draws them (a fixed cheap cycle, so no policy is timed)."""
    import torch

    model = sampler.model
    device = next(model.parameters()).device
    warmup = model.context if warmup is None else warmup
    first = model.space.components[0]
    g = torch.Generator(device=device).manual_seed(seed)
    times, action = [], None
    with torch.inference_mode():
        sampler.reset(1, generator=g, device=device)
        for t in range(warmup + frames):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            z = sampler.step(action, g)
            sampler.decode(z)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if t >= warmup:
                times.append(time.perf_counter() - t0)
            action = t % first.size if first.kind == "categorical" else None
    return times


def measure_fps(profile: str, threads: int = 1, overrides: Iterable[str] = (),
                prot: FPSProtocol | None = None) -> dict:
    """The FPS gate's measurement (module docstring): a JSON-able dict with `fps_normalized` and what it
    was made of, and the fields a baseline must match (`BASELINE_KEYS`)."""
    import torch

    from dreamer4.dynamics import DynamicsModel
    from dreamer4.sampling import InteractiveSampler, StreamDecoder
    from dreamer4.tokenizer import Tokenizer

    if profile not in FPS_PROTOCOLS:
        raise ValueError(f"no FPS gate at profile {profile!r} (it cannot run here); "
                         f"profiles: {', '.join(FPS_PROTOCOLS)}")
    cfg = load_config(profile, overrides=overrides)
    prot = prot or FPS_PROTOCOLS[profile]
    device = _device(cfg)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = DynamicsModel.from_config(cfg).to(device).eval()
            tokenizer = Tokenizer(cfg.tokenizer).to(device).eval()
        sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tokenizer),
                                     steps=FPS_STEPS)
        ref = ReferenceWorkload(device)
        ref.seconds(1)  # warm-up (allocator, kernels)
        ref_s, fps = [ref.seconds(prot.ref_runs)], []
        for r in range(prot.repeats):
            fps.append(1.0 / min(frame_seconds(sampler, frames=prot.frames, seed=r)))
            ref_s.append(ref.seconds(prot.ref_runs))
        threads_used = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    norm = normalized_fps(fps, ref_s)
    return {"gate": "fps", "fps_normalized": statistics.median(norm), "fps": statistics.median(fps),
            "statistic": "fastest frame and reference unit per repeat",
            "reference_s": statistics.median(ref_s), "fps_normalized_repeats": norm, "fps_repeats": fps,
            "reference_s_repeats": ref_s, "fps_normalized_spread": statistics.stdev(norm) if len(norm) > 1 else 0.0,
            "profile": profile, "steps": FPS_STEPS, "decode": True, "batch_size": 1, "threads": threads_used,
            "device": device.type, "reference": dict(REFERENCE), "model_hash": model_hash(cfg),
            "machine_class": machine_class(),
            "context": model.context, "frames": prot.frames, "repeats": prot.repeats, "ref_runs": prot.ref_runs,
            "params": {"dynamics": sum(p.numel() for p in model.parameters()),
                       "tokenizer": sum(p.numel() for p in tokenizer.parameters())}}
