"""fig:rl — success rate per milestone for every agent of the offline diamond challenge.

Input: `results/diamond/<profile>/` (the per-row JSON and `success.csv` of `make table-diamond`,
`dreamer4.experiments.diamond`); every row of `ablations/diamond.yaml` must be in it. Output:
`<out>/<profile>/fig_rl.{png,pdf}`.

Drawn: for each milestone with a Crafter counterpart (planks, stick and iron ingot have none), one
bar per learned agent of the paper's columns (success = reached at least once in the episode; the
mean over training seeds with its 95% t-interval over the seeds, or the 95% Wilson interval of a
single evaluation; our A/B rows are in fig:rlabl), and the two reference rows as horizontal marks
across the group: the scripted
contractor that recorded the dataset (an upper reference: it plans over the world state) and
uniform random actions. Ours only: the paper's Minecraft numbers are not on this scale (they are
in the diamond notebook's tables).

    python -m paper_figs.fig_rl --profile small [--results results] [--out results/figures]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from paper_figs import common, style

REFERENCES = ("contractor", "random")


def load(results: str | Path = "results", profile: str = "small", rows: tuple[str, ...] | None = None) -> dict:
    """{"profile", "rows": [diamond_spec.Row], "records", "milestones": [mapped milestone names], "protocol"}."""
    from dreamer4.envs.tasks import MILESTONES
    from dreamer4.experiments.diamond_spec import load_spec

    spec_rows = [r for r in load_spec().rows if (r.paper or r.id in REFERENCES) and (rows is None or r.id in rows)]
    spec, records = common.diamond_records(profile, results, need=[r.id for r in spec_rows])
    first = records[spec_rows[0].id]
    return {"profile": profile, "rows": spec_rows, "records": records,
            "milestones": [m.name for m in MILESTONES if m.mapped], "protocol": first["protocol"]}


def protocol_note(data: dict) -> str:
    p = data["protocol"]
    return (f"Crafter ({p['domain']}), {p['episodes']} episodes of ≤ {p['steps']} env steps on unseen worlds, "
            f"profile {data['profile']}")


def interval_note(data: dict) -> str:
    """What the error bars are: a t-interval over training seeds, or Wilson over one evaluation's episodes."""
    seeds = sorted({len(data["records"][r.id].get("seeds", [0])) for r in data["rows"] if r.id not in REFERENCES})
    if seeds and min(seeds) > 1:
        return f"95% t-intervals over {'/'.join(map(str, seeds))} training seeds"
    return "95% intervals (t over seeds where a row has several, else Wilson over episodes)"


def plot(data: dict):
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from dreamer4.experiments.diamond_spec import PAPER_NAMES

    style.apply()
    agents = [r for r in data["rows"] if r.id not in REFERENCES]
    refs = [r for r in data["rows"] if r.id in REFERENCES]
    ms = data["milestones"]
    fig, ax = plt.subplots(figsize=(style.TEXT_WIDTH, 2.5))
    x = np.arange(len(ms))
    width = 0.8 / max(len(agents), 1)
    for j, r in enumerate(agents):
        rec = data["records"][r.id]["milestones"]
        v = np.array([100 * rec[m]["success"] for m in ms])
        lo = np.array([100 * rec[m]["ci95"][0] for m in ms])
        hi = np.array([100 * rec[m]["ci95"][1] for m in ms])
        ax.bar(x - 0.4 + (j + 0.5) * width, v, width * 0.92, color=style.color(r.id), label=r.name,
               yerr=[v - lo, hi - v], error_kw={"elinewidth": 0.6, "capsize": 1, "ecolor": "0.25"})
    handles = []
    for r in refs:
        rec = data["records"][r.id]["milestones"]
        ls = "-" if r.id == "contractor" else "--"
        for i, m in enumerate(ms):
            ax.hlines(100 * rec[m]["success"], i - 0.45, i + 0.45, color=style.color(r.id), linewidth=1.0,
                      linestyle=ls, zorder=3)
        handles.append(Line2D([], [], color=style.color(r.id), linestyle=ls, linewidth=1.0,
                              label=f"{r.name} (reference)"))
    ax.set_xticks(x, [PAPER_NAMES[m] for m in ms], rotation=25, ha="right")
    ax.set_xlim(-0.55, len(ms) - 0.45)
    ax.set_ylim(0, 105)
    ax.set_ylabel("Success rate (%)")
    ax.grid(axis="x", visible=False)
    bars, names = ax.get_legend_handles_labels()
    ax.legend(bars + handles, names + [h.get_label() for h in handles], loc="lower center",
              bbox_to_anchor=(0.5, 1.0), ncol=min(len(names) + len(handles), 7), handlelength=1.2)
    fig.tight_layout()
    fig.text(0.99, 0.0, protocol_note(data) + "; error bars: " + interval_note(data), ha="right", va="top",
             fontsize=6, color="0.35")
    return fig


def main(argv=None) -> int:
    def run(args):
        return style.save(plot(load(args.results, args.profile)), common.out_dir(args), "fig_rl")

    return common.cli(run, __doc__, argv, overrides=False)


if __name__ == "__main__":
    sys.exit(main())
