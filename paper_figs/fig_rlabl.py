"""fig:rlabl — agent ablations: success rate and time to milestone for four milestones.

Input: `results/diamond/<profile>/` (`make table-diamond`), rows BC, WM+BC and Dreamer 4 (the
task-conditioned agents, as the paper's figure: BC from scratch, BC on the world model, and
imagination training on top), then our A/B rows where they were run (Dreamer 4 with c_t = 1, and
with the reward head on the paper's whole mixture, unweighted and importance-weighted). Output:
`<out>/<profile>/fig_rlabl.{png,pdf}`.

Top row: success rate (%), the mean over training seeds with its 95% t-interval (a single evaluation:
Wilson). Bottom row: env steps to the milestone, mean ± standard error over the successful episodes
of every seed; "n/a" where the success rate is below the
protocol's `min_success` (the paper omits those timings too). Our time unit is env steps (the
paper's is minutes). The paper's figure does not name its four items in the source; ours default
to four along the tool ladder (`--milestones` picks others).

    python -m paper_figs.fig_rlabl --profile small [--milestones crafting_table,...]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from paper_figs import common, style
from paper_figs.fig_rl import interval_note, protocol_note

ROWS = ("bc", "wm_bc", "dreamer4")
# drawn when present: Dreamer 4's colour, hatched
AB_ROWS = {"dreamer4_nocont": "//"}
MILESTONES = ("crafting_table", "wooden_pickaxe", "stone_pickaxe", "iron_pickaxe")


def load(results: str | Path = "results", profile: str = "small", milestones=MILESTONES) -> dict:
    from dreamer4.experiments.diamond_spec import MAPPED, load_spec

    bad = [m for m in milestones if m not in MAPPED]
    if bad:
        raise ValueError(f"milestones {bad} have no Crafter counterpart; choose from {', '.join(MAPPED)}")
    spec, records = common.diamond_records(profile, results, need=ROWS)
    rows = [r for r in spec.rows if r.id in ROWS or (r.id in AB_ROWS and r.id in records)]
    return {"profile": profile, "rows": rows, "records": records, "milestones": list(milestones),
            "protocol": records[rows[0].id]["protocol"]}


def _look(row_id: str) -> dict:
    if row_id in AB_ROWS:
        return {"color": "white", "edgecolor": style.color("dreamer4"), "hatch": AB_ROWS[row_id], "linewidth": 0.6}
    return {"color": style.color(row_id)}


def plot(data: dict):
    import matplotlib.pyplot as plt

    from dreamer4.experiments.diamond_spec import PAPER_NAMES

    style.apply()
    ms, rows = data["milestones"], data["rows"]
    fig, axes = plt.subplots(2, len(ms), figsize=(style.TEXT_WIDTH, 3.1), sharey="row")
    x = np.arange(len(rows))
    for i, m in enumerate(ms):
        top, bottom = axes[0, i], axes[1, i]
        for j, r in enumerate(rows):
            s = data["records"][r.id]["milestones"][m]
            v, (lo, hi) = 100 * s["success"], s["ci95"]
            look = _look(r.id)
            top.bar(j, v, 0.75, label=r.name, yerr=[[v - 100 * lo], [100 * hi - v]],
                    error_kw={"elinewidth": 0.6, "capsize": 1.5}, **look)
            if s["mean_steps"] is None:
                bottom.text(j, 0, "n/a", ha="center", va="bottom", fontsize=6, color="0.35")
                continue
            se = s["std_steps"] / math.sqrt(s["episodes"])
            bottom.bar(j, s["mean_steps"], 0.75, yerr=se, error_kw={"elinewidth": 0.6, "capsize": 1.5}, **look)
        top.set_title(PAPER_NAMES[m])
        for a in (top, bottom):
            a.set_xticks(x, [])
            a.set_xlim(-0.6, len(rows) - 0.4)
            a.grid(axis="x", visible=False)
            a.tick_params(axis="x", length=0)
    axes[0, 0].set_ylim(0, 105)  # the rows share y: set once, after every bar is drawn
    axes[1, 0].autoscale_view()
    axes[1, 0].set_ylim(bottom=0)
    axes[0, 0].set_ylabel("Success rate (%)")
    axes[1, 0].set_ylabel("Env steps to milestone")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(rows))
    min_success = 100 * data["protocol"]["min_success"]
    fig.text(0.5, -0.01, protocol_note(data) + f"; success: {interval_note(data)}; time: mean ± s.e. over "
             f"successful episodes, n/a below {min_success:g}% success", ha="center", va="top", fontsize=6,
             color="0.35")
    fig.tight_layout(h_pad=0.6, w_pad=0.4)
    return fig


def main(argv=None) -> int:
    def configure(p):
        p.add_argument("--milestones", default=",".join(MILESTONES), help="four comma-separated milestone names")

    def run(args):
        data = load(args.results, args.profile, [m for m in args.milestones.split(",") if m])
        return style.save(plot(data), common.out_dir(args), "fig_rlabl")

    return common.cli(run, __doc__, argv, configure, overrides=False)


if __name__ == "__main__":
    sys.exit(main())
