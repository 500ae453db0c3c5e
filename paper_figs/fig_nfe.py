"""fig:nfe — generation quality (FVD) versus sampling steps K, shortcut forcing against diffusion forcing.

Input: `results/nfe/<profile>/{shortcut_forcing,diffusion_forcing}.json`, written by
`dreamer4 cascade run --spec ablations/nfe.yaml` (each holds one FVD per K in `metrics.sweep`, with
its bootstrap spread and N). Output: `<out>/<profile>/fig_nfe.{png,pdf}`.

Drawn: one line per row, FVD ± its bootstrap spread (shaded); K on a log2 axis; a dotted line at
diffusion forcing's FVD at the largest K, the reference of the paper's caption ("shortcut forcing
with 4 steps approaches diffusion forcing with 64"). The paper's figure has no numbers in the
source, so there is no paper curve.

    python -m paper_figs.fig_nfe --profile small [--results results] [--out results/figures]
"""

from __future__ import annotations

import sys
from pathlib import Path

from paper_figs import common, style

ROWS = ("shortcut_forcing", "diffusion_forcing")


def load(results: str | Path = "results", profile: str = "small", overrides=()) -> dict:
    """{"profile", "key", "curves": {row id: {"name", "k", "fvd", "spread", "n"}}, "records"}."""
    spec, rows, records = common.cascade_records("nfe", profile, results, overrides, need=ROWS)
    curves = {}
    for row in rows:
        points = records[row.id]["metrics"]["sweep"]
        curves[row.id] = {"name": row.name, "k": [p["value"] for p in points], "fvd": [p["fvd"] for p in points],
                          "spread": [p.get("fvd_ci95") or 0.0 for p in points],  # 95% over seeds
                          "n": sorted({p["fvd_chunks"] for p in points})}
    return {"profile": profile, "key": spec.sweep.key, "curves": curves, "records": records}


def plot(data: dict):
    import matplotlib.pyplot as plt
    import numpy as np

    style.apply()
    fig, ax = plt.subplots(figsize=(style.COLUMN_WIDTH, 2.3))
    for rid, c in data["curves"].items():
        k, fvd, sd = (np.asarray(c[x], float) for x in ("k", "fvd", "spread"))
        ax.fill_between(k, fvd - sd, fvd + sd, color=style.color(rid), alpha=0.18, linewidth=0)
        ax.plot(k, fvd, marker="o", color=style.color(rid), label=c["name"])
    df = data["curves"].get("diffusion_forcing")
    if df:
        ax.axhline(df["fvd"][-1], color=style.color("diffusion_forcing"), linestyle=":", linewidth=0.9,
                   label=f"Diffusion forcing, K = {df['k'][-1]}")
    ks = sorted({k for c in data["curves"].values() for k in c["k"]})
    ax.set_xscale("log", base=2)
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.minorticks_off()
    ax.set_xlabel("Sampling steps K per frame")
    ns = sorted({n for c in data["curves"].values() for n in c["n"]})
    ax.set_ylabel("FVD (lower is better)")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.45)  # headroom: the legend sits above the curves
    n_text = f"N = {ns[0]}" if len(ns) == 1 else f"N = {ns[0]}–{ns[-1]}"
    legend = ax.legend(loc="upper right", title=f"{n_text} 16-frame chunks, profile {data['profile']}; bands: 95% interval over seeds",
                       title_fontsize=6)
    legend.get_title().set_color("0.35")
    fig.tight_layout()
    return fig


def main(argv=None) -> int:
    def run(args):
        return style.save(plot(load(args.results, args.profile, args.overrides)), common.out_dir(args), "fig_nfe")

    return common.cli(run, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main())
