"""Diagnostic (issue 20, docs/agent.md): the world model's error on the states a policy visits.

Plays `--episodes` episodes on the diamond evaluation worlds twice — with the contractor (whose play the
dataset is) and with a learned row's agent — records each episode's frames and actions, encodes them with
the golden tokenizer, and scores the golden world model's open-loop continuation under the imagination
settings (`imagine.context` frames of context, `imagine.horizon` generated, the row's sampler) against
copy-last-frame, on `--windows` windows per source spread evenly over every valid window. If imagination
is much worse on the agent's states than on the contractor's, RL optimises a model of the wrong states.

Usage (from the repository root, after `dreamer4 diamond eval` trained the row):
    .venv/bin/python tools/policy_states_error.py --row dreamer4 --seed 0 [--episodes 16] [--windows 96]
        [--out results/diamond/small/policy_states/dreamer4-seed0.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dreamer4.experiments.diamond import checkpoint_path, learned_actor
from dreamer4.experiments.diamond_play import ContractorActor, fresh_worlds, play_chunk
from dreamer4.experiments.diamond_spec import load_spec, row_config, seeded, with_world_model
from dreamer4.experiments.windows import Windows, ceiling_pixels, generate_pixels, spread_starts
from dreamer4.io import atomic_write_json
from dreamer4.metrics.image import psnr
from dreamer4.records import code_version, run_record
from dreamer4.train.encode import encode_frames
from dreamer4.world_model import load_world_model


class Recorder:
    """Wraps an actor; keeps every living episode's frames and the action that produced each frame
    (the dataset's convention: action[0] is the reset's 0, masked)."""

    def __init__(self, actor):
        self.actor = actor

    def reset(self, envs, seeds, chunk):
        self.actor.reset(envs, seeds, chunk)
        self.frames = [[] for _ in envs]
        self.actions = [[0] for _ in envs]

    def act(self, envs, frames, tasks, alive):
        a = self.actor.act(envs, frames, tasks, alive)
        for i in np.flatnonzero(alive):
            self.frames[i].append(frames[i].copy())
            self.actions[i].append(int(a[i]))
        return a

    def episodes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(np.stack(f), np.array(a[:len(f)], np.int64)) for f, a in zip(self.frames, self.actions)]


def windows(episodes, tok, context: int, horizon: int, n: int, label: str) -> Windows:
    """`n` windows of context + horizon frames evenly spread over every valid window of the episodes."""
    T = context + horizon
    eps = [(i, img, act) for i, (img, act) in enumerate(episodes) if len(img) >= T]
    z = {i: encode_frames(tok, img) for i, img, _ in eps}  # whole episodes, causally (as the latent cache)
    out = {"ids": [], "z": [], "image": [], "action": [], "mask": []}
    for e, s in spread_starts([len(img) for _, img, _ in eps], T, n):
        i, img, act = eps[e]
        out["ids"].append(f"{label}:{i}@{s}")
        out["z"].append(z[i][s:s + T])
        out["image"].append(img[s:s + T])
        out["action"].append(act[s:s + T])
        out["mask"].append(np.arange(s, s + T) != 0)
    return Windows(context=context, horizon=horizon, domain=["overworld"] * len(out["ids"]), ids=out["ids"],
                   **{k: np.stack(out[k]) for k in ("z", "image", "action", "mask")})


def scores(model, tok, cfg, win: Windows) -> dict:
    """Per-window mean PSNR over the horizon: the model's continuation, copy-last-frame, and the
    tokenizer's ceiling (its decoding of the true latents: the best any dynamics model can score)."""
    gen = generate_pixels(model, tok, cfg, win, batch=16, seed=0)
    truth = win.image[:, win.context:]
    copy = np.repeat(win.image[:, win.context - 1:win.context], win.horizon, axis=1)
    return {name: psnr(pix, truth, cap_db=100.0).mean(1)
            for name, pix in (("model", gen), ("copy", copy), ("ceiling", ceiling_pixels(tok, win, batch=16)))}


def bootstrap(x: np.ndarray, y: np.ndarray | None = None, n: int = 2000, seed: int = 0) -> list[float]:
    """95% percentile interval of mean(x) (or of mean(x) − mean(y), resampled independently)."""
    rng = np.random.default_rng(seed)
    draws = x[rng.integers(0, len(x), (n, len(x)))].mean(1)
    if y is not None:
        draws = draws - y[rng.integers(0, len(y), (n, len(y)))].mean(1)
    return [float(v) for v in np.percentile(draws, [2.5, 97.5])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--row", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=300, help="env steps per episode (at most)")
    ap.add_argument("--windows", type=int, default=96)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    code_version()  # the commit this process starts from (cached), as the CLI does
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    spec = load_spec()
    wm = load_world_model("golden")
    row = spec.row(args.row)
    cfg = with_world_model(seeded(row_config(spec, row, "small"), args.seed), wm.cfg)
    root = cfg.path(cfg.runs_dir) / "world_models" / str(wm.cards["dynamics"]["sha256"])[:12]
    ckpt = checkpoint_path(cfg, row, root)
    if ckpt is None or not ckpt.is_file():
        print(f"policy_states_error: no checkpoint for row {args.row!r} seed {args.seed} at {ckpt}; "
              f"run `dreamer4 diamond eval --rows {args.row}` first", file=sys.stderr)
        return 2
    agent_actor, _ = learned_actor(cfg, ckpt, root / "tokenizer", torch.device("cpu"))
    seeds = [cfg.diamond.seed + i for i in range(args.episodes)]
    worlds = fresh_worlds(cfg, seeds)
    C, H = cfg.imagine.context, cfg.imagine.horizon
    result = {"row": args.row, "seed": args.seed, "episodes": args.episodes, "steps": args.steps,
              "context": C, "horizon": H, "sampler": {"steps": cfg.sampling.steps, "mean": cfg.sampling.mean},
              "world_model": wm.name, "sources": {}}
    per = {}
    for label, actor in (("contractor", ContractorActor(cfg)), (args.row, agent_actor)):
        rec = Recorder(actor)
        play_chunk(rec, worlds, seeds, args.steps)
        eps = rec.episodes()
        win = windows(eps, wm.tokenizer, C, H, args.windows, label)
        s = scores(wm.dynamics, wm.tokenizer, cfg, win)
        gain = s["model"] - s["copy"]
        per[label] = gain
        frames = np.concatenate([f for f, _ in eps])
        # Crafter's frames always differ a little (per-frame night grain): "still" = a mean change ≤ 1 level
        change = np.concatenate([np.abs(f[1:].astype(np.int16) - f[:-1]).mean(axis=(1, 2, 3)) for f, _ in eps])
        still = float(np.mean(change <= 1.0))
        actions = np.concatenate([a[1:] for _, a in eps])
        result["sources"][label] = {"windows": len(win.ids), "frames": int(len(frames)),
                                    "still_frame_share": still,
                                    "action_share": {"noop": float(np.mean(actions == 0)),
                                                     "move": float(np.mean((actions >= 1) & (actions <= 4))),
                                                     "other": float(np.mean(actions > 4))},
                                    "psnr": float(s["model"].mean()), "copy_psnr": float(s["copy"].mean()),
                                    "ceiling_psnr": float(s["ceiling"].mean()),
                                    "below_ceiling_db": float((s["ceiling"] - s["model"]).mean()),
                                    "gain_db": float(gain.mean()), "gain_ci95": bootstrap(gain),
                                    "gain_per_window": gain.tolist()}
        lo, hi = bootstrap(gain)
        print(f"{label:12s} windows {len(win.ids):3d}: model {s['model'].mean():.2f} dB, copy {s['copy'].mean():.2f}, "
              f"ceiling {s['ceiling'].mean():.2f}, gain {gain.mean():+.2f} [{lo:+.2f}, {hi:+.2f}]; still frames {still:.0%}, "
              f"noop {np.mean(actions == 0):.0%}")
    diff = per[args.row].mean() - per["contractor"].mean()
    result["gain_difference_db"] = float(diff)
    result["gain_difference_ci95"] = bootstrap(per[args.row], per["contractor"])
    result["wall_s"] = time.perf_counter() - t0
    lo, hi = result["gain_difference_ci95"]
    print(f"agent − contractor gain: {diff:+.2f} dB [{lo:+.2f}, {hi:+.2f}] ({result['wall_s']:.0f} s)")
    out = Path(args.out or f"results/diamond/small/policy_states/{args.row}-seed{args.seed}.json")
    record = run_record(cfg, agent=True)
    record.update(result)
    atomic_write_json(out, record)
    print(f"→ {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
