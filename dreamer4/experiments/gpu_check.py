"""The GPU check (`make gpu-check`, `dreamer4 gpu-check`): every stage for a few steps on one CUDA
device at reduced `gpu`-profile sizes, one timed line per stage, a non-zero exit on any error.

Stages (`STAGES`; a stage whose input stage failed is skipped, the others still run):

    tokenizer  `fit_tokenizer` (MSE + LPIPS, MAE masking), torch.compile'd loss
    dynamics   `fit_dynamics` (shortcut forcing, x-prediction), compiled transformer, long batches > C
    agent      `fit_agent`, Phase 2 (BC + reward + dynamics) from the dynamics stage's checkpoint
    imagine    `fit_imagine`, Phase 3 (imagined rollouts, PMPO) from the agent stage's checkpoint
    fsdp       `fit_dynamics` with `train.parallel=fsdp` over a one-rank process group (NCCL on CUDA):
               the FSDP2 wrap, sharded AdamW, the gathered state dicts of its checkpoint, eval under FSDP
    streaming  `interactive_fps` at batch 1 with decode, on the compiled fast path

The training stages run under bf16 autocast (`train.precision=bf16`: forced, not `auto`, so a GPU
without bf16 fails instead of quietly running fp32) with `train.compile=true`; streaming runs in fp32
(the fast path's precision) with `sampling.compile=true`, and a streaming compile that falls back to
eager (the sampler only warns) fails the check. Each stage runs the project's own `fit_*` function on
its device, through `train_loop` (eval and checkpoint included), in a temporary folder.

Inputs are synthetic (`frames`, `latent_batch`: random frames, latents, actions, tasks, rewards), not a
dataset: the `train_*` commands need a collected dataset and a latent cache (hours at the gpu profile),
while the `fit_*` functions they call take any resumable batch stream. Neither speed nor the absence of
errors depends on the values.

`--device cpu` is for testing the check itself (`tests/test_gpu_check.py`): the same stages at the
`smoke` profile, fp32, no compile, gloo for the one-rank group. Exit status: 0 every stage passed, 1 a
stage failed (its line names it, with a one-line error; `--verbose` adds the traceback), 2 no CUDA device.
Written without a GPU at hand: not yet run on one (docs/scaling.md "The GPU check").
"""

from __future__ import annotations

import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Callable

import torch

from dreamer4.config import Config
from dreamer4.config_load import load_config

# The run length of every training stage: a handful of steps, one eval and one checkpoint at the end.
RUN = ["train.steps=4", "train.eval_every=4", "train.ckpt_every=4", "train.log_every=4", "optim.warmup_steps=1"]
# The gpu profile made small enough for a few minutes including compiles: fewer layers, half the width,
# tiny batches, a 16-frame context. Kept from the profile: patch 8, 64 latents × 16 channels, 64 spatial
# tokens, 8 registers, 8 heads with GQA (dynamics kv_heads 2), time attention every 4th layer
# (time-factorized), K = 4 sampling steps, the heads' 255 bins and 8 MTP distances.
GPU_SIZES = [
    "tokenizer.encoder.width=256", "tokenizer.encoder.depth=2",
    "tokenizer.decoder.width=256", "tokenizer.decoder.depth=2",
    "tokenizer.batch_size=4", "tokenizer.seq_len=4",
    "dynamics.transformer.width=256", "dynamics.transformer.depth=4", "dynamics.transformer.context=16",
    "loader.batch_size=4", "loader.seq_len=8", "loader.long_seq_len=20", "loader.long_every=2",
    "sampling.eval_rollouts=2", "sampling.eval_context=4", "sampling.eval_frames=4",
    "agent.head_hidden=256", "imagine.context=4", "imagine.horizon=8", "imagine.batch_size=4",
]
GPU_MODE = ["train.device=cuda", "train.precision=bf16", "train.compile=true", "sampling.compile=true"]
CPU_MODE = ["train.device=cpu", "train.precision=fp32", "train.compile=false", "sampling.compile=false",
            "tokenizer.lpips_backbone=random"]
STREAM_FRAMES = {"cuda": 32, "cpu": 4}  # timed frames after a full-window warm-up


def check_config(device: str, overrides: list[str] = ()) -> Config:
    """The check's config: reduced gpu profile on CUDA, smoke on CPU; `overrides` apply last."""
    if device == "cuda":
        return load_config("gpu", overrides=[*GPU_SIZES, *RUN, *GPU_MODE, *overrides])
    return load_config("smoke", overrides=[*RUN, *CPU_MODE, *overrides])


def no_cuda_message() -> str:
    built = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "built without CUDA"
    return (f"gpu-check: no CUDA device found (torch {torch.__version__}, {built}); run it on a machine "
            f"with a GPU (`--device cpu` only tests the check itself)")


# --------------------------------------------------------------------------- synthetic inputs


def random_action(space, lead: tuple[int, ...], g: torch.Generator):
    """A uniformly random action value of `space` with leading dims `lead` (`dreamer4.actions`)."""
    values = {}
    for c in space.components:
        if c.kind == "categorical":
            values[c.name] = torch.randint(0, c.size, lead, generator=g)
        elif c.kind == "binary":
            values[c.name] = torch.randint(0, 2, (*lead, c.size), generator=g).bool()
        else:
            values[c.name] = torch.randn(*lead, c.size, generator=g)
    return values if len(values) > 1 else next(iter(values.values()))


def frames(cfg: Config, i: int, B: int | None = None) -> dict:
    """Tokenizer batch i: uint8 clips (B, T, H, W, 3)."""
    tc = cfg.tokenizer
    g = torch.Generator().manual_seed(i)
    shape = (B or tc.batch_size, tc.seq_len, tc.image_height or tc.image_size, tc.image_size, 3)
    return {"image": torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)}


def latent_batch(cfg: Config, i: int, B: int | None = None, T: int | None = None) -> dict:
    """Batch i of latents with everything the dynamics and agent trainers read. Without T, its length
    follows the loader's schedule (every `long_every`-th batch is long), so long batches reach training."""
    from dreamer4.actions import get_action_space
    from dreamer4.agent.heads import task_names

    lc, tc = cfg.loader, cfg.tokenizer
    g = torch.Generator().manual_seed(1000 + i)
    B = B or lc.batch_size
    T = T or (lc.long_seq_len if lc.long_every and (i + 1) % lc.long_every == 0 else lc.seq_len)
    space = get_action_space(cfg.dynamics.action_space)
    return {"z": torch.rand(B, T, tc.num_latents, tc.bottleneck_dim, generator=g) * 2 - 1,
            "action": random_action(space, (B, T), g), "action_mask": torch.rand(B, T, generator=g) > 0.2,
            "single_image": torch.arange(B) == B - 1,  # one single-image item per batch (its own path)
            "task": torch.randint(0, len(task_names(space.name)), (B,), generator=g),
            "relevant": torch.arange(B) < B // 2, "task_reward": (torch.rand(B, T, generator=g) > 0.7).float()}


def _stream(fn: Callable[[int], dict]):
    from dreamer4.train.tokenizer import BatchStream

    return BatchStream(fn)


def _steps(record: dict) -> str:
    median = record.get("train_step_s")
    return f"{record['steps']} steps" + (f", median step {median:.3f} s" if median is not None else "")


# --------------------------------------------------------------------------- stages


def stage_tokenizer(cfg: Config, device: torch.device, root: Path) -> str:
    from dreamer4.train.tokenizer import fit_tokenizer

    holdout = frames(cfg, 999, B=2)["image"]
    record = fit_tokenizer(cfg, root / "tokenizer", _stream(lambda i: frames(cfg, i)), holdout, device=device)
    return f"{_steps(record)}, holdout PSNR {record['final']['psnr']:.1f} dB"


def _fit_dynamics(cfg: Config, device: torch.device, run_dir: Path) -> dict:
    from dreamer4.train.dynamics import fit_dynamics

    sc = cfg.sampling
    holdout = latent_batch(cfg, 999, B=sc.eval_rollouts, T=sc.eval_context + sc.eval_frames)
    return fit_dynamics(cfg, run_dir, _stream(lambda i: latent_batch(cfg, i)), holdout, device=device)


def stage_dynamics(cfg: Config, device: torch.device, root: Path) -> str:
    record = _fit_dynamics(cfg, device, root / "dynamics")
    return f"{_steps(record)}, rollout MSE {record['final']['rollout_mse']:.3f}"


def stage_agent(cfg: Config, device: torch.device, root: Path) -> str:
    from dreamer4.train.agent import fit_agent

    record = fit_agent(cfg, root / "agent", _stream(lambda i: latent_batch(cfg, i)),
                       latent_batch(cfg, 999, T=cfg.loader.seq_len), dynamics_ckpt=root / "dynamics" / "checkpoints" / "last.pt",
                       device=device)
    return _steps(record)


def stage_imagine(cfg: Config, device: torch.device, root: Path) -> str:
    from dreamer4.train.agent import fit_imagine

    ic = cfg.imagine
    contexts = _stream(lambda i: latent_batch(cfg, i, B=ic.batch_size, T=ic.context))
    record = fit_imagine(cfg, root / "imagine", contexts, latent_batch(cfg, 999, B=ic.batch_size, T=ic.context),
                         root / "agent" / "checkpoints" / "last.pt", device=device)
    return f"{_steps(record)}, horizon {ic.horizon}"


def stage_fsdp(cfg: Config, device: torch.device, root: Path) -> str:
    """The dynamics trainer under FSDP in a one-rank process group: what `torchrun` gives each rank of
    a multi-GPU run, minus the other ranks (so no cross-GPU traffic is checked)."""
    import dataclasses

    import torch.distributed as dist

    from dreamer4.train import distributed

    if dist.is_initialized():
        raise RuntimeError("a process group exists already; run the check in a process of its own")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, parallel="fsdp"))
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device.index or 0)  # NCCL binds the group to the current device
    dist.init_process_group(backend, store=dist.FileStore(str(root / "fsdp-store"), 1), rank=0, world_size=1)
    try:
        mode = distributed.resolve_mode(cfg.train.parallel, cfg.profile)
        if mode != "fsdp":  # the loop would train unwrapped: the stage would check nothing
            raise RuntimeError(f"train.parallel=fsdp resolved to {mode!r} in a one-rank group")
        record = _fit_dynamics(cfg, device, root / "fsdp")
    finally:
        dist.destroy_process_group()
    return f"{_steps(record)}, {backend}, world size 1"


def stage_streaming(cfg: Config, device: torch.device, root: Path) -> str:
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.metrics.speed import interactive_fps
    from dreamer4.sampling import InteractiveSampler, StreamDecoder
    from dreamer4.tokenizer import Tokenizer

    torch.manual_seed(cfg.seed)  # untrained weights: speed does not depend on them
    model = DynamicsModel.from_config(cfg).to(device).eval()
    tokenizer = Tokenizer(cfg.tokenizer).to(device).eval()
    sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tokenizer))
    r = interactive_fps(sampler, frames=STREAM_FRAMES[device.type])
    want = "compiled" if cfg.sampling.compile else "fused"
    if (r["path"], r["decode_path"]) != (want, want):  # a failed compile only warns when playing
        raise RuntimeError(f"streamed on the {r['path']} path and decoded on the {r['decode_path']} one, "
                           f"expected {want} (see the torch.compile warning above)")
    return (f"{r['fps']:.1f} FPS (batch 1, K={r['steps']}, decode, {want}, median of {r['frames']} frames; "
            f"compile {r['compile_s']:.0f} s)")


# (name, function, the stage whose outputs it reads or None)
STAGES: tuple[tuple[str, Callable[[Config, torch.device, Path], str], str | None], ...] = (
    ("tokenizer", stage_tokenizer, None),
    ("dynamics", stage_dynamics, None),
    ("agent", stage_agent, "dynamics"),
    ("imagine", stage_imagine, "agent"),
    ("fsdp", stage_fsdp, None),
    ("streaming", stage_streaming, None),
)


# --------------------------------------------------------------------------- the check


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _header(cfg: Config, device: torch.device) -> str:
    if device.type == "cuda":
        where = (f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}, "
                 f"bf16 {'supported' if torch.cuda.is_bf16_supported() else 'NOT supported'}")
    else:
        where = f"cpu (testing the check itself), torch {torch.__version__}, {torch.get_num_threads()} threads"
    return (f"gpu-check: {where}; profile {cfg.profile}, {cfg.train.steps} steps per training stage, "
            f"precision {cfg.train.precision}, compile {cfg.train.compile}")


def run_check(cfg: Config, device: torch.device, verbose: bool = False) -> int:
    """Every stage in order, one line each; 0 if all passed, else 1 (see the module docstring)."""
    from dreamer4.errors import one_line

    print(_header(cfg, device), flush=True)
    failed: list[str] = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="dreamer4-gpu-check-") as tmp:
        for name, stage, needs in STAGES:
            if needs in failed:
                failed.append(name)
                print(f"gpu-check: {name:<9}  SKIP  (needs {needs})", flush=True)
                continue
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            t0 = time.perf_counter()
            try:
                note = stage(cfg, device, Path(tmp))
                _sync(device)  # an asynchronous CUDA error belongs to this stage
            except Exception as e:  # noqa: BLE001 — report the stage and go on with the independent ones
                failed.append(name)
                print(f"gpu-check: {name:<9}  FAIL  {time.perf_counter() - t0:6.1f} s  "
                      f"{type(e).__name__}: {one_line(e)}", flush=True)
                if verbose:
                    traceback.print_exc()
                continue
            mem = f", peak {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB" if device.type == "cuda" else ""
            print(f"gpu-check: {name:<9}  ok    {time.perf_counter() - t0:6.1f} s  {note}{mem}", flush=True)
    total = time.perf_counter() - t_all
    if failed:
        hint = "" if verbose else "; --verbose shows the tracebacks"
        print(f"gpu-check: FAILED ({', '.join(failed)}) after {total:.0f} s{hint}", flush=True)
        return 1
    print(f"gpu-check: passed, {len(STAGES)} stages in {total:.0f} s", flush=True)
    return 0


def main(device: str = "cuda", overrides: list[str] = (), verbose: bool = False) -> int:
    """The check's exit status: 2 (with one line on stderr) where CUDA is asked for but absent."""
    if device == "cuda" and not torch.cuda.is_available():
        print(no_cuda_message(), file=sys.stderr)
        return 2
    cfg = check_config(device, list(overrides))
    return run_check(cfg, torch.device(device), verbose)


def _cmd(args) -> None:
    code = main(args.device, args.overrides, args.verbose)
    if code:
        raise SystemExit(code)


def add_parser(sub) -> None:
    """Register `dreamer4 gpu-check` (for `dreamer4.cli`)."""
    p = sub.add_parser("gpu-check", help="every stage for a few steps at reduced gpu-profile sizes on CUDA, timed "
                                         "(exit 1 on any error, 2 without a GPU; make gpu-check)")
    p.add_argument("--device", choices=("cuda", "cpu"), default="cuda",
                   help="cpu: test the check itself (smoke sizes, fp32, no compile); default: %(default)s")
    p.add_argument("--verbose", action="store_true", help="print the traceback of a failing stage")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted overrides applied after the check's own (e.g. train.compile=false)")
    p.set_defaults(func=_cmd)
