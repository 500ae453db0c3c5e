"""Multi-process training, applied from outside the model (DESIGN §10; docs/scaling.md).

Every `dreamer4 train ...` command runs unchanged under `torchrun --nproc_per_node=N`: the shared
loop (`dreamer4.train.loop`) asks this module to join the process group torchrun describes, wrap
the model, shard the batches and reduce the logged metrics. Model classes know nothing of it.

Modes (`train.parallel`, resolved by `resolve_mode`): `none` (one process), `ddp`
(`DistributedDataParallel`: every rank holds the whole model, gradients are all-reduced) and
`fsdp` (`torch.distributed.fsdp.fully_shard`, FSDP2: parameters, gradients and AdamW state are
sharded over ranks between steps; the whole model is one unit, gathered for each step — see
`Parallel` for why not one unit per block).
`auto` = none for one process, fsdp at the `gpu`/`paper` profiles, ddp below them. A forced `ddp`/`fsdp`
in one process is honoured only over a one-rank process group its caller created (the GPU check's
FSDP stage); otherwise one process trains unwrapped.

Notable choices:

- One forward per step through the wrapper. The trainers compute their losses with closures over
  the bare model (`tok.loss(...)`, `agent_forward(model, ...)`), not through `model.forward`. DDP
  arms its gradient all-reduce only inside `DistributedDataParallel.forward`, and FSDP gathers
  parameters only inside a wrapped module's forward, so the loop runs the whole step closure as
  the forward of `StepModule` (which holds the model) and wraps *that*: `par(step_fn, batch)`.
  Calling the closure on the bare model — or on `ddp.module` — trains N independent models with
  no error (the bug of a public Dreamer 4 port); `tests/test_distributed.py` shows it is caught.
  The bare model is used only to save and load state dicts.
- Global batches. Batch i of the stream is the *global* batch of B rows; rank r keeps rows
  [r·B/N, (r+1)·B/N) (`ShardedBatches`). The loader's position (the next i) is therefore the same
  on every rank and independent of N, and for losses that are plain means over the batch, N ranks
  × B/N rows compute the gradient of one process × B rows, up to summation order (tested). Price: each rank
  assembles the whole global batch and drops the other rows (cheap for in-memory arrays; tokenizer
  encoding on the fly in the agent phases is repeated on each rank — use a latent cache at scale).
- Per-rank noise. Rank 0 keeps the seeded RNG stream of a single process; rank r > 0 reseeds from
  (seed, r) once the model is built, so ranks draw different masks, τ, d and noise.
- Evaluation runs on every rank (redundant under DDP; required under FSDP, where parameters exist
  only as shards until a forward gathers them). Only rank 0 writes files.
"""

from __future__ import annotations

import atexit
import os
import random
import warnings
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from dreamer4.errors import ConfigError

MODES = ("none", "ddp", "fsdp")
FSDP_PROFILES = ("gpu", "paper")  # `train.parallel=auto` shards at these profiles


# --------------------------------------------------------------------------- process group


def _grouped() -> bool:
    """Has this process joined a process group (of any size)?"""
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def local_rank() -> int:
    """This process's index on its node (torchrun's LOCAL_RANK; the global rank if unset)."""
    return int(os.environ.get("LOCAL_RANK", rank()))


def is_main() -> bool:
    """Rank 0: the only process that writes checkpoints, logs and results."""
    return rank() == 0


def barrier() -> None:
    if world_size() > 1:
        dist.barrier()


def init(device_type: str) -> None:
    """Join the process group torchrun describes (WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR/PORT):
    NCCL with one GPU per local rank for CUDA, gloo for CPU. No-op for a single process or when a
    group exists already (tests create their own)."""
    if dist.is_initialized() or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return
    if device_type == "cuda":
        torch.cuda.set_device(local_rank())
    dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
    atexit.register(shutdown)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def _comm_device() -> torch.device:
    """Where small collective buffers live: NCCL reduces only CUDA tensors."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def resolve_mode(setting: str, profile: str, world: int | None = None) -> str:
    """`train.parallel` → the mode actually used (module docstring)."""
    world = world_size() if world is None else world
    if setting not in ("auto", *MODES):
        raise ConfigError(f"train.parallel={setting!r} is not one of auto, {', '.join(MODES)}")
    if world == 1:
        # One process: nothing to synchronise, whatever was asked for — except a forced mode over a
        # one-rank process group that its caller set up on purpose (`dreamer4 gpu-check` runs the
        # FSDP path on one GPU that way: `dreamer4.experiments.gpu_check`).
        return setting if setting in ("ddp", "fsdp") and _grouped() else "none"
    if setting == "none":
        raise ConfigError(f"train.parallel=none with {world} processes would train {world} independent "
                          f"models; use ddp, fsdp or auto")
    if setting == "auto":
        return "fsdp" if profile in FSDP_PROFILES else "ddp"
    return setting


# --------------------------------------------------------------------------- RNG streams


def _rank_seed(*key: int) -> int:
    return int(np.random.SeedSequence([abs(int(k)) for k in key]).generate_state(1)[0])


def seed_rank_stream(seed: int, step: int = 0) -> None:
    """Give rank r > 0 its own torch/numpy/Python streams from (seed, r, step); rank 0 keeps its own."""
    if rank() == 0:
        return
    s = _rank_seed(seed, rank(), step)
    torch.manual_seed(s)
    np.random.seed(s)
    random.seed(s)


def gather_rng_states(state: dict) -> list[dict] | None:
    """Every rank's RNG state (list on every rank); None for a single process."""
    if world_size() == 1:
        return None
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, state)
    return out


def restore_rng(ckpt: dict, seed: int, set_state: Callable[[dict], None]) -> None:
    """Restore this rank's RNG streams from a checkpoint.

    Same world size as the run that saved it: each rank its own stream (exact resume). Otherwise
    rank 0 continues the saved rank-0 stream and rank r > 0 starts a fresh stream from
    (seed, r, step): statistically, not bitwise, the run that never stopped."""
    states = ckpt.get("rank_rng")
    saved = len(states) if states is not None else 1
    if saved == world_size():
        set_state(states[rank()] if states is not None else ckpt["rng"])
        return
    set_state(ckpt["rng"])
    if rank() > 0:
        seed_rank_stream(seed, int(ckpt["step"]))
    if is_main():
        warnings.warn(f"resuming a {saved}-process checkpoint on {world_size()} processes: model, optimizer, "
                      f"schedule and data position carry over; the noise streams of ranks > 0 restart "
                      f"(docs/scaling.md)", stacklevel=2)


# --------------------------------------------------------------------------- collectives


def all_reduce_mean(t: torch.Tensor) -> torch.Tensor:
    """Mean of `t` over ranks (a new tensor; `t` itself for a single process)."""
    if world_size() == 1:
        return t
    t = t.detach().clone()
    dist.all_reduce(t)
    return t / world_size()


def reduce_metrics(values: dict[str, float], sum_keys: tuple[str, ...] = ()) -> dict[str, float]:
    """Logged scalars averaged over ranks (`sum_keys` summed, e.g. token counts), one collective.
    Every rank must pass the same keys."""
    if world_size() == 1:
        return values
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=_comm_device())
    dist.all_reduce(t)
    reduced = dict(zip(keys, t.tolist()))
    return {k: reduced[k] if k in sum_keys else reduced[k] / world_size() for k in values}


def all_true(flag: bool) -> bool:
    """True iff `flag` holds on every rank (so all ranks take the same branch)."""
    if world_size() == 1:
        return flag
    t = torch.tensor([0.0 if flag else 1.0], device=_comm_device())
    dist.all_reduce(t)
    return bool(t.item() == 0.0)


def broadcast_float(x: float) -> float:
    """Rank 0's value of `x` on every rank (one clock for the time budget and the schedule)."""
    if world_size() == 1:
        return x
    t = torch.tensor([x], dtype=torch.float64, device=_comm_device())
    dist.broadcast(t, src=0)
    return float(t.item())


# --------------------------------------------------------------------------- data


def _map(value: Any, fn: Callable[[torch.Tensor], Any]) -> Any:
    if torch.is_tensor(value):
        return fn(value)
    if isinstance(value, dict):
        return {k: _map(v, fn) for k, v in value.items()}
    return value


def _leading_dims(value: Any, prefix: str = "") -> dict[str, int]:
    if torch.is_tensor(value):
        return {prefix or "batch": value.shape[0]} if value.ndim else {}
    if isinstance(value, dict):
        return {k2: n for k, v in value.items() for k2, n in _leading_dims(v, f"{prefix}{k}.").items()}
    return {}


def shard_batch(batch: Any, rank_: int, world: int) -> Any:
    """Rows [r·B/N, (r+1)·B/N) of every tensor of a (nested) batch dict; 0-d tensors and other
    values are kept whole."""
    dims = _leading_dims(batch)
    sizes = set(dims.values())
    if len(sizes) != 1:
        raise ValueError(f"cannot shard a batch whose tensors disagree on the batch size: {dims}")
    B = sizes.pop()
    if B % world:
        raise ValueError(f"the global batch size {B} is not divisible by the world size {world}")
    n = B // world
    return _map(batch, lambda t: t[rank_ * n:(rank_ + 1) * n] if t.ndim else t)


class ShardedBatches:
    """This rank's share of a resumable stream of global batches (module docstring). The state
    is the underlying stream's: the same on every rank, and valid for any world size."""

    def __init__(self, batches, rank_: int | None = None, world: int | None = None):
        self.batches = batches
        self.rank, self.world = rank() if rank_ is None else rank_, world_size() if world is None else world

    def __iter__(self) -> Iterator:
        return self

    def __next__(self) -> Any:
        return shard_batch(next(self.batches), self.rank, self.world)

    def state_dict(self) -> dict:
        return self.batches.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.batches.load_state_dict(state)


def shard_batches(batches):
    """`batches` itself for a single process, else this rank's `ShardedBatches`."""
    return batches if world_size() == 1 else ShardedBatches(batches)


# --------------------------------------------------------------------------- wrapping


class StepModule(nn.Module):
    """Holds the model; its forward runs a step (or eval) closure over it, so that DDP/FSDP
    bracket the whole step however the closure reaches the model (module docstring)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, fn: Callable[..., Any], *args: Any) -> Any:
        return fn(*args)


class Parallel:
    """The model as trained: `par(fn, *args)` runs `fn(*args)` as the wrapped forward;
    `model_state` / `optimizer_state` / `load` move the bare model's state in and out.

    Build it before the optimizer: FSDP replaces the model's parameters by sharded ones."""

    def __init__(self, model: nn.Module, mode: str, device: torch.device):
        assert mode in MODES, mode
        self.model, self.mode, self.root = model, mode, None
        if mode != "none" and not _grouped():
            raise RuntimeError(f"train.parallel={mode} needs a process group (torchrun, or a one-rank "
                               f"group of the caller's)")
        if mode == "ddp":
            # find_unused_parameters: some trainers leave parameters without a gradient on every
            # step (e.g. the dynamics head under BC from scratch); the extra graph walk is cheap at
            # the sizes DDP is chosen for. Buffers are constants here: no per-step broadcast.
            self.root = nn.parallel.DistributedDataParallel(
                StepModule(model), device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=True, forward_sync_buffers=False)
        elif mode == "fsdp":
            from torch.distributed.device_mesh import init_device_mesh
            from torch.distributed.fsdp import fully_shard

            mesh = init_device_mesh(device.type, (world_size(),))
            root = StepModule(model)
            # One FSDP unit for the whole model: its parameters are gathered once when a step (or
            # an evaluation) starts and resharded after the backward; gradients are reduce-scattered
            # then, and AdamW's state lives only as shards. Why not one unit per transformer block
            # (torchtitan's layout, which also frees each block's gathered weights early): our
            # objectives call the model a data-dependent number of times per step (shortcut
            # forcing's bootstrap passes run only when a rank's rows have d > d_min), and per-block
            # units then issue different all-gathers on different ranks — per-forward regathers and
            # FSDP's backward prefetch, which follows each rank's own recorded forward order — and
            # deadlock (seen on CPU/gloo). A single unit has one gather per step on every rank.
            fully_shard(root, mesh=mesh)
            self.root = root

    def __call__(self, fn: Callable[..., Any], *args: Any) -> Any:
        """`fn(*args)` as the wrapped module's forward: gradients of what it computes synchronise."""
        return fn(*args) if self.root is None else self.root(fn, *args)

    def evaluate(self, fn: Callable[[], Any]) -> Any:
        """Run an evaluation closure (no grad) where the parameters are whole."""
        if self.mode != "fsdp":
            return fn()
        from torch.distributed.fsdp import FSDPModule

        out = self.root(fn)
        for m in self.root.modules():  # the root unit stays gathered after a forward without backward
            if isinstance(m, FSDPModule):
                m.reshard()
        return out

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), max_norm)
        if hasattr(norm, "full_tensor"):  # FSDP: a replicated DTensor
            norm = norm.full_tensor()
        return norm

    # ----------------------------------------------------------------------- state

    def _full_options(self):
        from torch.distributed.checkpoint.state_dict import StateDictOptions

        return StateDictOptions(full_state_dict=True, cpu_offload=True)

    def model_state(self) -> dict:
        """The bare model's full state_dict (what checkpoints hold). Under FSDP a collective whose
        result only rank 0 receives."""
        if self.mode != "fsdp":
            return self.model.state_dict()
        from torch.distributed.checkpoint.state_dict import get_model_state_dict

        sd = get_model_state_dict(self.root, options=self._full_options())
        return {k.removeprefix("model."): v for k, v in sd.items()}

    def optimizer_state(self, optimizer: torch.optim.Optimizer) -> dict:
        """The optimizer's state in the layout of a single process's `optimizer.state_dict()`
        (parameters numbered in group order), so checkpoints load at any world size and mode.
        Under FSDP a collective whose result only rank 0 receives."""
        if self.mode != "fsdp":
            return optimizer.state_dict()
        from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

        osd = get_optimizer_state_dict(self.root, optimizer, options=self._full_options())
        if not osd:
            return {}
        order = [f for g in osd["param_groups"] for f in g["params"]]
        index = {f: i for i, f in enumerate(order)}
        return {"state": {index[f]: s for f, s in osd["state"].items()},
                "param_groups": [dict(g, params=[index[f] for f in g["params"]]) for g in osd["param_groups"]]}

    def load(self, model_state: dict, optimizer: torch.optim.Optimizer | None = None,
             optimizer_state: dict | None = None) -> None:
        """Load full (unsharded) states from a checkpoint; every rank passes the same dicts."""
        if self.mode != "fsdp":
            self.model.load_state_dict(model_state)
            if optimizer is not None and optimizer_state:
                optimizer.load_state_dict(optimizer_state)
            return
        from torch.distributed.checkpoint.state_dict import (StateDictOptions, set_model_state_dict,
                                                             set_optimizer_state_dict)

        set_model_state_dict(self.root, {f"model.{k}": v for k, v in model_state.items()},
                             options=StateDictOptions(full_state_dict=True))
        if optimizer is not None and optimizer_state:
            names = {id(p): n for n, p in self.root.named_parameters()}
            order = [names[id(p)] for g in optimizer.param_groups for p in g["params"]]
            osd = {"state": {order[int(i)]: s for i, s in optimizer_state["state"].items()},
                   "param_groups": [dict(g, params=[order[int(i)] for i in g["params"]])
                                    for g in optimizer_state["param_groups"]]}
            # strict=False: a parameter that never had a gradient (e.g. the MAE mask token with
            # masking off) has no AdamW state, in a single process's state_dict just as here.
            set_optimizer_state_dict(self.root, optimizer, osd,
                                     options=StateDictOptions(full_state_dict=True, strict=False))


def wrap(model: nn.Module, setting: str, profile: str, device: torch.device) -> Parallel:
    """Wrap `model` for the mode `train.parallel=setting` resolves to at this world size."""
    return Parallel(model, resolve_mode(setting, profile), device)
