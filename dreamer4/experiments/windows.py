"""Holdout evaluation windows and what is measured on them: the recorded context + continuation of
a few holdout episodes, a model's decoded continuation from the true context, PSNR / SSIM per
frame. Shared by action generalization (`dreamer4.experiments.actgen`), the dynamics checks
(`dreamer4.experiments.rollouts`) and the diagnostics in tools/.

Windows are deterministic (evenly spread over every valid start), and generation seeds its noise
per batch from `seed`, so every model is scored on the same windows with the same noise.

Dimension letters: N windows, T = C + H frames per window, B windows per generation batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from dreamer4.config import Config


@dataclass
class Windows:
    """N holdout windows (of every evaluation domain, domain after domain): T = context + horizon
    frames each. All domains are generated in the same batches."""

    context: int
    horizon: int
    domain: list[str]  # (N,) the window's domain
    ids: list[str]  # (N,) "<episode file>@<start>"
    z: np.ndarray  # (N, T, N_b, D_b) float32 cached latents
    image: np.ndarray  # (N, T, H, W, 3) uint8 recorded frames
    action: np.ndarray  # (N, T) int64; action[t] produced frame t
    mask: np.ndarray  # (N, T) bool; False only at an episode's reset frame


def spread_starts(lengths: Sequence[int], T: int, n: int) -> list[tuple[int, int]]:
    """(episode index, start) of `n` windows of T frames evenly spread over every valid window of
    episodes of these lengths (each ≥ T), in ascending order; all of them if fewer."""
    cum = np.concatenate([[0], np.cumsum([length - T + 1 for length in lengths])])
    ranks = np.linspace(0, cum[-1] - 1, num=min(n, int(cum[-1]))).round().astype(np.int64)
    which = np.searchsorted(cum, ranks, side="right") - 1
    return list(zip(which.tolist(), (ranks - cum[which]).tolist()))


def holdout_windows(dataset, latents_dir: str | Path, domains: Iterable[str], n: int, context: int,
                    horizon: int, split: str = "holdout") -> Windows:
    """Per domain, `n` windows evenly spread over every valid window of its holdout episodes (all
    of them if fewer); deterministic, so every model sees the same windows. `split="train"`: from
    the training episodes instead (to choose evaluation settings without touching the holdout)."""
    from dreamer4.train.dynamics import latent_file

    T = context + horizon
    out = {"domain": [], "ids": [], "z": [], "image": [], "action": [], "mask": []}
    for domain in domains:
        eps = [e for e in dataset.select(split, [domain]) if e.frames >= T]
        if not eps:
            longest = max((e.frames for e in dataset.select(split, [domain])), default=0)
            raise ValueError(f"no {domain} {split} episode has {T} frames (context {context} + horizon {horizon}); "
                             f"the longest has {longest}: collect longer episodes or shorten the protocol")
        loaded = (-1, None, None)
        for e_idx, s in spread_starts([e.frames for e in eps], T, n):
            if loaded[0] != e_idx:  # ranks ascend, so each episode is read once
                info = eps[e_idx]
                loaded = (e_idx, dataset.read(info), np.load(latent_file(latents_dir, info.file)))
            _, ep, z = loaded
            out["domain"].append(domain)
            out["ids"].append(f"{eps[e_idx].file}@{s}")
            out["z"].append(z[s:s + T])
            out["image"].append(ep.image[s:s + T])
            out["action"].append(ep.action[s:s + T])
            out["mask"].append(np.arange(s, s + T) != 0)
    return Windows(context=context, horizon=horizon, domain=out["domain"], ids=out["ids"],
                   **{k: np.stack(out[k]) for k in ("z", "image", "action", "mask")})


def batches(n: int, size: int):
    """Slices of `size` over range(n)."""
    for i in range(0, n, size):
        yield slice(i, min(i + size, n))


def summarise(pixels: list[np.ndarray], win: Windows) -> dict:
    """uint8 frames (N, H, h, w, 3) in batches → per domain: PSNR / SSIM per frame against the
    recorded frames, averaged per window (the values a bootstrap resamples) and per step."""
    from dreamer4.metrics.image import psnr, ssim

    pix, truth = np.concatenate(pixels), win.image[:, win.context:]
    per_frame = {"psnr": psnr(pix, truth, cap_db=100.0), "ssim": ssim(pix, truth)}  # (N, H) each
    out = {}
    for d in dict.fromkeys(win.domain):
        sel = np.array([x == d for x in win.domain])
        entry = {"windows": int(sel.sum()), "window_ids": [i for i, x in zip(win.ids, win.domain) if x == d]}
        for m, v in per_frame.items():
            entry[m] = float(v[sel].mean())
            entry[f"{m}_per_window"] = v[sel].mean(1).tolist()
            entry[f"{m}_by_step"] = v[sel].mean(0).tolist()
        out[d] = entry
    return out


def tokenizer_ceiling(tok, win: Windows, batch: int) -> dict:
    """PSNR / SSIM of the tokenizer decoding the *true* latents of the generated frames (context
    prefilled the same way): the best a perfect dynamics model could score."""
    return summarise([ceiling_pixels(tok, win, batch)], win)


def ceiling_pixels(tok, win: Windows, batch: int) -> np.ndarray:
    """uint8 (N, H, h, w, 3): the tokenizer's decoding of every window's true horizon latents (the
    frames `tokenizer_ceiling` scores)."""
    import torch

    from dreamer4.sampling import StreamDecoder
    from dreamer4.tokenizer import to_uint8

    device = next(tok.parameters()).device
    C, pixels = win.context, []
    with torch.inference_mode():
        for sl in batches(len(win.ids), batch):
            z = torch.from_numpy(win.z[sl]).to(device)
            dec = StreamDecoder(tok, z.shape[0])
            dec.prefill(z[:, :C])
            frames = [dec(z[:, t:t + 1]) for t in range(C, C + win.horizon)]
            pixels.append(to_uint8(torch.cat(frames, dim=1)).cpu().numpy())
    return np.concatenate(pixels)


def generate_pixels(model, tok, cfg: Config, win: Windows, *, batch: int, seed: int, actions: bool = True
                    ) -> np.ndarray:
    """uint8 (N, H, h, w, 3): the model's decoded continuation of every window from its C true
    context latents and the recorded actions (`actions=False`: unlabeled throughout). Batch k's
    noise is seeded with `seed + k`."""
    import torch

    from dreamer4.sampling import InteractiveSampler, StreamDecoder
    from dreamer4.tokenizer import to_uint8

    device = next(model.parameters()).device
    C, H = win.context, win.horizon

    def continuation(k: int, sl: slice) -> np.ndarray:
        z = torch.from_numpy(win.z[sl]).to(device)
        a = torch.from_numpy(win.action[sl]).to(device)
        mask = torch.from_numpy(win.mask[sl]).to(device)
        B = z.shape[0]
        g = torch.Generator(device=device).manual_seed(seed + k)
        sampler = InteractiveSampler(model, cfg.objective, cfg.sampling, decode=StreamDecoder(tok, B))
        out = sampler.generate(
            H, batch_size=B, context=z[:, :C] if C else None,
            context_action=a[:, :C] if actions and C else None, context_mask=mask[:, :C] if actions and C else None,
            actions=a[:, C:] if actions else None, generator=g, decode=True)
        return to_uint8(out["pixels"]).cpu().numpy()

    with torch.inference_mode():
        return np.concatenate([continuation(k, sl) for k, sl in enumerate(batches(len(win.ids), batch))])
