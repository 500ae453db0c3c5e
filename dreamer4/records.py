"""Provenance of results: the standard header of every result JSON (`run_record`) — resolved
config, its hash, the code version a run started from, library versions and the machine."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

from dreamer4.config import REPO_ROOT, Config, config_hash, to_dict


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _version(module: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(module)
    except metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=None)
def code_version() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout, read once per process: the CLI reads it at start, so a long
    run records the code it started from, not whatever HEAD is when its results are written."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return _git("rev-parse", "HEAD"), (bool(status) if status is not None else None)


def provenance(extra: dict | None = None) -> dict:
    """Where a result came from: code version, libraries, machine."""
    import torch

    commit, dirty = code_version()
    record = {
        "git_commit": commit,
        "git_dirty": dirty,
        "python": sys.version.split()[0],
        "versions": {
            name: _version(name)
            for name in ("torch", "numpy", "scipy", "crafter", "lpips", "dreamer4")
        },
        "machine": {
            "platform": platform.platform(),
            "cpu": cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        },
    }
    if extra:
        record.update(extra)
    return record


def run_record(cfg: Config, *, agent: bool = False, **extra: Any) -> dict:
    """Standard header of every result JSON: resolved config, its hash (`agent`: an agent-side result,
    `config.config_hash`), provenance."""
    from dreamer4.train.precision import precision_record

    device = None if cfg.train.device == "auto" else cfg.train.device
    prov = provenance({"precision": precision_record(cfg.train.precision, device), **(extra or {})})
    return {"config": to_dict(cfg), "config_hash": config_hash(cfg, agent=agent), "provenance": prov}
