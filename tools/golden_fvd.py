"""Diagnostic (issue 18's FVD goal): FVD and KVD of a dynamics run's 16-frame continuations against the same
holdout windows' recorded frames, beside the tokenizer's ceiling (its decoding of the true latents) and
copy-last-frame (the last context frame held), per domain and sampler; I3D logits, fp32, one extractor. With
each row, the palette statistic of the same frames (`dreamer4.metrics.palette`: per step, the share of windows
whose frame's colour histogram is nearest a real frame of its own domain; references: 128 training windows
per domain, every third frame).
Usage: .venv/bin/python tools/golden_fvd.py RUN_DIR OUT.json [key=value ...] with the environment variables
TOKENIZER, LATENTS, DATA (as tools/dynamics_step1_by_action.py) and DOMAINS (default "overworld nether").
The windows (128 per domain, 8 context frames), batch and generation seed (`seed`) are `evaluate_dynamics`'s, so
the PSNR printed beside each row reproduces the card's (a check that these are the scored frames). N = 128 clips per set against 400-dim features: the covariance is
rank-deficient, so FVD here is comparable only between rows of this table (same N, same windows)."""
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from dreamer4.config_load import load_config
from dreamer4.data.episodes import Dataset
from dreamer4.experiments.measure import load_dynamics
from dreamer4.experiments.windows import ceiling_pixels, generate_pixels, holdout_windows
from dreamer4.io import atomic_write_json
from dreamer4.metrics.fvd import I3DFeatures, FVDStats, fvd_from_stats, kvd
from dreamer4.metrics.image import psnr
from dreamer4.metrics.palette import BINS, palette_kept, references
from dreamer4.records import provenance
from dreamer4.train.encode import load_tokenizer

SAMPLERS = {"sampled": ["sampling.steps=4"],
            "mean": ["sampling.mean=true", "sampling.steps=1", "sampling.context_signal=0.984375"]}
torch.set_num_threads(int(os.environ.get("THREADS", "2")))
run, out_path, over = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]
ds = Dataset.open(Path(os.environ["DATA"]))
i3d = I3DFeatures(batch_size=4)
t0, rows = time.perf_counter(), {}
windows = {d: holdout_windows(ds, os.environ["LATENTS"], [d], 128, 8, 16)
           for d in os.environ.get("DOMAINS", "overworld nether").split()}
refs = references({d: holdout_windows(ds, os.environ["LATENTS"], [d], 128, 8, 16, split="train").image[:, ::3]
                   for d in windows})
for domain, win in windows.items():
    truth = win.image[:, 8:]
    rows[f"{domain}-truth"] = {"palette": palette_kept(truth, domain, refs)}
    cfg = load_config("small", overrides=over)
    tok, _ = load_tokenizer(Path(os.environ["TOKENIZER"]), cfg, torch.device("cpu"))
    clips = {"ceiling": ceiling_pixels(tok, win, batch=16), "copy": np.repeat(win.image[:, 7:8], 16, axis=1)}
    for name, extra in SAMPLERS.items():
        cfg = load_config("small", overrides=[*over, *extra])
        model = load_dynamics(cfg, run, torch.device("cpu"))
        clips[name] = generate_pixels(model, tok, cfg, win, batch=16, seed=cfg.seed)
    ref = i3d(truth)
    for name in ("sampled", "mean", "ceiling", "copy"):
        f = i3d(clips[name])
        row = rows[f"{domain}-{name}"] = {
            "fvd": fvd_from_stats(FVDStats.from_features(f, i3d.extractor_id),
                                  FVDStats.from_features(ref, i3d.extractor_id)).fvd,
            "kvd": kvd(f, ref), "n": len(f), "psnr": float(psnr(clips[name], truth, cap_db=100.0).mean()),
            "palette": palette_kept(clips[name], domain, refs)}
        print(f"{domain:9s} {name:8s} FVD {row['fvd']:8.1f}  KVD {row['kvd']:8.3f}  PSNR {row['psnr']:.2f}"
              f"  palette min share {row['palette']['min_share']:.3f}"
              f"  (N = {row['n']}, {time.perf_counter() - t0:.0f}s)", flush=True)
record = {"run": str(run), "overrides": over, "samplers": SAMPLERS, "extractor": i3d.extractor_id,
          "windows": {"per_domain": 128, "context": 8, "horizon": 16, "seed": 0}, "rows": rows,
          "palette": {"bins": BINS, "references": "every domain's 128 training windows, every third frame"},
          "eval_s": time.perf_counter() - t0, "provenance": provenance()}
atomic_write_json(out_path, record)
print(f"→ {out_path}")
