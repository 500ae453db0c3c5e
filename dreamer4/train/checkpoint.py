"""Atomic, resumable training checkpoints that load with `torch.load(..., weights_only=True)`.

A checkpoint is one file holding everything a run needs to continue *bit for bit*: the model,
the optimizer, the schedule position (step and wall time spent), the loss normalisers (inside
the model's or a module's state_dict), the data loader's position, and the RNG states of torch,
numpy and Python (of every rank, in a multi-process run). Resuming from it and training on
reproduces the uninterrupted run's losses exactly (same machine, same thread count, same world
size; tested in `tests/test_train_tokenizer.py`). Model and optimizer are stored unwrapped and
unsharded, so a checkpoint also resumes at another world size (docs/scaling.md).

Why only tensors and primitive containers: `weights_only=True` refuses arbitrary pickles, so a
checkpoint from an untrusted run cannot execute code. numpy's and Python's RNG states are
therefore converted to tensors / nested tuples of ints here and back on load.

Files are written with `dreamer4.io.atomic_torch_save` (temp file + fsync + rename): a run killed
mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dreamer4.io import atomic_torch_save

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: unreadable, truncated, or not a dreamer4 checkpoint;
    the message names the file and what was expected."""


class CheckpointMismatchError(CheckpointError, RuntimeError):
    """A checkpoint whose weights do not fit the model built from the config (other names or shapes:
    made at another profile or with other overrides). A RuntimeError too, as `load_state_dict`'s is."""


# --------------------------------------------------------------------------- RNG states


def rng_state() -> dict:
    """The global RNG states of torch (CPU and CUDA), numpy and Python as safe-to-load values."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, py_state, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "python": {"version": version, "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Inverse of `rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --------------------------------------------------------------------------- save / load


def save_checkpoint(
    path: str | Path,
    *,
    step: int,
    model: torch.nn.Module | dict,
    optimizer: torch.optim.Optimizer | dict | None = None,
    schedule: dict | None = None,
    loader: dict | None = None,
    extra: dict | None = None,
    rank_rng: list[dict] | None = None,
) -> Path:
    """Atomically write a checkpoint. `schedule`, `loader` and `extra` must be tensors/primitives.

    `model` / `optimizer` may be given as their state dicts (a sharded run gathers them first;
    `dreamer4.train.distributed`). `rank_rng`: every rank's RNG state in a multi-process run
    (the `rng` entry is this process's, i.e. rank 0's)."""
    obj: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "step": int(step),
        "model": model if isinstance(model, dict) else model.state_dict(),
        "optimizer": (optimizer if isinstance(optimizer, dict) or optimizer is None else optimizer.state_dict()),
        "schedule": schedule or {},
        "loader": loader or {},
        "rng": rng_state(),
        "extra": extra or {},
    }
    if rank_rng is not None:
        obj["rank_rng"] = rank_rng
    return atomic_torch_save(path, obj)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", mmap: bool = False) -> dict:
    """Load a checkpoint written by `save_checkpoint` (safe: `weights_only=True`). `mmap`: map the
    tensors from the file instead of reading them (N ranks on a node then share the page cache)."""
    try:
        obj = torch.load(Path(path), map_location=map_location, weights_only=True, mmap=mmap)
    except FileNotFoundError:
        raise
    except OSError as e:
        raise CheckpointError(f"checkpoint {str(path)!r} cannot be read: {e}") from None
    except (RuntimeError, EOFError, KeyError, ValueError, pickle.UnpicklingError) as e:
        # What torch.load raises depends on how the file is broken: RuntimeError (cut zip archive),
        # EOFError (empty), KeyError (not a zip, not a pickle), UnpicklingError (refused globals).
        first = (str(e).strip().splitlines() or [""])[0].split(". ")[0]  # torch's advice follows
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated, corrupt or not a torch checkpoint "
                              f"saved with tensors only ({type(e).__name__}: {first[:200]})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {str(path)!r} is not a dreamer4 checkpoint of format {FORMAT_VERSION} "
                              f"(a dict written by save_checkpoint)")
    return obj


def load_weights(module: torch.nn.Module, state: dict, where: str) -> None:
    """`module.load_state_dict(state)` (strict); weights that do not fit raise
    `CheckpointMismatchError` naming `where` (the checkpoint) and the first differing keys."""
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        ours = module.state_dict()
        missing = [k for k in ours if k not in state]
        unexpected = [k for k in state if k not in ours]
        shapes = [f"{k} {tuple(state[k].shape)} ≠ {tuple(ours[k].shape)}" for k in state
                  if k in ours and hasattr(state[k], "shape") and state[k].shape != ours[k].shape]
        parts = [f"{what} {items[:3]}{' …' if len(items) > 3 else ''} ({len(items)})"
                 for what, items in (("missing", missing), ("unexpected", unexpected), ("shapes", shapes)) if items]
        detail = "; ".join(parts) or str(e).strip().splitlines()[0]
        raise CheckpointMismatchError(
            f"{where} does not fit the {type(module).__name__} built from this config "
            f"({detail}); use the profile and overrides it was trained with") from None


def restore(
    ckpt: dict,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    rng: bool = True,
) -> int:
    """Load model/optimizer (and the global RNG states) from `ckpt`; return its step."""
    load_weights(model, ckpt["model"], f"checkpoint of step {ckpt.get('step')}")
    if optimizer is not None and ckpt.get("optimizer") is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
    if rng:
        set_rng_state(ckpt["rng"])
    return int(ckpt["step"])


def load_model_weights(path: str | Path, model: torch.nn.Module, map_location: str = "cpu") -> dict:
    """Load only the model weights of a checkpoint (e.g. a trained tokenizer for `encode`)."""
    ckpt = load_checkpoint(path, map_location)
    load_weights(model, ckpt["model"], f"checkpoint {str(path)!r}")
    return ckpt
