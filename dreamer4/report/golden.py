"""The golden recipe over its seeds and controls (`dreamer4 golden table`): from the result files of
`dreamer4 golden train` only — it imports nothing that produced them.

Reads `<root>/dynamics/<profile>/golden/seed<S>[-<control>]/<domain>-<mode>/rollouts.json` and writes
`seeds.md` and `seeds.json` beside them:

- per domain × sampler: each seed's 16-step PSNR gain over copy-last-frame with its paired-bootstrap
  interval over the holdout windows (as `eval dynamics` stored it), then the mean over seeds with a
  t-interval over seeds (seed noise; `experiments.results.mean_interval`), so that the recipe is
  reported over its seeds, not by its best one;
- per domain × sampler × seed: the 128-frame rollouts' last-quarter error as a multiple of an unrelated real
  frame's (bounded at ≤ ×1.25) and their per-frame pixel variance and high-frequency energy as multiples of
  the recorded frames' (issue 18's no-collapse band: 0.7–1.3×);
- per control of a seed: the model minus its control on the same windows and generation noise (their
  copy-last-frame scores must agree window for window, else the records are not paired and it is an
  error), the mean per-window PSNR difference over the 16 steps with its paired-bootstrap interval.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from dreamer4.errors import ConfigError
from dreamer4.experiments.results import bootstrap_mean, mean_interval
from dreamer4.io import atomic_write_json, atomic_write_text

RUN = re.compile(r"^seed(\d+)(?:-(\w+))?$")
NO_COLLAPSE_BAND = (0.7, 1.3)  # issue 18's goal for variance and high-frequency energy vs the data's


def golden_dir(root: str | Path, profile: str) -> Path:
    return Path(root) / "dynamics" / profile / "golden"


def load_runs(root: str | Path, profile: str) -> dict[tuple[int, str | None], dict[str, dict]]:
    """{(seed, control or None): {"<domain>-<mode>": rollouts record}} of every scored run."""
    runs: dict[tuple[int, str | None], dict[str, dict]] = {}
    base = golden_dir(root, profile)
    for run in sorted(base.iterdir()) if base.is_dir() else ():
        m = RUN.match(run.name)
        if not m:
            continue
        records = {}
        for path in sorted(run.glob("*/rollouts.json")):
            try:
                records[path.parent.name] = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise ConfigError(f"{path}: not a readable rollouts record ({e})") from None
        if records:
            runs[(int(m.group(1)), m.group(2))] = records
    return runs


def _per_window(record: dict, key: str) -> np.ndarray:
    return np.asarray(record["continuation"][key]["psnr_per_window"], dtype=float)


def control_gap(model: dict, control: dict, seed: int, where: str) -> dict:
    """Model − control, per window, mean over the horizon; paired over the same windows and noise."""
    if not np.array_equal(_per_window(model, "copy_last_frame"), _per_window(control, "copy_last_frame")):
        raise ConfigError(f"{where}: the model and its control were scored on different windows "
                          f"(copy-last-frame PSNR differs); re-run both with the recipe's protocol")
    gap = _per_window(model, "model") - _per_window(control, "model")
    mean, ci = bootstrap_mean(gap, seed)
    return {"gap_db": mean, "ci95": ci, "windows": int(gap.size), "windows_model_better": int((gap > 0).sum()),
            "model_psnr": model["continuation"]["model"]["psnr"], "control_psnr": control["continuation"]["model"]["psnr"]}


def summarize(runs: dict[tuple[int, str | None], dict[str, dict]]) -> dict:
    seeds = sorted(s for s, c in runs if c is None)
    keys = sorted({k for (s, c), recs in runs.items() if c is None for k in recs})
    table = {}
    for key in keys:
        per_seed = {s: runs[(s, None)][key]["continuation"] for s in seeds if key in runs[(s, None)]}
        gains = [c["psnr_gain_db"] for c in per_seed.values()]
        mean, half = mean_interval(gains)
        table[key] = {"seeds": list(per_seed), "psnr": [c["model"]["psnr"] for c in per_seed.values()],
                      "copy_psnr": [c["copy_last_frame"]["psnr"] for c in per_seed.values()],
                      "gain_db": gains, "gain_ci95_windows": [c["psnr_gain_ci95"] for c in per_seed.values()],
                      "gain_mean_db": mean, "gain_ci95_seeds": None if half is None else [mean - half, mean + half]}
    rollouts = {key: {s: long_rollout(runs[(s, None)][key]) for s in seeds if key in runs[(s, None)]} for key in keys}
    controls = {}
    for (seed, control), recs in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
        if control is None or (seed, None) not in runs:
            continue
        for key, rec in recs.items():
            if key in runs[(seed, None)]:
                controls[f"seed{seed}-{control}/{key}"] = control_gap(runs[(seed, None)][key], rec, seed,
                                                                     f"seed{seed}-{control}/{key}")
    return {"seeds": seeds, "table": table, "rollouts": rollouts, "controls": controls}


def long_rollout(record: dict) -> dict:
    """The 128-frame rollouts of one record: error and frame statistics as multiples of their references."""
    lr = record["long_rollout"]
    ratio = lr["frame_statistics"]["ratio"]
    lo, hi = NO_COLLAPSE_BAND
    unrelated = lr["unrelated_mse_last_quarter"]  # 0 with one window (its "unrelated" frame is itself)
    return {"error_x_unrelated": lr["mse_last_quarter"] / unrelated if unrelated > 0 else float("inf"),
            "bounded": lr["bounded"],
            "variance_x": ratio["variance"], "high_freq_x": ratio["high_freq"],
            "in_band": all(lo <= ratio[k] <= hi for k in ("variance", "high_freq"))}


def _ci(ci) -> str:
    return "—" if ci is None else f"[{ci[0]:+.2f}, {ci[1]:+.2f}]"


def render(summary: dict, profile: str) -> str:
    seeds = summary["seeds"]
    lines = [f"# The golden recipe over its seeds ({profile} profile)", "",
             f"Seeds {', '.join(map(str, seeds))} (S = {len(seeds)}). Gain = model − copy-last-frame, mean 16-step "
             "PSNR (dB) on the recipe's holdout windows; per seed with its 95% paired-bootstrap interval over "
             "windows, then the mean over seeds with a 95% t-interval over seeds (seed noise).", "",
             "| domain, sampler | " + " | ".join(f"seed {s}: gain [95% CI]" for s in seeds)
             + " | mean over seeds [95% t-interval] |", "|---|" + "---|" * (len(seeds) + 1)]
    for key, row in summary["table"].items():
        cells = {s: f"{g:+.2f} {_ci(ci)}" for s, g, ci in zip(row["seeds"], row["gain_db"], row["gain_ci95_windows"])}
        lines.append(f"| {key} | " + " | ".join(cells.get(s, "—") for s in seeds)
                     + f" | {row['gain_mean_db']:+.2f} {_ci(row['gain_ci95_seeds'])} |")
    if summary.get("rollouts"):
        lines += ["", f"128-frame rollouts (8 per domain and sampler; seeds {', '.join(map(str, seeds))}): last-quarter error × an unrelated real frame's "
                  "(bounded: ≤ ×1.25 and no collapse), per-frame pixel variance × and high-frequency energy × the "
                  f"recorded frames' (no-collapse band {NO_COLLAPSE_BAND[0]}–{NO_COLLAPSE_BAND[1]}×).", "",
                  "| domain, sampler | " + " | ".join(f"seed {s}: error / variance / HF" for s in seeds) + " |",
                  "|---|" + "---|" * len(seeds)]
        for key, per_seed in summary["rollouts"].items():
            cells = {s: f"×{r['error_x_unrelated']:.2f}{'' if r['bounded'] else ' (not bounded)'} / "
                        f"×{r['variance_x']:.2f} / ×{r['high_freq_x']:.2f}{'' if r['in_band'] else ' (outside band)'}"
                     for s, r in per_seed.items()}
            lines.append(f"| {key} | " + " | ".join(cells.get(s, "—") for s in seeds) + " |")
    if summary["controls"]:
        lines += ["", "Controls: model − control on the same windows and generation noise, mean 16-step PSNR per "
                  "window (dB), 95% paired-bootstrap interval over windows.", "",
                  "| control, domain, sampler | model | control | model − control [95% CI] | windows model better |",
                  "|---|---|---|---|---|"]
        for key, c in summary["controls"].items():
            lines.append(f"| {key} | {c['model_psnr']:.2f} | {c['control_psnr']:.2f} | {c['gap_db']:+.2f} "
                         f"{_ci(c['ci95'])} | {c['windows_model_better']} of {c['windows']} |")
    return "\n".join(lines) + "\n"


def write_table(root: str | Path, profile: str) -> Path:
    """`seeds.md` + `seeds.json` under the golden results of `root`; returns the markdown's path."""
    runs = load_runs(root, profile)
    if not any(c is None for _, c in runs):
        raise ConfigError(f"{golden_dir(root, profile)}: no scored golden seed (run `dreamer4 golden train`)")
    summary = summarize(runs)
    out = golden_dir(root, profile)
    atomic_write_json(out / "seeds.json", summary)
    atomic_write_text(out / "seeds.md", render(summary, profile))
    return out / "seeds.md"
