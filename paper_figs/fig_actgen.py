"""fig:actgen — action generalization: relative PSNR / SSIM versus the amount of labelled actions
(left), and overworld-only actions evaluated on the nether (right).

Input: `results/actgen/<profile>/<row>.json` for every row of `ablations/actgen.yaml`, written by
`make table-actgen` (`dreamer4.experiments.actgen`). Output: `<out>/<profile>/fig_actgen.{png,pdf}`.

The relative score is the table's: rel = (m − m_none)/(m_all − m_none) on the panel's windows,
with the paired-bootstrap percentile interval over windows (`actgen_report.relative_scores`, the
protocol's `bootstrap`, `level`, `seed`). rel is defined only where the gap m_all − m_none is
reproduced (its interval wholly above 0); where it is inconclusive or contradicted, our points are
left out and the panel gives the gap with its interval and verdict, as the table does. The paper's
values (those its text states; the figure's are not in the source) are hollow markers / hatched bars.

    python -m paper_figs.fig_actgen --profile small [--results results] [--out results/figures]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from paper_figs import common, style

METRICS = ("psnr", "ssim")
LABELS = {"psnr": "PSNR", "ssim": "SSIM"}
UNITS = {"psnr": " dB", "ssim": ""}


def _share(x: float) -> str:
    v = 100 * x
    return "0%" if v == 0 else f"{v:.0f}%" if v >= 10 else f"{v:.1f}%" if v >= 1 else f"{v:.2f}%"


def panel_scores(panel, records: dict, protocol: dict) -> dict:
    """{metric: actgen_report.relative_scores(...)} over the panel's rows and evaluation domains."""
    from dreamer4.experiments.actgen_report import per_window, relative_scores

    return {m: relative_scores({rid: per_window(records[rid], panel, m) for rid in panel.rows}, panel.zero,
                               panel.full, resamples=protocol["bootstrap"], level=protocol["level"],
                               seed=protocol["seed"])
            for m in METRICS}


def _defined(s: dict) -> bool:
    """rel is defined (plotted) only when the panel's gap is reproduced."""
    from dreamer4.report.claims import REPRODUCED

    return s["gap_verdict"] == REPRODUCED


def load(results: str | Path = "results", profile: str = "small", overrides=()) -> dict:
    """{"profile", "panels": [{"panel", "rows", "scores", "labels"}], "records", "protocol"}."""
    from dreamer4.experiments.actgen_spec import load_actgen_spec

    need = list(dict.fromkeys(rid for p in load_actgen_spec().panels for rid in p.rows))
    spec, rows, records, protocol, _ = common.actgen_records(profile, results, overrides, need=need)
    by_id = {r.id: r for r in rows}
    panels = []
    for panel in spec.panels:
        ids = {rid: [w for d in panel.eval_domains for w in records[rid]["metrics"]["domains"][d]["window_ids"]]
               for rid in panel.rows}
        bad = [rid for rid in panel.rows if ids[rid] != ids[panel.zero]]
        if bad:
            raise common.missing(f"results of rows {bad}", f"were evaluated on other windows than {panel.zero!r}",
                                 "actgen", profile)
        panels.append({"panel": panel, "rows": [by_id[rid] for rid in panel.rows],
                       "scores": panel_scores(panel, records, protocol),
                       "labels": {rid: records[rid]["metrics"]["labels"] for rid in panel.rows}})
    return {"profile": profile, "panels": panels, "records": records, "protocol": protocol}


def _undefined_note(scores: dict) -> str:
    lines = [f"{LABELS[m]}: gap {s['gap_verdict']} ({s['gap']:+.3g}{UNITS[m]} "
             f"[{s['gap_low']:+.3g}, {s['gap_high']:+.3g}]): rel. undefined"
             for m, s in scores.items() if not _defined(s)]
    return "\n".join(lines)


def plot(data: dict):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    style.apply()
    amount, extra = data["panels"][0], data["panels"][1]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(style.TEXT_WIDTH, 2.4), gridspec_kw={"width_ratios": [1.9, 1]})

    # left: relative score vs amount of labelled actions (categorical: the paper's hours)
    rows = amount["rows"]
    x = np.arange(len(rows))
    for j, m in enumerate(METRICS):
        s, col, dx = amount["scores"][m], style.color(m), (j - 0.5) * 0.12
        if _defined(s):
            rel = np.array([100 * s["rows"][r.id]["rel"] for r in rows])
            lo = np.array([100 * s["rows"][r.id]["rel_low"] for r in rows])
            hi = np.array([100 * s["rows"][r.id]["rel_high"] for r in rows])
            ax.errorbar(x + dx, rel, yerr=[rel - lo, hi - rel], color=col, marker="o", label=f"{LABELS[m]} (ours)")
        paper = [(i, r.paper.get(f"{m}_rel")) for i, r in enumerate(rows)  # the references are 0 / 100 by definition
                 if r.paper.get(f"{m}_rel") is not None and r.id not in (amount["panel"].zero, amount["panel"].full)]
        if paper:
            px, py = zip(*paper)
            ax.plot(np.array(px) + dx, py, color=col, linestyle="none", marker="D", markersize=4.5,
                    markerfacecolor="white", markeredgewidth=1.1, label=f"{LABELS[m]} (paper)")
    ticks = []
    for r in rows:
        lab = amount["labels"][r.id]
        hours = r.paper.get("hours")
        ticks.append(f"{hours:g} h\n{_share(lab['frac_realised'])}" if hours is not None else r.name)
    ax.set_xticks(x, ticks)
    ax.set_xlim(-0.5, len(rows) - 0.5)
    ax.set_xlabel("Labelled actions: paper's hours of 2541 / our share of training frames")
    ax.set_ylabel("Relative score (%)")
    ax.set_title("Amount of actions (" + "+".join(amount["panel"].eval_domains) + " holdout)")
    note = _undefined_note(amount["scores"])
    if note:
        ax.text(0.02, 0.98, note, transform=ax.transAxes, ha="left", va="top", fontsize=6.5, color="0.3")
    ax.legend(loc="upper left", ncol=2)  # in the band above 100% that the y-limits below leave free

    # right: overworld-only actions on the nether, between the no-action (0%) and all-action (100%) models
    rid = next(r.id for r in extra["rows"] if r.id not in (extra["panel"].zero, extra["panel"].full))
    row = next(r for r in extra["rows"] if r.id == rid)
    w = 0.36
    for j, m in enumerate(METRICS):
        s, col = extra["scores"][m], style.color(m)
        if _defined(s):
            e = s["rows"][rid]
            v = 100 * e["rel"]
            bx.bar(j - w / 2, v, w, color=col, yerr=[[v - 100 * e["rel_low"]], [100 * e["rel_high"] - v]])
        else:
            bx.text(j - w / 2, 4, f"gap {s['gap_verdict']}", rotation=90, ha="center", va="bottom", fontsize=6,
                    color="0.3")
        p = row.paper.get(f"{m}_rel")
        if p is not None:
            bx.bar(j + w / 2, p, w, facecolor="white", edgecolor=col, hatch=style.PAPER["hatch"])
    for level, text in ((0, "no actions"), (100, "all actions")):
        bx.axhline(level, color="0.4", linewidth=0.7, linestyle=":")
        bx.text(1.0, level, f" {text}", transform=bx.get_yaxis_transform(), va="center", ha="left", fontsize=6,
                color="0.3", clip_on=False)
    bx.set_xticks(range(len(METRICS)), [LABELS[m] for m in METRICS])
    bx.set_xlim(-0.6, len(METRICS) - 0.4)
    bx.set_ylabel("Relative score on the nether (%)")
    bx.set_title("Overworld actions only")
    bx.legend(handles=[Patch(facecolor="0.55", label="ours"),
                       Patch(facecolor="white", edgecolor="0.3", hatch=style.PAPER["hatch"], label="paper")],
              loc="upper center", ncol=2, handlelength=1.2)
    for a, room in ((ax, 150), (bx, 128)):  # room for 0–100% and the legend, and for whatever lies outside
        bottom, top = a.get_ylim()
        a.set_ylim(min(bottom, -5), max(top, room))
    bx.grid(axis="x", visible=False)
    fig.tight_layout()
    p = next(iter(data["records"].values()))["protocol"]
    fig.text(0.99, 0.0, f"{p['windows']} holdout windows per domain, {p['horizon']}-step generations after "
             f"{p['context']} context frames; {100 * data['protocol']['level']:g}% paired-bootstrap intervals; "
             f"profile {data['profile']}",
             ha="right", va="top", fontsize=6, color="0.35")
    return fig


def main(argv=None) -> int:
    def run(args):
        return style.save(plot(load(args.results, args.profile, args.overrides)), common.out_dir(args), "fig_actgen")

    return common.cli(run, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main())
