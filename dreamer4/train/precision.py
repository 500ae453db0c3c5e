"""Training precision chosen by the device: `train.precision: auto` (the default at every profile).

bf16 autocast pays only where the hardware runs bf16 matmuls natively: CUDA devices that support
bf16, and x86 CPUs with AMX (`amx_bf16`) or AVX-512 BF16 (`avx512_bf16`). Elsewhere — an AVX2-only
CPU — PyTorch emulates bf16 matmuls (measured ~1 GFLOP/s against ~130 fp32 on a 2-core AVX2 machine:
a small dynamics step took 11.1 s in bf16 and 0.89 s in fp32), so `auto` resolves to fp32 there.

Detection reads the CPU's feature flags (Linux `/proc/cpuinfo`). Where the flags cannot be read
(another OS), a short matmul probe decides: bf16 is native if a bf16 matmul is not much slower than
the same fp32 one (emulation is ~50-100× slower, native ≥ as fast, so the 3× threshold is far from
both). The resolved precision is recorded in every result's provenance (`dreamer4.records`).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import torch

PRECISIONS = ("auto", "fp32", "bf16")
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
CPUINFO = Path("/proc/cpuinfo")


def cpu_flags(path: Path = CPUINFO) -> frozenset[str] | None:
    """The CPU's feature flags, or None where they cannot be read (not Linux)."""
    try:
        for line in path.read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        return None
    return None


def _probe_bf16_native(n: int = 256, repeats: int = 3) -> bool:
    """Is a bf16 matmul at most 3× the time of the fp32 one on this CPU? (~50 ms when emulated)"""
    a32 = torch.randn(n, n)
    a16 = a32.bfloat16()

    def best(a):
        a @ a  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            a @ a
            times.append(time.perf_counter() - t0)
        return min(times)

    return best(a16) <= 3.0 * best(a32)


@functools.lru_cache(maxsize=None)
def cpu_bf16_native() -> tuple[bool, str]:
    """(native, how it was decided) for this machine's CPU; computed once per process."""
    flags = cpu_flags()
    if flags is not None:
        found = sorted(flags & set(BF16_CPU_FLAGS))
        return bool(found), f"cpu flags: {', '.join(found) if found else 'no ' + '/'.join(BF16_CPU_FLAGS)}"
    return _probe_bf16_native(), "matmul probe (cpu flags unreadable)"


def bf16_native(device: torch.device | str) -> bool:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return cpu_bf16_native()[0]
    return False


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> str:
    """`auto` → bf16 where `device` runs it natively, else fp32; fp32/bf16 are kept as forced."""
    if precision not in PRECISIONS:
        raise ValueError(f"train.precision={precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision
    return "bf16" if bf16_native(device) else "fp32"


def default_device() -> torch.device:
    """The device `train.device: auto` picks (without joining a process group)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def precision_record(precision: str, device: torch.device | str | None = None) -> dict:
    """What a result's provenance says about precision: asked, resolved, and why."""
    device = torch.device(device) if device is not None else default_device()
    how = "cuda bf16 support" if device.type == "cuda" else cpu_bf16_native()[1]
    return {"asked": precision, "resolved": resolve_precision(precision, device), "device": device.type,
            "bf16_native": bf16_native(device), "detected_by": how}
