"""Diagnostic (issue 20, docs/agent.md): two diamond seed files compared on the same evaluation worlds.

Each seed file of `dreamer4 diamond eval` (results/diamond/<profile>/<row>/seed<S>.json) keeps every
played episode (`episodes_detail`) keyed by its world seed. Two files from the same protocol (episodes,
steps, world seeds) are paired episode by episode, and each statistic is reported as A, B and A − B with
a 95% percentile interval from a paired bootstrap over the shared worlds (each resample draws worlds and
uses both files' episodes on them). The interval is of the *evaluation* noise of one training seed each:
it says whether the two agents play differently on these worlds, not whether the change that made them
would hold over training seeds (the spec's claims judge that, over seeds).

Statistics: mean episode length, death rate, the Crafter score (22 achievements, Hafner 2021), the mean
fraction of the spec's later / all milestones reached, and each listed achievement's success rate.

Usage:
    .venv/bin/python tools/diamond_pair.py A.json B.json [--label-a v5] [--label-b v4]
        [--achievements collect_wood place_table make_wood_pickaxe collect_stone] [--resamples 2000]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dreamer4.experiments.diamond_report import achievement_rates, crafter_score, milestone_fraction
from dreamer4.experiments.diamond_spec import SPEC, load_spec

_CLAIMS = {c["id"]: c for c in load_spec(SPEC).claims}
LATER = tuple(_CLAIMS["wm_bc_later"]["milestones"])  # the spec's success claims' milestone lists
ALL = tuple(_CLAIMS["dreamer4_success"]["milestones"])
DEFAULT_ACHIEVEMENTS = ("collect_wood", "place_table", "make_wood_pickaxe", "collect_stone", "make_stone_pickaxe")


def load_episodes(path: Path) -> tuple[dict, dict[int, dict]]:
    """The seed file and its episodes by world seed; a one-line error for anything else."""
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: not a readable JSON file ({e})")
    episodes = record.get("episodes_detail") if isinstance(record, dict) else None
    if not isinstance(episodes, list) or not episodes:
        raise SystemExit(f"{path}: no 'episodes_detail' list (expected a diamond seed file)")
    return record, {int(e["seed"]): e for e in episodes}


def statistics_of(episodes: list[dict], achievements: tuple[str, ...]) -> dict[str, float]:
    rates = achievement_rates(episodes)
    out = {"episode length": float(np.mean([e["length"] for e in episodes])),
           "death rate": float(np.mean([e["died"] for e in episodes])),
           "Crafter score": crafter_score(list(rates.values())),
           "later milestones (fraction)": milestone_fraction(episodes, LATER),
           "all milestones (fraction)": milestone_fraction(episodes, ALL)}
    out.update({f"{a} (%)": rates[a] for a in achievements})
    return out


def compare(a: dict[int, dict], b: dict[int, dict], achievements: tuple[str, ...], resamples: int,
            seed: int = 0) -> tuple[int, dict[str, dict]]:
    worlds = sorted(set(a) & set(b))
    if not worlds:
        raise SystemExit("the two files share no evaluation world (different protocols?)")
    ea, eb = [a[w] for w in worlds], [b[w] for w in worlds]
    point_a, point_b = statistics_of(ea, achievements), statistics_of(eb, achievements)
    rng = np.random.default_rng(seed)
    draws = {k: [] for k in point_a}
    for _ in range(resamples):
        idx = rng.integers(0, len(worlds), len(worlds))
        sa, sb = statistics_of([ea[i] for i in idx], achievements), statistics_of([eb[i] for i in idx], achievements)
        for k in draws:
            draws[k].append(sa[k] - sb[k])
    table = {k: {"a": point_a[k], "b": point_b[k], "diff": point_a[k] - point_b[k],
                 "ci95": [float(np.percentile(draws[k], 2.5)), float(np.percentile(draws[k], 97.5))]}
             for k in point_a}
    return len(worlds), table


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--label-a", default="A")
    p.add_argument("--label-b", default="B")
    p.add_argument("--achievements", nargs="*", default=list(DEFAULT_ACHIEVEMENTS))
    p.add_argument("--resamples", type=int, default=2000)
    args = p.parse_args(argv)
    ra, a = load_episodes(args.a)
    rb, b = load_episodes(args.b)
    n, table = compare(a, b, tuple(args.achievements), args.resamples)
    print(f"A = {args.label_a}: {args.a} (row {ra.get('row')}, seed {ra.get('seed')}, spec v{ra.get('spec_version')})")
    print(f"B = {args.label_b}: {args.b} (row {rb.get('row')}, seed {rb.get('seed')}, spec v{rb.get('spec_version')})")
    print(f"paired over {n} shared evaluation worlds; 95% paired bootstrap over worlds ({args.resamples} resamples)\n")
    print(f"| statistic | {args.label_a} | {args.label_b} | {args.label_a} − {args.label_b} [95%] |")
    print("|---|---|---|---|")
    for k, v in table.items():
        print(f"| {k} | {v['a']:.3g} | {v['b']:.3g} | {v['diff']:+.3g} [{v['ci95'][0]:+.3g}, {v['ci95'][1]:+.3g}] |")


if __name__ == "__main__":
    main(sys.argv[1:])
