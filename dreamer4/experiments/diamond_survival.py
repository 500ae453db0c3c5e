"""What ends the diamond challenge's episodes, for its report (`dreamer4.experiments.diamond_report`): the
deaths of played episodes by source (`envs.crafter.health_lost`) and the deaths in the training data the
continuation head learns from, as summaries and markdown lines."""

from __future__ import annotations

import statistics

from dreamer4.data.contractor_world import NIGHT  # a death below it counts as at night: the contractor shelters there
from dreamer4.envs.crafter import HEALTH_SOURCES, NEEDS
from dreamer4.experiments.diamond_spec import Spec
from dreamer4.experiments.results import wilson
from dreamer4.report.tables import DASH

def death_summary(episodes: list[dict]) -> dict | None:
    """What the episodes died of (the final blow's source, `envs.crafter.health_lost`) and the health
    lost per episode by source; None for records made before episodes carried it."""
    if not episodes or not all("death_cause" in e for e in episodes):
        return None
    n, died = len(episodes), [e for e in episodes if e["died"]]
    by_cause = {k: sum(e["death_cause"] == k for e in died) for k in HEALTH_SOURCES}
    return {"episodes": n, "deaths": len(died), "by_cause": by_cause,
            "share_ci95": {k: list(wilson(c, len(died))) for k, c in by_cause.items()},
            "ci_method": "Wilson over deaths (pooled episodes)",
            "health_lost_per_episode": {k: statistics.fmean(e["health_lost"][k] for e in episodes)
                                        for k in HEALTH_SOURCES},
            "needs_at_death": {k: sum(k in e["needs_at_death"] for e in died) for k in NEEDS},
            "at_night": sum(e.get("daylight_at_death") is not None and e["daylight_at_death"] < NIGHT for e in died)}


def death_lines(spec: Spec, results: dict[str, dict]) -> list[str]:
    """deaths.md: per row, what its episodes died of (pooled over seeds) and the health lost by source."""
    rows = [(r, results[r.id]["deaths"]) for r in spec.rows if (results.get(r.id) or {}).get("deaths")]
    if not rows:
        return []
    lines = ["| row | episodes | deaths | " + " | ".join(f"killed by {k} [95% Wilson]" for k in HEALTH_SOURCES)
             + " | health lost / episode (" + ", ".join(HEALTH_SOURCES) + ") | at 0 when killed ("
             + ", ".join(NEEDS) + f") | at night (daylight < {NIGHT}) |",
             "|---|---|---|" + "---|" * len(HEALTH_SOURCES) + "---|---|---|"]
    for r, d in rows:
        shares = []
        for k in HEALTH_SOURCES:
            a, b = d["share_ci95"][k]
            c = d["by_cause"][k]
            shares.append(f"{c} ({100 * c / d['deaths']:.0f}% [{100 * a:.0f}, {100 * b:.0f}])" if d["deaths"] else DASH)
        lost = ", ".join(f"{d['health_lost_per_episode'][k]:.1f}" for k in HEALTH_SOURCES)
        needs = ", ".join(str(d["needs_at_death"][k]) for k in NEEDS)
        lines.append(f"| {r.name} | {d['episodes']} | {d['deaths']} | " + " | ".join(shares)
                     + f" | {lost} | {needs} | {d['at_night']} |")
    return lines


def termination_lines(results: dict[str, dict]) -> list[str]:
    """The training data's deaths (Clopper–Pearson intervals), from the first Phase 2 record that has them."""
    for res in results.values():
        for t in (res.get("training") or {}).values():
            stats = (t.get("agent") or {}).get("terminations")
            if not stats:
                continue
            lines = ["| source | split | episodes | deaths | share [95% CP] | per step [95% CP] | steps |",
                     "|---|---|---|---|---|---|---|"]
            for name, st in stats.items():
                for split in ("train", "holdout"):
                    s = st[split]
                    if not s["episodes"]:
                        continue
                    a, b = s["death_share_ci"]
                    c, d = s["rate_ci"]
                    lines.append(f"| {name} ({st['root']}) | {split} | {s['episodes']} | {s['deaths']} | "
                                 f"{100 * s['death_share']:.0f}% [{100 * a:.0f}, {100 * b:.0f}] | "
                                 f"{s['rate_per_step']:.1e} [{c:.1e}, {d:.1e}] | {s['steps']} |")
            return lines
    return []
