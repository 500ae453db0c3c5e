"""The cascade's measurement: its shared stages and the per-row `measure` (paper §4.4, `tab:ablations`,
`fig:nfe`; DESIGN §8, §9; the contract is in docs/cascade.md, the protocol in its "Measurement").

Shared stages (each computed once per `cascade run`, skipped when its outputs are current):
- `tokenizer_stage`: `train_tokenizer` (resumable) then `encode_dataset` (the latent cache), in
  `<work>/tokenizer-<hash>` and `<work>/latents-<hash>`; hash = the tokenizer run's config.
- `bc_policy_stage` (dreamer4.experiments.bc_policy): ONE behavioural-cloning policy shared by every
  row, the FVD protocol's "fixed BC policy" (an MLP from a frame's tokenizer latent to the next action).
- `fvd_reference_stage`: I3D statistics of 16-frame holdout chunks (`holdout_stats`: cached on disk,
  keyed by the holdout's checksum, the chunking and the extractor id), and the extractor itself.

`measure(row, shared, out_dir)`: train the row's dynamics model (`train_dynamics`, resumable, the
row's budget), then per evaluation point (the row itself, or each `row.sweep` point):
- `train_step_s`: median optimizer step on the row's own batch schedule (`train_step_seconds`);
- `fps`: interactive FPS at batch 1, KV cache, per-frame decode (`interactive_fps`), K = the point's
  `sampling.steps`; the median of a few repeats, each after a full-window warm-up;
- `fvd`: videos of 2·C frames (the paper: 384 = 2 × 192) generated from nothing, each next action
  sampled by the shared BC policy from the frame just generated, decoded to pixels, cut into
  16-frame chunks, FVD against the holdout statistics, with N, the extractor id and a bootstrap spread.

Choices (why):
- The tokenizer's run config holds only what it reads (`tokenizer_config`): data, tokenizer, optimizer,
  loop settings, with the *profile's* `train.steps` (the spec's per-row budget is the dynamics rows').
  So neither a row's design nor an unrelated profile section retrains it; its folder is keyed by that
  config's hash and the dataset's manifest checksum (where the data lives is not part of the hash).
- The speed numbers (`train_step_s`, `fps`) come with spreads (IQR/1.35 of the timed steps, the std of
  the FPS repeats) that the claims use; they are measured in the row's own moment, so on a shared
  machine compare them with care (docs/cascade.md "Measurement").
- Every row generates from the same seeds (noise and policy draws): common random numbers, so rows
  differ by their model, not by luck of the draw.
- Sizes that are not config fields (FVD N, repeats, BC steps) are per-profile `PROTOCOLS` here;
  they are recorded in every result. Changing one changes the protocol: bump the spec's `version`.

Shapes: B batch, T frames, N_b × D_b the tokenizer bottleneck, H × W pixels, A actions.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from dreamer4.config import Config, LoaderConfig, OptimConfig
from dreamer4.config_load import load_config
from dreamer4.records import config_hash
from dreamer4.metrics.fvd import CLIP_LEN

if TYPE_CHECKING:
    from dreamer4.experiments.spec import ResolvedRow

PROTOCOL_VERSION = 1  # recorded with every result; bump with the spec's version when the protocol changes


@dataclass(frozen=True)
class Protocol:
    """Measurement sizes per profile (see the module docstring; docs/cascade.md "Measurement")."""

    fvd_videos: int  # generated videos per FVD; each has `video_frames(C)` frames → N = videos · frames / 16
    fvd_batch: int  # videos generated at once (batched sampler; interactive FPS is measured separately)
    fvd_ref_clips: int  # holdout chunks in the reference statistics (fewer if the holdout is smaller)
    fvd_bootstrap: int  # bootstrap resamples of the generated features for `fvd_spread`
    i3d_batch: int
    i3d_compile: bool  # inductor pays off for hundreds of clips, not for a test
    fps_frames: int  # timed frames per FPS repeat (after a warm-up of C frames)
    fps_repeats: int
    step_warmup: int  # untimed optimizer steps before timing
    step_timed: int  # timed optimizer steps (batches i = warmup … warmup + timed − 1 of the schedule)
    bc_steps: int
    bc_batch: int
    bc_hidden: int
    bc_lr: float = 1e-3


PROTOCOLS: dict[str, Protocol] = {
    "smoke": Protocol(fvd_videos=2, fvd_batch=2, fvd_ref_clips=4, fvd_bootstrap=10, i3d_batch=4, i3d_compile=False,
                      fps_frames=4, fps_repeats=2, step_warmup=1, step_timed=3, bc_steps=30, bc_batch=64,
                      bc_hidden=32),
    "small": Protocol(fvd_videos=32, fvd_batch=32, fvd_ref_clips=128, fvd_bootstrap=50, i3d_batch=4,
                      i3d_compile=True, fps_frames=16, fps_repeats=3, step_warmup=2, step_timed=12,
                      bc_steps=2000, bc_batch=256, bc_hidden=256),
    "gpu": Protocol(fvd_videos=256, fvd_batch=64, fvd_ref_clips=1024, fvd_bootstrap=50, i3d_batch=8,
                    i3d_compile=True, fps_frames=64, fps_repeats=3, step_warmup=3, step_timed=20,
                    bc_steps=5000, bc_batch=512, bc_hidden=512),
    "paper": Protocol(fvd_videos=1024, fvd_batch=64, fvd_ref_clips=24576, fvd_bootstrap=50, i3d_batch=8,
                      i3d_compile=True, fps_frames=64, fps_repeats=3, step_warmup=3, step_timed=20,
                      bc_steps=20000, bc_batch=1024, bc_hidden=1024),
}


def protocol(cfg: Config) -> Protocol:
    return PROTOCOLS[cfg.profile]


def video_frames(context: int) -> int:
    """Frames per FVD video: twice the context C (the paper: 384 frames at C = 192), in whole chunks."""
    return max(CLIP_LEN, math.ceil(2 * context / CLIP_LEN) * CLIP_LEN)


def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _spread(values: list[float]) -> float:
    """One-sigma-like spread: IQR / 1.35 (robust to the odd descheduled step), 0 for < 2 values."""
    if len(values) < 2:
        return 0.0
    q = statistics.quantiles(values, n=4, method="inclusive")
    return (q[2] - q[0]) / 1.349


def _machine(device: torch.device) -> dict:
    return {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "threads": torch.get_num_threads()}


def _set_threads(cfg: Config) -> None:
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)


# --------------------------------------------------------------------------- tokenizer stage


@dataclass
class TokenizerArtifacts:
    """`shared["tokenizer"]`: the trained tokenizer (eval, fp32) and the dataset's latent cache."""

    run_dir: Path
    latents_dir: Path
    data_dir: Path
    config_hash: str
    tokenizer: nn.Module
    summary: dict  # steps, train time, holdout PSNR/SSIM, LPIPS backbone


def tokenizer_config(cfg: Config) -> Config:
    """The tokenizer run's config: only what the tokenizer reads, so that nothing else (a row's design,
    another profile section) retrains it. From `cfg`: seed, folders, the data sections, `tokenizer`,
    `optim`, the loader's seed and the loop settings (precision, threads, …), except `train.steps`,
    which is the profile's own (the spec's budget is the dynamics rows'), and `optim.warmup_steps`,
    the profile's too. Every other section keeps its defaults. See the module docstring."""
    profile = load_config(cfg.profile)
    train = dataclasses.replace(cfg.train, steps=profile.train.steps)
    optim = dataclasses.replace(cfg.optim, warmup_steps=profile.optim.warmup_steps)
    if cfg.tokenizer.lr is not None:  # the tokenizer trains at its own lr: optim.lr is the dynamics'
        optim = dataclasses.replace(optim, lr=OptimConfig().lr)  # so a dynamics recipe keeps the tokenizer
    return Config(profile=cfg.profile, seed=cfg.seed, data_dir=cfg.data_dir, runs_dir=cfg.runs_dir, env=cfg.env,
                  contractor=cfg.contractor, collect=cfg.collect, loader=LoaderConfig(seed=cfg.loader.seed),
                  tokenizer=cfg.tokenizer, optim=optim, train=train)


def _current(results: Path, cfg_hash: str) -> dict | None:
    try:
        record = json.loads(results.read_text())
    except (OSError, ValueError):
        return None
    return record if record.get("config_hash") == cfg_hash else None


def tokenizer_stage(cfg: Config, shared: dict, work_dir: Path) -> TokenizerArtifacts:
    from dreamer4.train.encode import encode_dataset, load_tokenizer
    from dreamer4.train.loop import resolve_device
    from dreamer4.train.tokenizer import train_tokenizer

    _set_threads(cfg)
    from dreamer4.data.episodes import Dataset

    tcfg = tokenizer_config(cfg)
    data_dir = Path(shared["dataset"].root)
    data_id = dataset_checksum(Dataset.open(data_dir))
    h = config_hash(tcfg)
    key = f"{h}-{str(data_id)[:8]}"  # the config and the data it reads, wherever that data lives
    run_dir, latents = Path(work_dir) / f"tokenizer-{key}", Path(work_dir) / f"latents-{key}"
    record = _current(run_dir / "results.json", h)
    if record is None or not (run_dir / "checkpoints" / "last.pt").is_file():
        record = train_tokenizer(tcfg, run_dir=run_dir, data_dir=data_dir)  # resumes from its checkpoint
    encode_dataset(tcfg, run_dir=run_dir, data_dir=data_dir, out=latents)  # skips encoded episodes
    tok, info = load_tokenizer(run_dir, tcfg, resolve_device(cfg.train.device))
    final = record.get("final", {})
    summary = {"config_hash": h, "steps": record.get("steps"), "train_time_s": record.get("train_time_s"),
               "params": record.get("params"), "checkpoint_sha256": info["checkpoint_sha256"],
               "lpips_backbone": record.get("provenance", {}).get("lpips_backbone"),
               **{k: final.get(k) for k in ("psnr", "ssim", "lpips") if k in final}}
    return TokenizerArtifacts(run_dir, latents, data_dir, h, tok.requires_grad_(False), summary)


# --------------------------------------------------------------------------- FVD reference


@dataclass
class FVDReference:
    """`shared["fvd_reference"]`: holdout statistics (with the features, for KVD) and the extractor that made them."""

    stats: Any  # FVDStats; `.features` (N_ref, 400) float32 is never None here (`holdout_stats` ensures it)
    extractor: Any  # I3DFeatures
    chunking: dict
    dataset_checksum: str


def dataset_checksum(ds) -> str:
    """Identity of a dataset's content: sha256 over every episode's file name and checksum."""
    items = sorted((e["file"], e["sha256"]) for e in ds.manifest["episodes"])
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()


def holdout_checksum(ds) -> str:
    """Identity of the holdout frames: sha256 over the holdout episodes' files and checksums."""
    items = sorted((e.file, e.sha256) for e in ds.select("holdout"))
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()


def holdout_chunks(ds, n: int) -> tuple[list[tuple[int, int]], int]:
    """`n` (episode position, start) pairs evenly spread over all non-overlapping 16-frame chunks of the
    holdout episodes (all of them if there are fewer); and how many chunks exist."""
    infos = ds.select("holdout")
    every = [(i, s) for i, info in enumerate(infos) for s in range(0, info.frames - CLIP_LEN + 1, CLIP_LEN)]
    if len(every) < 2:
        raise ValueError(f"the holdout split holds {len(every)} chunk(s) of {CLIP_LEN} frames; FVD needs ≥ 2")
    pick = np.unique(np.linspace(0, len(every) - 1, num=min(n, len(every))).round().astype(np.int64))
    return [every[k] for k in pick], len(every)


def fvd_reference_stage(cfg: Config, shared: dict, work_dir: Path) -> FVDReference:
    from dreamer4.data.episodes import Dataset
    from dreamer4.metrics.fvd import I3DFeatures, holdout_stats

    _set_threads(cfg)
    prot = protocol(cfg)
    ds = Dataset.open(shared["dataset"].root)
    chosen, available = holdout_chunks(ds, prot.fvd_ref_clips)
    chunking = {"split": "holdout", "clip_len": CLIP_LEN, "stride": CLIP_LEN, "selection": "evenly spaced",
                "n_clips": len(chosen), "available": available}
    extractor = I3DFeatures(batch_size=prot.i3d_batch, precision="fp32", compile=prot.i3d_compile)

    def make_clips() -> np.ndarray:
        infos = ds.select("holdout")
        images = {i: ds.read(infos[i]).image for i in sorted({i for i, _ in chosen})}
        return np.stack([images[i][s:s + CLIP_LEN] for i, s in chosen])

    checksum = holdout_checksum(ds)
    stats = holdout_stats(Path(work_dir) / "fvd", dataset_checksum=checksum, chunking=chunking,
                          extractor=extractor, make_clips=make_clips)
    return FVDReference(stats, extractor, chunking, checksum)


# --------------------------------------------------------------------------- per-row pieces


def train_row(cfg: Config, run_dir: Path, tok: TokenizerArtifacts) -> dict:
    """Train (or resume, or reuse when finished) the row's dynamics model; its results record."""
    from dreamer4.train.dynamics import train_dynamics

    record = _current(run_dir / "results.json", config_hash(cfg))
    if record is not None and (run_dir / "checkpoints" / "last.pt").is_file():
        return record
    return train_dynamics(cfg, run_dir=run_dir, latents_dir=tok.latents_dir, data_dir=tok.data_dir)


def load_dynamics(cfg: Config, run_dir: Path, device: torch.device):
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.train.checkpoint import load_model_weights

    model = DynamicsModel.from_config(cfg).to(device)
    load_model_weights(run_dir / "checkpoints" / "last.pt", model, map_location=device)  # one-line mismatch error
    return model.eval().requires_grad_(False)


def measure_train_step(cfg: Config, tok: TokenizerArtifacts, prot: Protocol, device: torch.device) -> dict:
    """Median seconds of one full optimizer step (forward under `train.precision`, backward, clip, AdamW)
    of a fresh model on the row's own batches: batch i of the loader's length schedule, so the median of
    an alternating schedule is a short step and of a long-only one a long step (DESIGN §8)."""
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.metrics.speed import train_step_seconds
    from dreamer4.train.dynamics import LOSS_SCALES, latent_loader, make_step_fn
    from dreamer4.train.loop import RunningRMS, autocast, make_optimizer

    torch.manual_seed(cfg.seed)
    model = DynamicsModel.from_config(cfg).to(device).train()
    norm = RunningRMS(tuple(LOSS_SCALES), rate=cfg.objective.loss_rms_rate).to(device)
    step_fn, opt = make_step_fn(model, cfg, norm, device), make_optimizer(model, cfg.optim)
    loader = latent_loader(tok.data_dir, tok.latents_dir, cfg.loader, "train",
                           (cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim))
    batches = iter([loader.batch(i) for i in range(prot.step_warmup + prot.step_timed)])  # drawn before timing
    del loader
    times: list[tuple[int, float]] = []

    def step() -> None:
        batch = next(batches)
        t0 = time.perf_counter()
        with autocast(cfg.train.precision, device):
            loss = step_fn(batch)["loss"]
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((int(batch["z"].shape[1]), time.perf_counter() - t0))

    out = train_step_seconds(step, steps=prot.step_timed, warmup=prot.step_warmup, device=device)
    timed = times[prot.step_warmup:]
    by_len: dict[int, list[float]] = {}
    for T, s in timed:
        by_len.setdefault(T, []).append(s)
    return {"train_step_s": out["train_step_s"], "train_step_s_spread": _spread([s for _, s in timed]),
            "train_step_detail": {"steps": out["steps"], "warmup": out["warmup"], "batch": cfg.loader.batch_size,
                                  "precision": cfg.train.precision, "median_by_len": {
                                      str(T): statistics.median(v) for T, v in sorted(by_len.items())},
                                  "steps_by_len": {str(T): len(v) for T, v in sorted(by_len.items())}}}


def measure_fps(model, tokenizer, cfg: Config, prot: Protocol) -> dict:
    """Interactive FPS (batch 1, KV cache, decode to pixels): median of `fps_repeats` runs of
    `interactive_fps`, each after a warm-up that fills the context window."""
    from dreamer4.metrics.speed import interactive_fps
    from dreamer4.sampling import InteractiveSampler, StreamDecoder

    sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tokenizer))
    runs = [interactive_fps(sampler, frames=prot.fps_frames, decode=True, seed=cfg.seed + r)
            for r in range(prot.fps_repeats)]
    fps = [r["fps"] for r in runs]
    spread = statistics.stdev(fps) if len(fps) > 1 else 0.0
    first = runs[0]
    return {"fps": statistics.median(fps), "fps_spread": spread,
            "fps_detail": {"repeats": fps, "frames": first["frames"], "warmup": first["warmup"],
                           "steps": first["steps"], "decode": first["decode"], "batch_size": 1,
                           "device": first["device"], "threads": first["threads"], "precision": "fp32"}}


@torch.inference_mode()
def generate_clips(model, tokenizer, cfg: Config, policy: nn.Module, prot: Protocol) -> np.ndarray:
    """The FVD videos (module docstring) as uint8 chunks (N, 16, H, W, 3), N = videos · frames / 16.
    `policy` is the shared `dreamer4.experiments.bc_policy.BCPolicy` (not imported here: it imports this)."""
    from dreamer4.sampling import InteractiveSampler, StreamDecoder
    from dreamer4.tokenizer import to_uint8

    device = next(model.parameters()).device
    L = video_frames(model.context)
    g = torch.Generator(device=device).manual_seed(cfg.seed)  # same draws for every row
    pg = torch.Generator().manual_seed(cfg.seed + 1)
    chunks = []
    for start in range(0, prot.fvd_videos, prot.fvd_batch):
        B = min(prot.fvd_batch, prot.fvd_videos - start)
        sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tokenizer, B))
        out = sampler.generate(L, batch_size=B, policy=policy.actor(B, pg), generator=g, decode=True)
        px = to_uint8(out["pixels"]).cpu().numpy()  # (B, L, H, W, 3)
        chunks.append(px.reshape(B * L // CLIP_LEN, CLIP_LEN, *px.shape[2:]))
    return np.concatenate(chunks)


def measure_fvd(model, tokenizer, cfg: Config, policy: nn.Module, ref: FVDReference, prot: Protocol) -> dict:
    from dreamer4.metrics.fvd import FVDStats, fvd_from_stats, kvd, kvd_bootstrap

    t0 = time.perf_counter()
    clips = generate_clips(model, tokenizer, cfg, policy, prot)
    t1 = time.perf_counter()
    feats = ref.extractor(clips)
    t2 = time.perf_counter()
    ext = ref.extractor.extractor_id
    result = fvd_from_stats(FVDStats.from_features(feats, ext), ref.stats)
    rng = np.random.default_rng(cfg.seed)
    resamples = [rng.integers(len(feats), size=len(feats)) for _ in range(prot.fvd_bootstrap)]
    boot = [fvd_from_stats(FVDStats.from_features(feats[i], ext), ref.stats).fvd for i in resamples]
    # KVD of the same resamples (one pass over the Gram matrices). A row drawn twice is a pair of equal
    # points, which lifts each resample's KVD by ~(k(x, x) − k(x, x'))/N; only the spread is used
    kboot = kvd_bootstrap(feats, ref.stats.features, resamples)

    def spread(values) -> float:
        return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0

    return {"fvd": result.fvd, "fvd_chunks": result.n_gen, "fvd_extractor": ext, "fvd_spread": spread(boot),
            "kvd": kvd(feats, ref.stats.features), "kvd_chunks": result.n_gen, "kvd_spread": spread(kboot),
            "fvd_detail": {"ref_chunks": result.n_ref, "videos": prot.fvd_videos, "video_frames":
                           video_frames(model.context), "steps": cfg.sampling.steps, "context": "none",
                           "policy": "shared BC policy, sampled", "bootstrap": prot.fvd_bootstrap,
                           "generate_s": t1 - t0, "features_s": t2 - t1, "frames_mean": float(clips.mean())}}


# --------------------------------------------------------------------------- measure


def measure(row: ResolvedRow, shared: dict, out_dir: Path) -> dict:
    """The cascade's measure (docs/cascade.md): train, then train-step seconds, FPS and FVD per point."""
    from dreamer4.train.loop import resolve_device

    cfg, progress = row.config, shared["progress"]
    tok: TokenizerArtifacts = shared["tokenizer"]
    prot, device = protocol(cfg), resolve_device(cfg.train.device)
    _set_threads(cfg)
    t0 = time.perf_counter()
    progress("train")
    record = train_row(cfg, Path(out_dir) / "dynamics", tok)
    train_s = time.perf_counter() - t0
    progress("train step timing")
    metrics: dict[str, Any] = measure_train_step(cfg, tok, prot, device)
    model = load_dynamics(cfg, Path(out_dir) / "dynamics", device)
    tokenizer = tok.tokenizer.to(device)
    points = row.sweep or ()
    evaluated = []
    for k, point in enumerate(points or [None]):
        pcfg = cfg if point is None else point.config
        progress(f"fps K={pcfg.sampling.steps}", k / max(len(points), 1))
        m = measure_fps(model, tokenizer, pcfg, prot)
        progress(f"fvd K={pcfg.sampling.steps}", (k + 0.5) / max(len(points), 1))
        m.update(measure_fvd(model, tokenizer, pcfg, shared["bc_policy"], shared["fvd_reference"], prot))
        evaluated.append(m if point is None else {"value": point.value, **m})
    if points:
        metrics["sweep"] = evaluated
    else:
        metrics.update(evaluated[0])
    final = record.get("final", {})
    metrics.update({
        **_machine(device),
        "protocol": {"version": PROTOCOL_VERSION, **dataclasses.asdict(prot)},
        "train": {"steps": record.get("steps"), "train_time_s": record.get("train_time_s"),
                  "stopped_by": record.get("stopped_by"), "params": record.get("params"),
                  "wall_s": train_s,
                  **{k: final.get(k) for k in ("holdout_loss", "rollout_mse") if k in final}},
        "tokenizer": tok.summary,
        "bc_policy": {"holdout_accuracy": shared["bc_policy"].info["holdout"]["accuracy"],
                      "majority_accuracy": shared["bc_policy"].info["holdout"]["majority_accuracy"]},
        "fvd_reference": {"chunks": shared["fvd_reference"].stats.n, "checksum": shared["fvd_reference"].dataset_checksum[:16]},
    })
    return metrics
