"""Diagnostic (docs/dynamics.md "Beating copy-last-frame"): percentile-bootstrap intervals of the mean PSNR
gain over copy-last-frame at a chosen level, from the per-window PSNRs of `eval dynamics` result files —
e.g. Bonferroni over n configurations scored on the same windows: level 1 − 0.05 / n.
Usage: python tools/gain_ci.py [--level 0.99167] rollouts.json [...]"""
import argparse
import json

import numpy as np

p = argparse.ArgumentParser()
p.add_argument("files", nargs="+")
p.add_argument("--level", type=float, default=1 - 0.05 / 6)
p.add_argument("--resamples", type=int, default=20000)
args = p.parse_args()
for path in args.files:
    c = json.load(open(path))["continuation"]
    gap = np.array(c["model"]["psnr_per_window"]) - np.array(c["copy_last_frame"]["psnr_per_window"])
    means = gap[np.random.default_rng(0).integers(0, len(gap), (args.resamples, len(gap)))].mean(axis=1)
    lo, hi = np.percentile(means, [50 * (1 - args.level), 100 - 50 * (1 - args.level)])
    print(f"{path}: mean gain {gap.mean():+.2f} dB, {100 * args.level:.2f}% interval [{lo:+.2f}, {hi:+.2f}]")
