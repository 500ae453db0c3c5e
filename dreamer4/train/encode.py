"""Cache a dataset's tokenizer latents for the dynamics model: `dreamer4 encode --profile P`.

Each episode's frames go through the trained tokenizer's *encoder* causally, in chunks of
frames with its KV cache (`Transformer(..., cache=, write=True)`), which equals one full pass
with the sliding window of C frames (tested) at a fraction of the memory. The result, one
float32 array (frames, N_b, D_b) per episode, is written atomically to
`dreamer4.train.dynamics.latent_file(out, episode.file)` (the layout the dynamics loader reads).

The tokenizer comes from `<run_dir>/checkpoints/last.pt` with the tokenizer config stored in
`<run_dir>/config.yaml` (the run's own config is the source of truth; a `cfg.tokenizer` that
differs is an error rather than a silent mismatch). `<out>/manifest.json` records which
tokenizer (its config hash, checkpoint step and sha256) and which dataset (identity hash)
produced the cache; a rerun skips episodes already encoded by the same tokenizer, and
re-encodes everything if the tokenizer changed.

Precision: fp32 by default (`precision`), since the dynamics model is trained to reproduce
these values; bf16 autocast is ~2× faster on AMX CPUs and perturbs latents by ~1e-2.
"""

from __future__ import annotations

import dataclasses
import io
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from dreamer4.config import Config, TokenizerConfig
from dreamer4.config_load import merge
from dreamer4.errors import ConfigError
from dreamer4.records import config_hash
from dreamer4.io import atomic_write_bytes, atomic_write_json
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.checkpoint import load_checkpoint
from dreamer4.train.loop import autocast, resolve_device

CHUNK = 32  # frames per encoder pass (memory ∝ CHUNK · min(CHUNK + C, …) tokens²)


def load_tokenizer(run_dir: str | Path, cfg: Config | None = None,
                   device: torch.device | str = "cpu") -> tuple[Tokenizer, dict]:
    """The trained tokenizer of a run folder (eval mode) and a description of it."""
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"no tokenizer checkpoint at {str(ckpt_path)!r}; run `dreamer4 train tokenizer` first")
    stored = yaml.safe_load((run_dir / "config.yaml").read_text())
    tcfg = merge(TokenizerConfig(), stored["tokenizer"], "tokenizer")
    if cfg is not None and dataclasses.asdict(cfg.tokenizer) != dataclasses.asdict(tcfg):
        diff = [k for k, v in dataclasses.asdict(tcfg).items() if dataclasses.asdict(cfg.tokenizer)[k] != v]
        raise ConfigError(f"tokenizer run {str(run_dir)!r} was trained with a different tokenizer config "
                          f"(differs in {diff}); pass the same profile/overrides or another --run-dir")
    ckpt = load_checkpoint(ckpt_path, map_location=device)
    tok = Tokenizer(tcfg).to(device)
    tok.load_state_dict(ckpt["model"])
    tok.eval()
    import hashlib

    info = {"run_dir": str(run_dir), "config_hash": config_hash(tcfg), "step": int(ckpt["step"]),
            "checkpoint_sha256": hashlib.sha256(ckpt_path.read_bytes()).hexdigest()}
    return tok, info


@torch.no_grad()
def encode_frames(tok: Tokenizer, frames: np.ndarray | torch.Tensor, chunk: int = CHUNK,
                  precision: str = "fp32") -> np.ndarray:
    """One episode's uint8 frames (N, H, W, 3) → float32 latents (N, N_b, D_b), causally."""
    device = next(tok.parameters()).device
    frames = torch.as_tensor(frames)
    cache = tok.encoder.init_cache(1)
    out = []
    for i in range(0, len(frames), chunk):
        x = frames[i:i + chunk].to(device)[None]  # (1, T, H, W, 3)
        with autocast(precision, device):
            h = tok.encoder(tok._encoder_tokens(x.float() / 255.0, mask=False), tok.enc_layout,
                            cache=cache, write=True)
            out.append(tok._bottleneck(h)[0].float().cpu())
    return torch.cat(out).numpy()


def encode_dataset(cfg: Config, run_dir: str | Path | None = None, data_dir: str | Path | None = None,
                   out: str | Path | None = None, precision: str = "fp32") -> Path:
    """Encode every episode of the dataset into `out` (default `<runs_dir>/latents`)."""
    from dreamer4.data.episodes import Dataset
    from dreamer4.train.dynamics import latent_file

    run_dir = Path(run_dir) if run_dir is not None else cfg.path(cfg.runs_dir) / "tokenizer"
    out = Path(out) if out is not None else cfg.path(cfg.runs_dir) / "latents"
    device = resolve_device(cfg.train.device)
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    tok, tok_info = load_tokenizer(run_dir, cfg, device)
    ds = Dataset.open(data_dir if data_dir is not None else cfg.path(cfg.data_dir))
    # The tokenizer is identified by what it is (config hash, step, checkpoint sha256), not where its
    # folder lives, so a moved run keeps its cache.
    tok_id = {k: v for k, v in tok_info.items() if k != "run_dir"}
    ident = {"tokenizer": tok_id, "dataset_identity_hash": ds.manifest.get("identity_hash"),
             "shape": [tok.num_latents, tok.bottleneck_dim], "dtype": "float32", "precision": precision}
    manifest_path = out / "manifest.json"
    done: dict[str, int] = {}
    if manifest_path.is_file():
        import json

        old = json.loads(manifest_path.read_text())
        if isinstance(old.get("tokenizer"), dict):  # caches written before run_dir left the identity
            old["tokenizer"] = {k: v for k, v in old["tokenizer"].items() if k != "run_dir"}
        if {k: old.get(k) for k in ident} == ident:
            done = old.get("episodes", {})
    t0, n_frames = time.perf_counter(), 0
    from tqdm import tqdm

    for info in tqdm(ds.episodes, desc="encode", disable=None):
        path = latent_file(out, info.file)
        if done.get(info.file) == info.frames and path.is_file():
            continue
        z = encode_frames(tok, ds.read(info).image, precision=precision)
        buf = io.BytesIO()
        np.save(buf, z.astype(np.float32))
        atomic_write_bytes(path, buf.getvalue())
        done[info.file] = info.frames
        n_frames += len(z)
        atomic_write_json(manifest_path, {**ident, "episodes": done})
    atomic_write_json(manifest_path, {**ident, "episodes": done})
    dt = time.perf_counter() - t0
    print(f"encode: {n_frames} new frames in {dt:.0f}s ({n_frames / max(dt, 1e-9):.0f} frames/s) → {out}")
    return out
