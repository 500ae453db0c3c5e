"""Provenance of results: the standard header of every result JSON (`run_record`) — resolved
config, its hash, the code version a run started from, library versions and the machine."""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

from dreamer4.config import (
    REPO_ROOT,
    AgentConfig,
    Config,
    DiamondConfig,
    DynamicsConfig,
    ImagineConfig,
    LoaderConfig,
    ObjectiveConfig,
    SamplingConfig,
    TrainConfig,
)


# --------------------------------------------------------------------------- identity


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


# Fields that choose how or where a run executes, not what it computes, left out of the hash so
# that results stay current across them: the DDP test proves N ranks × B/N equal 1 rank × B, and
# where data and runs live is not what they are (a dataset's identity is its manifest checksum,
# which the stages that read it key their outputs by).
EXECUTION_ONLY = {TrainConfig: ("parallel",), Config: ("data_dir", "runs_dir"),
                  SamplingConfig: ("fast", "compile")}  # how frames are computed, not which (equal up to rounding)
# Fields added after results were stored, hashed only when set away from their default (which
# reproduces the earlier behaviour exactly), so adding them left those results current.
ADDED_LATER = {ObjectiveConfig: {"bootstrap_frac": None}, DynamicsConfig: {"spatial_layout": "packed", "context_skip": False},
               LoaderConfig: {"end_frac": 0.0},
               SamplingConfig: {"mean": False},
               AgentConfig: {"continuation": False, "extra_source": "none", "extra_episodes": 64, "extra_items": 2,
                             "extra_length": 1000,
                             "continuation_scale": 1.0, "continuation_weight": "window", "extra_end_frac": 0.0,
                             "health_reward": 0.0},
               ImagineConfig: {"value_warmup": 0, "value_warmup_rollouts": 4},
               DiamondConfig: {"world_model": "runs", "calibration_windows": 64}}
# Agent-side fields that no world-model result reads (tokenizer and dynamics runs, cascade, actgen and
# golden rows, evaluations), hashed there at a fixed value — the one every such result was stored with
# — so that changing their default leaves those results current. Agent-side hashes
# (`config_hash(cfg, agent=True)`: Phase 2 / Phase 3 runs and diamond rows) hash the real value.
# reward_items: default "relevant" until 2026-12-18, "all" until 2026-12-24 (sitting 12), now "uniform"
# (issue 20); continuation_weight: "window" until 2026-12-24, now "step"; extra_end_frac: 0 until sitting 12,
# now 0.5; imagine.value_warmup: 0 until sitting 12, now 500; diamond.calibration_windows: 64 until sitting 16,
# now 256 (an evaluation setting of the diamond rows, which no world model reads).
WORLD_MODEL_BLIND = {AgentConfig: {"reward_items": "relevant", "continuation_weight": "window", "extra_end_frac": 0.0},
                     ImagineConfig: {"value_warmup": 0}, DiamondConfig: {"calibration_windows": 64}}


def _sections(d: dict, cls: type, target: type) -> list[dict]:
    """The sub-dicts of config dict `d` (of a `cls`) that hold a `target` section."""
    if cls is target:
        return [d]
    default = cls()
    return [d[f.name] for f in dataclasses.fields(cls)
            if isinstance(getattr(default, f.name), target) and isinstance(d.get(f.name), dict)]


def canonical(d: dict, cls: type | None = None) -> dict:
    """A config dict (of a `cls`, default `Config`) as it is hashed and compared: `EXECUTION_ONLY`
    fields dropped, `ADDED_LATER` fields dropped where at their default. Works on the `config` a
    result file stored before a field existed, so old and new results compare equal."""
    cls = cls or Config
    d = copy.deepcopy(d)
    for target, keys in EXECUTION_ONLY.items():
        for sub in _sections(d, cls, target):
            for k in keys:
                sub.pop(k, None)
    for target, defaults in ADDED_LATER.items():
        for sub in _sections(d, cls, target):
            for k, value in defaults.items():
                if k in sub and sub[k] == value:
                    sub.pop(k)
    return d


def config_hash(cfg: Any, *, agent: bool = False) -> str:
    """Short stable hash of the resolved config (canonical JSON), without `EXECUTION_ONLY` fields.
    `agent=False` (every world-model result): `WORLD_MODEL_BLIND` fields at their fixed value."""
    d = to_dict(cfg)
    if not agent:  # pinned before `canonical`, which then drops a pinned ADDED_LATER field as stored results did
        for target, pinned in WORLD_MODEL_BLIND.items():
            for sub in _sections(d, type(cfg), target):
                sub.update({k: v for k, v in pinned.items() if k in sub})
    d = canonical(d, type(cfg))
    blob = json.dumps(d, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


# --------------------------------------------------------------------------- provenance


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
    run records the code it started from, not whatever HEAD is when its results are written.
    Dirty means a tracked file outside `results/` differs from the commit: results/ holds outputs only
    (no computation reads them), so a run that follows another in one checkout — `make golden-seeds`
    after `make golden-model` rewrote seed 0's tracked results — still names clean code."""
    status = _git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results")
    return _git("rev-parse", "HEAD"), (bool(status) if status is not None else None)


@functools.lru_cache(maxsize=None)
def source_fingerprint() -> str:
    """sha256 (16 hex) of the package's own source (every `dreamer4/**/*.py`, path and bytes) and the
    torch version: the identity of "the same code" for caches of derived quantities (FLOP counts),
    exact where a git commit is not (a dirty tree) and cheap (read once per process)."""
    import torch

    root = Path(__file__).resolve().parent
    h = hashlib.sha256(torch.__version__.encode())
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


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
