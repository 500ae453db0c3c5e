"""Diagnostic (docs/dynamics.md "Quality"): latent MSE of a dynamics run's τ = 0 mean prediction (d = d_min) of
the last frame of 96 holdout windows, at several context signal levels, with the recorded vs a shuffled
action, against copy-last-frame. Usage: .venv/bin/python tools/dynamics_tau0_latent.py RUN_DIR [key=value ...]"""
import sys

import torch
from pathlib import Path
from dreamer4.config_load import load_config
from dreamer4.data.episodes import Dataset
from dreamer4.experiments.windows import holdout_windows
from dreamer4.experiments.measure import load_dynamics
torch.set_num_threads(1)
run = sys.argv[1]; over = sys.argv[2:]
cfg = load_config("small", overrides=over)
model = load_dynamics(cfg, Path(run), torch.device("cpu"))
ds = Dataset.open(Path("data/small"))
win = holdout_windows(ds, "runs/small/latents", ["overworld"], 96, 8, 1)
z = torch.from_numpy(win.z); a = torch.from_numpy(win.action); m = torch.from_numpy(win.mask)
B, T = z.shape[:2]
g = torch.Generator().manual_seed(0)
noise = torch.randn(z.shape, generator=g)
copy = ((z[:, -1] - z[:, -2]) ** 2).mean().item()
print(f"latent var {z.var().item():.4f}  copy-last MSE {copy:.4f}")
with torch.no_grad():
    for ctx in (0.5, 0.75, 0.875, 0.984375):
        tau = torch.full((B, T), ctx); tau[:, -1] = 0.0
        d = torch.full((B, T), 1 / 64)
        zt = tau[..., None, None] * z + (1 - tau[..., None, None]) * noise
        pred = model(zt, tau, d, a, m).pred
        mse = ((pred[:, -1] - z[:, -1]) ** 2).mean().item()
        # shuffled actions for the target frame
        a2 = a.clone(); a2[:, -1] = a[torch.randperm(B, generator=g), -1]
        mse2 = ((model(zt, tau, d, a2, m).pred[:, -1] - z[:, -1]) ** 2).mean().item()
        print(f"context τ={ctx:.3f}: x̂(τ=0, d=1/64) MSE {mse:.4f}   shuffled action {mse2:.4f}")
