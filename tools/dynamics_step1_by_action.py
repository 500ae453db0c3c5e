"""Diagnostic (docs/dynamics.md "Quality"): step-1 PSNR of a dynamics run on 96 holdout windows, with the
recorded vs a shuffled action, split by the recorded action (noop / move / other) and by whether the frame
changed, beside copy-last-frame and the tokenizer's ceiling (its decoding of the true latent: the best any
dynamics model can score, so model − ceiling is the dynamics' own error).
Usage: .venv/bin/python tools/dynamics_step1_by_action.py RUN_DIR [key=value ...] (e.g. runs/small/dynamics sampling.steps=1). Folders default to the small profile's (data/small,
runs/small); the environment variables TOKENIZER, LATENTS, DATA and DOMAIN point it elsewhere (the golden
model: TOKENIZER=runs/small/golden/tokenizer LATENTS=runs/small/golden/latents DATA=data/small-golden)."""
import os
import sys

import numpy as np
import torch
from pathlib import Path
from dreamer4.config_load import load_config
from dreamer4.data.episodes import Dataset
from dreamer4.experiments.windows import ceiling_pixels, generate_pixels, holdout_windows
from dreamer4.experiments.measure import load_dynamics
from dreamer4.train.encode import load_tokenizer
from dreamer4.metrics.image import psnr
torch.set_num_threads(1)
run = sys.argv[1]; over = sys.argv[2:]
cfg = load_config("small", overrides=over)
tok, _ = load_tokenizer(Path(os.environ.get("TOKENIZER", "runs/small/tokenizer")), cfg, torch.device("cpu"))
model = load_dynamics(cfg, Path(run), torch.device("cpu"))
ds = Dataset.open(Path(os.environ.get("DATA", "data/small")))
win = holdout_windows(ds, os.environ.get("LATENTS", "runs/small/latents"), [os.environ.get("DOMAIN", "overworld")], 96, 8, 1)
truth = win.image[:, 8:]
copy = win.image[:, 7:8]
gen = generate_pixels(model, tok, cfg, win, batch=16, seed=0)
a = win.action[:, 8]
perm = np.random.default_rng(0).permutation(len(a))
import copy as cp
win2 = cp.copy(win); win2.action = win.action.copy(); win2.action[:, 8] = a[perm]
gen2 = generate_pixels(model, tok, cfg, win2, batch=16, seed=0)
ceil = ceiling_pixels(tok, win, batch=16)
pm, pc, ps = psnr(gen, truth)[:, 0], psnr(copy, truth, cap_db=100.0)[:, 0], psnr(gen2, truth)[:, 0]
pt = psnr(ceil, truth, cap_db=100.0)[:, 0]
changed = (np.abs(truth.astype(int) - copy.astype(int)).mean(axis=(1,2,3,4)) > 1)
for name, sel in [("all", slice(None)), ("noop", a == 0), ("move", (a >= 1) & (a <= 4)), ("other", a > 4), ("frame changed", changed), ("unchanged", ~changed)]:
    print(f"{name:14s} n={int(np.sum(np.ones_like(a)[sel])):3d} model {pm[sel].mean():.2f} shuffled-actions {ps[sel].mean():.2f} copy {np.minimum(pc[sel],60).mean():.2f} ceiling {np.minimum(pt[sel],60).mean():.2f}")
