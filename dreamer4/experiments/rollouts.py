"""Does a trained dynamics model predict the game? `dreamer4 eval dynamics --profile P`; docs/dynamics.md.

Two holdout checks on a trained tokenizer + dynamics pair (run folders `runs/<profile>/{tokenizer,
dynamics}`, latent cache `runs/<profile>/latents`):

1. **Continuations.** N holdout windows of C true context frames + H recorded frames. The model
   generates the H frames from the C context latents and the *recorded* actions (KV cache, K steps per
   frame, decoded by the tokenizer with its context prefilled); PSNR / SSIM per frame against the
   recorded frames. Baselines on the same windows: **copy-last-frame** (the last recorded context frame
   repeated H times — what a model that ignores actions and dynamics scores) and the **tokenizer
   ceiling** (decoding the true latents: what a perfect dynamics model would score).
2. **Long rollouts.** M windows of C context + L ≫ C frames (past the sliding context, so the cache
   rolls). Per-frame pixel MSE against the recorded frames is expected to grow as the game diverges
   (enemies move at random); "no blow-up" means it levels off at or below the error of an *unrelated*
   real frame (the recorded frames of another window at the same step), i.e. the model keeps drawing
   plausible Crafter frames instead of drifting to noise or saturation. Criteria (all must hold): every
   value finite; mean MSE over the last quarter ≤ `UNRELATED_FACTOR` × the unrelated-frame MSE; mean
   MSE over the last quarter ≤ `PLATEAU_FACTOR` × the second quarter's (it has stopped growing); and no
   collapse — a blur to the mean image also has a low MSE, so the last quarter's per-frame pixel
   variance and high-frequency energy (mean squared difference of neighbouring pixels) must each be
   ≥ `COLLAPSE_FACTOR` × the recorded frames' (`frame_statistics`).

Results: `results/dynamics/<profile>/rollouts.{json,md}` (run_record provenance, the checkpoints'
hashes, per-step curves) and two frame strips (`strip_png`): `openl.png`, recorded above generated for
`STRIP_WINDOWS` continuation windows, and `long.png`, one long rollout every L/16 frames; written atomically.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import torch

from dreamer4.config import Config
from dreamer4.errors import ConfigError
from dreamer4.experiments.results import bootstrap_mean
from dreamer4.experiments.windows import generate_pixels, holdout_windows, tokenizer_ceiling
from dreamer4.records import run_record
from dreamer4.io import atomic_write_bytes, atomic_write_json, atomic_write_text

UNRELATED_FACTOR = 1.25
PLATEAU_FACTOR = 1.5
COLLAPSE_FACTOR = 0.5  # a generated frame keeps at least half the data's per-frame variance and detail


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _scores(pixels: np.ndarray, truth: np.ndarray) -> dict:
    """uint8 (N, H, h, w, 3) vs (N, H, h, w, 3) → mean PSNR / SSIM, per-step curves, per-window PSNR."""
    from dreamer4.metrics.image import psnr, ssim

    p, s = psnr(pixels, truth, cap_db=100.0), ssim(pixels, truth)
    return {"psnr": float(p.mean()), "ssim": float(s.mean()), "psnr_by_step": p.mean(0).tolist(),
            "ssim_by_step": s.mean(0).tolist(), "psnr_per_window": p.mean(1).tolist()}


def _mse_by_step(pixels: np.ndarray, truth: np.ndarray) -> np.ndarray:
    d = pixels.astype(np.float64) / 255.0 - truth.astype(np.float64) / 255.0
    return (d ** 2).mean(axis=(0, 2, 3, 4))  # (H,)


def with_actions(cfg: Config) -> bool:
    """Whether the model is given the recorded actions: not when it trained with every label hidden
    (`loader.action_label_frac = 0`, the no-action control), whose action embeddings never learned."""
    return cfg.loader.action_label_frac > 0


def continuation_check(model, tok, cfg: Config, win, batch: int) -> tuple[dict, np.ndarray]:
    """The record and the generated frames (N, H, h, w, 3) uint8."""
    t0 = time.perf_counter()
    gen = generate_pixels(model, tok, cfg, win, batch=batch, seed=cfg.seed, actions=with_actions(cfg))
    gen_s = time.perf_counter() - t0
    truth = win.image[:, win.context:]
    copy = np.repeat(win.image[:, win.context - 1:win.context], win.horizon, axis=1)
    model_s, copy_s = _scores(gen, truth), _scores(copy, truth)
    ceiling = tokenizer_ceiling(tok, win, batch)[win.domain[0]]
    gap = np.asarray(model_s["psnr_per_window"]) - np.asarray(copy_s["psnr_per_window"])
    mean, ci = bootstrap_mean(gap, cfg.seed)
    # Post-hoc (added after a result hinged on it): a copied frame identical to the recorded one scores
    # the 100 dB cap, so one static window can outweigh the rest; report the gain without such windows.
    exact = (copy == truth).all(axis=(2, 3, 4)).any(axis=1)  # (N,) some copied frame is exact
    rest_mean, rest_ci = bootstrap_mean(gap[~exact], cfg.seed) if (~exact).any() else (None, None)
    return {"windows": len(win.ids), "context": win.context, "horizon": win.horizon, "generate_s": gen_s,
            "actions": with_actions(cfg),
            "model": model_s, "copy_last_frame": copy_s,
            "tokenizer_ceiling": {k: ceiling[k] for k in ("psnr", "ssim", "psnr_by_step", "ssim_by_step")},
            "psnr_gain_db": mean, "psnr_gain_ci95": ci,
            "windows_model_better": int((gap > 0).sum()), "beats_copy_last_frame": bool(ci[0] > 0),
            "post_hoc": {"psnr_gain_median_db": float(np.median(gap)), "windows_copy_exact": int(exact.sum()),
                         "psnr_gain_db_without_exact": rest_mean, "psnr_gain_ci95_without_exact": rest_ci}}, gen


def long_rollout_check(model, tok, cfg: Config, win, batch: int) -> tuple[dict, np.ndarray]:
    """The record and the generated frames (N, L, h, w, 3) uint8."""
    t0 = time.perf_counter()
    gen = generate_pixels(model, tok, cfg, win, batch=batch, seed=cfg.seed + 1000, actions=with_actions(cfg))
    gen_s = time.perf_counter() - t0
    truth = win.image[:, win.context:]
    mse = _mse_by_step(gen, truth)
    unrelated = _mse_by_step(np.roll(truth, 1, axis=0), truth)  # another window's frame, same step
    q = max(len(mse) // 4, 1)
    stats = {"generated": frame_statistics(gen[:, -q:]), "recorded": frame_statistics(truth[:, -q:])}
    return {"windows": len(win.ids), "context": win.context, "generate_s": gen_s,
            "pixel_mean_last_quarter": float(gen[:, -q:].mean() / 255.0),
            "pixel_mean_truth": float(truth.mean() / 255.0), **bounded_error(mse, unrelated, stats)}, gen


def frame_statistics(frames: np.ndarray) -> dict:
    """Mean per-frame pixel variance and high-frequency energy (mean squared difference of horizontally
    and vertically neighbouring pixels) of uint8 frames (..., H, W, 3), on [0, 1]."""
    x = np.asarray(frames, dtype=np.float64) / 255.0
    x = x.reshape(-1, *x.shape[-3:])  # (frames, H, W, 3)
    variance = x.reshape(len(x), -1).var(axis=1).mean()
    hf = 0.5 * (np.square(np.diff(x, axis=1)).mean() + np.square(np.diff(x, axis=2)).mean())
    return {"variance": float(variance), "high_freq": float(hf)}


def bounded_error(mse: np.ndarray, unrelated: np.ndarray, stats: dict | None = None) -> dict:
    """The no-blow-up criteria (module docstring) on per-step MSE curves (L,) of the model and of an
    unrelated real frame, and — given `stats` {"generated", "recorded"} of `frame_statistics` over the
    last quarter — the no-collapse criterion."""
    mse, unrelated = np.asarray(mse, dtype=np.float64), np.asarray(unrelated, dtype=np.float64)
    q = max(len(mse) // 4, 1)
    last, second, unrel = float(mse[-q:].mean()), float(mse[q:2 * q].mean()), float(unrelated[-q:].mean())
    finite = bool(np.isfinite(mse).all())
    bounded = finite and last <= UNRELATED_FACTOR * unrel and last <= PLATEAU_FACTOR * second
    out = {"frames": len(mse), "mse_by_step": mse.tolist(), "unrelated_mse_by_step": unrelated.tolist(),
           "mse_last_quarter": last, "mse_second_quarter": second, "unrelated_mse_last_quarter": unrel,
           "finite": finite, "criteria": {"unrelated_factor": UNRELATED_FACTOR, "plateau_factor": PLATEAU_FACTOR,
                                          "collapse_factor": COLLAPSE_FACTOR}}
    if stats is not None:
        g, r = stats["generated"], stats["recorded"]
        ratios = {k: g[k] / r[k] if r[k] > 0 else float("inf") for k in ("variance", "high_freq")}
        out["frame_statistics"] = {**stats, "ratio": ratios}
        out["collapsed"] = bool(min(ratios.values()) < COLLAPSE_FACTOR)
        bounded = bounded and not out["collapsed"]
    out["bounded"] = bool(bounded)
    return out


def evaluate_dynamics(cfg: Config, tokenizer_dir: Path | None = None, dynamics_dir: Path | None = None,
                      latents_dir: Path | None = None, data_dir: Path | None = None, out: Path | None = None,
                      windows: int = 128, context: int = 8, horizon: int = 16, long_windows: int = 8,
                      long_frames: int = 128, batch: int = 16) -> dict:
    """Both checks (module docstring); writes `<out>/rollouts.{json,md}` and returns the record."""
    from dreamer4.data.episodes import Dataset
    from dreamer4.experiments.measure import load_dynamics
    from dreamer4.train.encode import load_tokenizer
    from dreamer4.train.loop import resolve_device

    runs = cfg.path(cfg.runs_dir)
    tokenizer_dir = Path(tokenizer_dir or runs / "tokenizer")
    dynamics_dir = Path(dynamics_dir or runs / "dynamics")
    latents_dir = Path(latents_dir or runs / "latents")
    data_dir = Path(data_dir or cfg.path(cfg.data_dir))
    out = Path(out or Path("results") / "dynamics" / cfg.profile)
    if context > cfg.dynamics.transformer.context - 1:
        raise ConfigError(f"context={context} must be ≤ dynamics.transformer.context − 1 = "
                          f"{cfg.dynamics.transformer.context - 1}")
    if cfg.train.threads is not None:
        torch.set_num_threads(cfg.train.threads)
    device = resolve_device(cfg.train.device)
    tok, tok_info = load_tokenizer(tokenizer_dir, cfg, device)
    model = load_dynamics(cfg, dynamics_dir, device)
    ds = Dataset.open(data_dir)
    domain = [cfg.env.domain]
    t0 = time.perf_counter()
    cont_win = holdout_windows(ds, latents_dir, domain, windows, context, horizon)
    cont, cont_gen = continuation_check(model, tok, cfg, cont_win, batch)
    long_win = holdout_windows(ds, latents_dir, domain, long_windows, context, long_frames)
    long, long_gen = long_rollout_check(model, tok, cfg, long_win, batch)
    ckpt = dynamics_dir / "checkpoints" / "last.pt"
    dyn_results = dynamics_dir / "results.json"
    import json

    trained = json.loads(dyn_results.read_text()) if dyn_results.is_file() else {}
    record = {**run_record(cfg, tokenizer=tok_info, dynamics={"run_dir": str(dynamics_dir),
                                                              "checkpoint_sha256": _sha256(ckpt)}),
              "dynamics_training": {k: trained.get(k) for k in ("steps", "train_time_s", "train_step_s", "params")},
              "sampling_steps": cfg.sampling.steps, "context_signal": cfg.sampling.context_signal,
              "continuation": cont, "long_rollout": long, "eval_s": time.perf_counter() - t0}
    atomic_write_json(out / "rollouts.json", record)
    atomic_write_text(out / "rollouts.md", render(record))
    pick = np.linspace(0, len(cont_win.ids) - 1, min(STRIP_WINDOWS, len(cont_win.ids))).round().astype(int)
    atomic_write_bytes(out / "openl.png", strip_png(cont_win.image[pick, context - 1:], cont_gen[pick]))
    every = max(long_frames // 16, 1)
    atomic_write_bytes(out / "long.png", strip_png(long_win.image[:1, context - 1::every],
                                                   long_gen[:1, every - 1::every]))
    return record


STRIP_WINDOWS = 4  # open-loop strip: windows spread evenly over the continuation windows
STRIP_SCALE = 2  # nearest-neighbour upscaling of every frame in the strips


def strip_png(recorded: np.ndarray, generated: np.ndarray) -> bytes:
    """PNG of a frame strip: per window a recorded row (the last context frame, then the recorded frames)
    above a generated row (a blank cell under the context frame, then the generated frames).
    recorded (N, 1 + L, h, w, 3), generated (N, L, h, w, 3) uint8."""
    import io

    from PIL import Image

    n, cells, h, w, _ = recorded.shape
    blank = np.full((n, 1, h, w, 3), 255, np.uint8)
    rows = np.stack([recorded, np.concatenate([blank, generated[:, :cells - 1]], axis=1)], axis=1)  # (N, 2, C, h, w, 3)
    grid = rows.transpose(0, 1, 3, 2, 4, 5).reshape(n * 2 * h, cells * w, 3)
    grid = grid.repeat(STRIP_SCALE, axis=0).repeat(STRIP_SCALE, axis=1)
    buf = io.BytesIO()
    Image.fromarray(grid).save(buf, format="PNG")
    return buf.getvalue()


def render(r: dict) -> str:
    c, lr = r["continuation"], r["long_rollout"]
    tr = r.get("dynamics_training") or {}
    m, cp, ce = c["model"], c["copy_last_frame"], c["tokenizer_ceiling"]
    mse, unrel = np.asarray(lr["mse_by_step"]), np.asarray(lr["unrelated_mse_by_step"])
    marks = sorted({0, 15, 31, 63, 95, len(mse) - 1} & set(range(len(mse))))
    lines = [
        f"# Dynamics on holdout ({r['config']['profile']} profile)",
        "",
        f"Config hash `{r['config_hash']}`, commit `{r['provenance'].get('git_commit')}`; dynamics trained "
        f"{tr.get('steps')} steps in {(tr.get('train_time_s') or 0) / 60:.1f} min"
        f"{' with the context skip' if r['config']['dynamics'].get('context_skip') else ''}; "
        + ("mean prediction (one pass at τ = 0, d_min: E[z | context, action], not a sample)"
           if r["config"]["sampling"].get("mean") else f"K = {r['sampling_steps']} sampling steps")
        + f", context signal {r['context_signal']}. Evaluation took {r['eval_s']:.0f} s.",
        "",
        f"## {c['horizon']}-frame continuations ({c['windows']} holdout windows, {c['context']} context frames, "
        + ("recorded actions)" if c.get("actions", True) else "no actions: the model never saw a label)"),
        "",
        "| frames | PSNR (dB) | SSIM |",
        "|---|---|---|",
        f"| model | {m['psnr']:.2f} | {m['ssim']:.3f} |",
        f"| copy last context frame | {cp['psnr']:.2f} | {cp['ssim']:.3f} |",
        f"| tokenizer ceiling (true latents decoded) | {ce['psnr']:.2f} | {ce['ssim']:.3f} |",
        "",
        f"Model − copy: {c['psnr_gain_db']:+.2f} dB (95% bootstrap CI over windows "
        f"[{c['psnr_gain_ci95'][0]:+.2f}, {c['psnr_gain_ci95'][1]:+.2f}]); model better on "
        f"{c['windows_model_better']}/{c['windows']} windows → "
        f"**{'beats' if c['beats_copy_last_frame'] else 'does not beat'} copy-last-frame**.",
        "",
        *([f"Post-hoc: median gain {ph['psnr_gain_median_db']:+.2f} dB; in {ph['windows_copy_exact']} windows a "
           f"copied frame is pixel-identical to the recorded one (PSNR capped at 100 dB); without them "
           f"{ph['psnr_gain_db_without_exact']:+.2f} dB [{ph['psnr_gain_ci95_without_exact'][0]:+.2f}, "
           f"{ph['psnr_gain_ci95_without_exact'][1]:+.2f}].", ""] if (ph := c.get("post_hoc")) else []),
        "PSNR by generated step (model / copy): " + ", ".join(
            f"{t + 1}: {m['psnr_by_step'][t]:.1f}/{cp['psnr_by_step'][t]:.1f}"
            for t in sorted({0, 3, 7, c['horizon'] - 1} & set(range(c['horizon'])))),
        "",
        f"## {lr['frames']}-frame rollouts ({lr['windows']} windows, {lr['context']} context frames)",
        "",
        "| step | " + " | ".join(str(t + 1) for t in marks) + " |",
        "|---|" + "---|" * len(marks),
        "| pixel MSE, model vs recorded | " + " | ".join(f"{mse[t]:.4f}" for t in marks) + " |",
        "| pixel MSE, unrelated real frame | " + " | ".join(f"{unrel[t]:.4f}" for t in marks) + " |",
        "",
        f"Last quarter {lr['mse_last_quarter']:.4f} vs unrelated {lr['unrelated_mse_last_quarter']:.4f} "
        f"(limit ×{lr['criteria']['unrelated_factor']}) and vs second quarter {lr['mse_second_quarter']:.4f} "
        f"(limit ×{lr['criteria']['plateau_factor']}); mean pixel {lr['pixel_mean_last_quarter']:.3f} "
        f"(recorded {lr['pixel_mean_truth']:.3f}) → **{'bounded' if lr['bounded'] else 'NOT bounded'}**.",
        "",
    ]
    if "frame_statistics" in lr:
        ratio = lr["frame_statistics"]["ratio"]
        lines[-1:-1] = ["", f"No collapse: last-quarter per-frame variance ×{ratio['variance']:.2f} and high-frequency "
                            f"energy ×{ratio['high_freq']:.2f} of the recorded frames' (limit ≥ "
                            f"×{lr['criteria']['collapse_factor']}) → {'collapsed' if lr['collapsed'] else 'not collapsed'}."]
    return "\n".join(lines)
