"""Tables, aggregates and claims of the offline diamond challenge (run by `dreamer4.experiments.diamond`).

Reads only result records and the spec (`dreamer4.experiments.diamond_spec`), never the runner:

- `summarize` — one evaluation (one row at one training seed): per-milestone success with its 95%
  Wilson interval and steps-to-milestone (the paper's conventions), and Crafter's conventions: the
  success rate of each of the 22 achievements and the Crafter score.
- `aggregate` — a row over its training seeds: seed means with 95% t-intervals over the seeds
  (`results.mean_interval`; one seed: the Wilson interval of its episodes), timings over the pooled
  successful episodes. The layout of a single evaluation, so figures read either.
- `crafter_score` — exp(mean_i ln(1 + s_i)) − 1 with s_i the success rate of achievement i in percent
  (Hafner 2021, "Benchmarking the Spectrum of Agent Capabilities"): a geometric mean that rewards
  unlocking rare achievements. Crafter's published scores (1M online env steps) are a different
  protocol from ours (offline, `diamond.steps`-step episodes): printed beside ours as reference only.
- claims — per-seed values of each claim's kind (`diamond_spec.CLAIM_KINDS`) decided by the interval
  rules of `dreamer4.report.claims` (`ratio_interval`, `decide`): reproduced / contradicted /
  inconclusive, "not evaluated" when a row has no result.
- `write_tables` — success.*, timing.*, crafter.*, calibration.md, summary.md, deaths.md, claims.json, diamond.md
  (deaths and the training data's terminations: `diamond_survival`).
"""

from __future__ import annotations

import math
import re
import statistics
from pathlib import Path
from typing import Sequence

from dreamer4.config import Config
from dreamer4.envs.crafter import ACHIEVEMENTS
from dreamer4.envs.tasks import MILESTONES
from dreamer4.experiments.diamond_spec import PAPER_NAMES, Spec
from dreamer4.experiments.diamond_survival import death_lines, death_summary, termination_lines
from dreamer4.experiments.results import mean_interval, wilson
from dreamer4.io import atomic_write_json, atomic_write_text
from dreamer4.report import claims as C
from dreamer4.report.tables import DASH, Table, tex_escape, to_csv, to_markdown


def slug(name: str) -> str:
    """Identifier form of a name: 'WM+BC (notask)' → 'wm_bc_notask'."""
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


# --------------------------------------------------------------------------- one evaluation


def crafter_score(rates_percent: Sequence[float]) -> float:
    """exp(mean ln(1 + s_i)) − 1 over the achievements' success rates s_i in percent (Hafner 2021)."""
    if not rates_percent:
        raise ValueError("the Crafter score needs the success rate of every achievement")
    return math.exp(statistics.fmean(math.log1p(s) for s in rates_percent)) - 1.0


def achievement_rates(episodes: list[dict]) -> dict[str, float]:
    """Success rate (%) of each of Crafter's 22 achievements: unlocked at least once in the episode."""
    n = len(episodes)
    return {a: (100.0 * sum(a in e["achievements"] for e in episodes) / n if n else 0.0) for a in ACHIEVEMENTS}


def summarize(episodes: list[dict], min_success: float) -> dict:
    """Per-milestone success rate (95% Wilson interval) and steps-to-milestone; episode lengths and
    deaths; achievement rates and the Crafter score."""
    n = len(episodes)
    table = {}
    for m in MILESTONES:
        if not m.mapped:
            table[m.name] = {"mapped": False, "note": m.note}
            continue
        hit = [e["milestones"][m.name] for e in episodes if e["milestones"][m.name] is not None]
        rate = len(hit) / n if n else 0.0
        timed = bool(hit) and rate >= min_success
        table[m.name] = {"mapped": True, "achievement": m.achievement, "success": rate, "episodes": len(hit),
                         "ci95": wilson(len(hit), n), "ci_method": "Wilson over episodes",
                         "mean_steps": statistics.fmean(hit) if timed else None,
                         "median_steps": statistics.median(hit) if timed else None,
                         "std_steps": statistics.pstdev(hit) if timed else None,
                         "timing_omitted": bool(hit) and not timed}
    lengths = [e["length"] for e in episodes]
    rates = achievement_rates(episodes) if n and all("achievements" in e for e in episodes) else None
    return {"episodes": n, "milestones": table,
            "episode_length": {"mean": statistics.fmean(lengths), "min": min(lengths), "max": max(lengths)} if n else {},
            "death_rate": sum(e["died"] for e in episodes) / n if n else None,
            "final_rung": {"mean": statistics.fmean(e["rung"] for e in episodes) if n else None},
            "achievements": rates, "crafter_score": crafter_score(list(rates.values())) if rates else None,
            "deaths": death_summary(episodes)}


# --------------------------------------------------------------------------- a row over its seeds


def _interval(values: list[float], lo: float | None = None, hi: float | None = None) -> tuple[float, list | None]:
    mean, half = mean_interval(values)
    if half is None:
        return mean, None
    a, b = mean - half, mean + half
    return mean, [a if lo is None else max(lo, a), b if hi is None else min(hi, b)]


def aggregate(by_seed: dict[int, dict], min_success: float) -> dict:
    """One row's per-seed evaluations → the row: seed means with 95% t-intervals over the seeds (a
    single seed keeps its Wilson intervals), timings over the pooled successful episodes, per-seed
    values beside every mean. Keeps the per-evaluation layout (`milestones`, `protocol`, …)."""
    seeds = sorted(by_seed)
    recs = [by_seed[s] for s in seeds]
    first = recs[0]
    out = {k: v for k, v in first.items() if k not in ("episodes_detail", "seed", "calibration", "training")}
    out.update(seeds=seeds, kind_of_record="seed aggregate" if len(seeds) > 1 else "one evaluation")
    pooled = [e for r in recs for e in r["episodes_detail"]]
    table = {}
    for m in MILESTONES:
        if not m.mapped:
            table[m.name] = {"mapped": False, "note": m.note}
            continue
        per = [r["milestones"][m.name]["success"] for r in recs]
        hit = [e["milestones"][m.name] for e in pooled if e["milestones"][m.name] is not None]
        mean, ci = _interval(per, 0.0, 1.0)
        timed = bool(hit) and len(hit) / len(pooled) >= min_success
        table[m.name] = {"mapped": True, "achievement": m.achievement, "success": mean, "success_per_seed": per,
                         "ci95": ci if ci is not None else first["milestones"][m.name]["ci95"],
                         "ci_method": "t over seeds" if ci is not None else "Wilson over episodes",
                         "episodes": len(hit), "pooled_episodes": len(pooled),
                         "mean_steps": statistics.fmean(hit) if timed else None,
                         "median_steps": statistics.median(hit) if timed else None,
                         "std_steps": statistics.pstdev(hit) if timed else None,
                         "timing_omitted": bool(hit) and not timed}
    out["milestones"] = table

    def scalar(get, lo=None, hi=None):
        vals = [get(r) for r in recs]
        if any(v is None for v in vals):
            return None
        mean, ci = _interval(vals, lo, hi)
        return {"mean": mean, "ci95": ci, "per_seed": vals}

    out["episode_length"] = scalar(lambda r: r["episode_length"]["mean"])
    out["death_rate"] = scalar(lambda r: r["death_rate"], 0.0, 1.0)
    out["crafter_score"] = scalar(lambda r: r.get("crafter_score"), 0.0)
    if all(r.get("achievements") for r in recs):
        out["achievements"] = {a: scalar(lambda r, a=a: r["achievements"][a], 0.0, 100.0) for a in ACHIEVEMENTS}
    out["calibration"] = {str(s): r["calibration"] for s, r in zip(seeds, recs) if r.get("calibration")}
    out["training"] = {str(s): r["training"] for s, r in zip(seeds, recs) if r.get("training")}
    out["deaths"] = death_summary(pooled)
    out["episodes"] = len(pooled)
    out["protocol"] = dict(first["protocol"], training_seeds=seeds)
    return out


def single(record: dict) -> dict:
    """A record of one evaluation as the seed map `aggregate` takes ({seed: record})."""
    return {int(record.get("seed", 0)): record}


# --------------------------------------------------------------------------- tables


def _fmt(x: float | None, digits: int) -> str:
    return DASH if x is None else f"{x:.{digits}f}"


def _pm(mean: float | None, ci: list | None, digits: int, scale: float = 1.0) -> str:
    """'66.0 ± 4.1' (half-width of the interval) or '66.0' when there is none."""
    if mean is None:
        return DASH
    if not ci:
        return f"{scale * mean:.{digits}f}"
    return f"{scale * mean:.{digits}f} ± {scale * (ci[1] - ci[0]) / 2:.{digits}f}"


def _seeds_note(results: dict[str, dict]) -> str:
    learned = [r for r in results.values() if r.get("kind") in ("agent", "imagine")]
    seeds = sorted({tuple(r.get("seeds", [0])) for r in learned})
    if not seeds:
        return "reference rows only"
    return ("learned rows over training seeds " + " / ".join(",".join(map(str, s)) for s in seeds)
            + ": mean ± half-width of the 95% t-interval over seeds (one seed: no interval); reference rows "
              "are played once")


def build_table(spec: Spec, results: dict[str, dict], which: str, cfg: Config) -> Table:
    """tab:rl_success (`which="success"`, %) or tab:rl_timing (`"timing"`, env steps) in the paper's
    layout: items × agents, our rows first, then the paper's columns (labelled `paper:`). `results`:
    row aggregates (`aggregate`) or single evaluations."""
    ours = [r for r in spec.rows if r.id in results]
    pcols = spec.paper.get("columns", [])
    ptable = spec.paper.get(which) or {}
    items = list(ptable) or [m.name for m in MILESTONES]
    unit, punit = ("%", "%") if which == "success" else ("steps", "min")
    header = ["Item"] + [f"{r.name} ({unit})" for r in ours] + [f"paper: {c} ({punit})" for c in pcols]
    csv_header = (["item"] + [f"{r.id}_{which}" for r in ours] + [f"paper_{slug(c)}_{which}" for c in pcols]
                  + ([f"{r.id}_{which}_ci95_lo" for r in ours] + [f"{r.id}_{which}_ci95_hi" for r in ours]
                     if which == "success" else []))
    cells, raw = [], []
    for item in items:
        line, line_raw, lo_raw, hi_raw = [PAPER_NAMES[item]], [item], [], []
        for r in ours:
            m = results[r.id]["milestones"][item]
            if not m["mapped"]:
                line.append("n/a")
                line_raw.append("n/a")
                lo_raw.append("n/a")
                hi_raw.append("n/a")
                continue
            if which == "success":
                ci = m["ci95"] if m.get("ci_method") == "t over seeds" else None
                line.append(_pm(m["success"], ci, 1, 100.0))
                line_raw.append(100 * m["success"])
                lo_raw.append(100 * m["ci95"][0])
                hi_raw.append(100 * m["ci95"][1])
            else:
                line.append(_fmt(m["mean_steps"], 0))
                line_raw.append(m["mean_steps"])
        paper = ptable.get(item, [None] * len(pcols))
        line += [_fmt(v, 1) for v in paper]
        line_raw += list(paper) + (lo_raw + hi_raw if which == "success" else [])
        cells.append(line)
        raw.append(line_raw)
    first = next(iter(results.values())) if results else None
    n = first["protocol"]["episodes"] if first else 0
    d = cfg.diamond
    notes = [
        f"Ours: Crafter ({cfg.env.domain}), profile {cfg.profile}, {n} episodes of ≤ {d.steps} env steps on unseen "
        f"world seeds {d.seed}…{d.seed + n - 1}, from pixels; "
        + ("success = milestone reached at least once; " + _seeds_note(results) + "." if which == "success" else
           f"mean env steps to the milestone over the successful episodes of every seed; {DASH} = below "
           f"{100 * d.min_success:.1f}% success (as the paper)."),
        "n/a: no Crafter counterpart (planks, stick, iron ingot; docs/tasks.md).",
        "Paper (reference only, not comparable in scale): Minecraft, 1000 episodes of 60 minutes"
        + ("." if which == "success" else "; minutes."),
    ]
    return Table(title=f"diamond {which} ({Path(spec.path).name} v{spec.version}), profile {cfg.profile}",
                 header=header, rows=cells, csv_header=csv_header, csv_rows=raw, notes=notes)


def crafter_table(spec: Spec, results: dict[str, dict], cfg: Config) -> Table:
    """Crafter's conventions: the success rate (%) of each of the 22 achievements per row and the
    Crafter score, then Crafter's published scoreboard as reference (a different protocol)."""
    ours = [r for r in spec.rows if r.id in results and results[r.id].get("achievements")]
    header = ["Achievement"] + [f"{r.name} (%)" for r in ours]
    csv_header = ["achievement"] + [f"{r.id}" for r in ours] + [f"{r.id}_ci95_lo" for r in ours] + \
        [f"{r.id}_ci95_hi" for r in ours]

    def cell(v):
        if isinstance(v, dict):  # an aggregate's {mean, ci95, per_seed}
            return _pm(v["mean"], v.get("ci95"), 1), v["mean"], v.get("ci95")
        return _fmt(v, 1), v, None

    rows, raw = [], []
    for a in ACHIEVEMENTS:
        got = [cell(results[r.id]["achievements"][a]) for r in ours]
        rows.append([a] + [g[0] for g in got])
        raw.append([a] + [g[1] for g in got] + [g[2][0] if g[2] else None for g in got]
                   + [g[2][1] if g[2] else None for g in got])
    got = [cell(results[r.id]["crafter_score"]) for r in ours]
    rows.append(["**Crafter score**"] + [g[0] for g in got])
    raw.append(["crafter_score"] + [g[1] for g in got] + [g[2][0] if g[2] else None for g in got]
               + [g[2][1] if g[2] else None for g in got])
    board = spec.scoreboard or {}
    ref = ", ".join(f"{k} {v}" for k, v in (board.get("scores") or {}).items())
    d = cfg.diamond
    notes = [f"Ours: success = unlocked at least once in an episode of ≤ {d.steps} env steps on unseen worlds, from "
             f"pixels, {_seeds_note(results)}. Crafter score = exp(mean ln(1 + s_i)) − 1 over the 22 achievements' "
             f"success rates s_i in % (Hafner 2021)."]
    if ref:
        notes.append(f"Crafter scoreboard, reference only — a different protocol ({board.get('protocol', '')}): {ref}.")
    return Table(title=f"Crafter achievements and score ({Path(spec.path).name} v{spec.version}), profile "
                       f"{cfg.profile}", header=header, rows=rows, csv_header=csv_header, csv_rows=raw, notes=notes)


def to_latex(t: Table, label: str, ours: int) -> str:
    """The paper's table style: rotated column heads, our columns | paper columns."""
    rest = len(t.header) - 1 - ours
    cols = "l|" + "c" * ours + ("|" + "c" * rest if rest else "")
    out = [f"% {t.title} -- generated by `dreamer4 diamond eval` from result files; do not edit.",
           r"\begin{table}[h!]", r"\centering", r"\newcommand{\rot}[1]{\hspace*{1ex}\rotatebox{70}{#1}}",
           r"\begin{tabular}{" + cols + "}", r"\toprule",
           " & ".join([tex_escape(t.header[0])] + [r"\rot{" + tex_escape(h) + "}" for h in t.header[1:]]) + r" \\",
           r"\midrule"]
    out += [" & ".join(tex_escape(c) for c in r) + r" \\" for r in t.rows]
    out += [r"\bottomrule", r"\end{tabular}", r"\caption{" + tex_escape(" ".join(t.notes)) + "}",
            r"\label{" + label + "}", r"\end{table}"]
    return "\n".join(out) + "\n"


def ratio_text(c: dict | None) -> str:
    """'×1.4 [0.9, 2.3]' for a calibration comparison (∞ for an unbounded side)."""
    if not c:
        return DASH

    def f(x):
        return "∞" if x is None else f"{x:.2g}"

    head = DASH if c["ratio"] is None else f"×{f(c['ratio'])}"
    return f"{head} [{f(c['ratio_ci'][0])}, {f(c['ratio_ci'][1])}]"


def calibration_lines(spec: Spec, results: dict[str, dict]) -> list[str]:
    """calibration.md: per learned row and seed, reward per step and termination rate, predicted vs
    recorded (raw head outputs), teacher-forced and imagined, ratios with intervals and ×2 verdicts."""
    lines = ["| row | seed | reading | reward/step predicted | recorded [95% CP] | ratio [95%] | verdict | "
             "termination/step predicted | recorded [95% CP] | ratio [95%] | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in spec.rows:
        cal = (results.get(r.id) or {}).get("calibration") or {}
        for seed, rec in sorted(cal.items(), key=lambda kv: int(kv[0])):
            for reading, label in (("teacher_forced", "teacher-forced"), ("imagined", "imagined"),
                                   ("extra_teacher_forced", "extra source, teacher-forced")):
                got = rec.get(reading)
                if not got:
                    continue
                cells = []
                for q in ("reward", "termination"):
                    c = got[q]
                    lo, hi = c["recorded_ci"]
                    cells += [f"{c['predicted']:.2e}",
                              f"{c['recorded']:.2e} [{lo:.1e}, {hi:.1e}] ({c['events']}/{c['steps']})"
                              if c["recorded"] is not None else DASH, ratio_text(c), c["verdict"]]
                lines.append(f"| {r.name} | {seed} | {label} | " + " | ".join(cells) + " |")
    return lines


def summary_lines(spec: Spec, results: dict[str, dict]) -> list[str]:
    """summary.md: per row — seeds, survival, deaths, Crafter score, Phase 3 statistics, world model."""
    lines = ["| row | seeds | episode length | died (%) | Crafter score | imagined reward/step (Phase 3) | "
             "positive advantages (Phase 3) | world model |", "|---|---|---|---|---|---|---|---|"]

    def val(v, digits=1, scale=1.0):
        if v is None:
            return DASH
        if isinstance(v, dict):  # an aggregate's {mean, ci95, per_seed}, or one evaluation's {mean, min, max}
            return _pm(v["mean"], v.get("ci95"), digits, scale)
        return _fmt(scale * v, digits)

    for r in spec.rows:
        res = results.get(r.id)
        if res is None:
            continue
        train = res.get("training") or {}
        finals = [t.get("imagine") or {} for t in train.values()] if isinstance(train, dict) else []
        pos = [f["holdout_pos_frac"] for f in finals if f.get("holdout_pos_frac") is not None]
        rew = [f["holdout_reward"] for f in finals if f.get("holdout_reward") is not None]
        wm = res.get("world_model") or {}
        lines.append(f"| {r.name} | {','.join(map(str, res.get('seeds', [0])))} | {val(res.get('episode_length'), 0)} | "
                     f"{val(res.get('death_rate'), 0, 100.0)} | {val(res.get('crafter_score'), 2)} | "
                     f"{', '.join(f'{x:.3f}' for x in rew) or DASH} | {', '.join(f'{x:.2f}' for x in pos) or DASH} | "
                     f"{wm.get('source', DASH) if wm else DASH} |")
    return lines


# The goals for the Dreamer 4 row at the small profile (issue 20), read off the result files.
SURVIVAL_BEFORE = 180  # env steps: every learned agent's mean episode length under spec v1 (session 3)


def goal_lines(results: dict[str, dict], row: str = "dreamer4") -> list[str]:
    """Per seed of `row`: imagined reward calibration (×2 goal), positive-advantage share (0.35–0.65), and
    survival against 2 × the spec-v1 agents' ≈ 180 steps."""
    res = results.get(row)
    if not res:
        return []
    lines = ["| seed | imagined reward / recorded (goal ×½–×2) | verdict | positive advantages (goal 0.35–0.65) | "
             f"mean episode length (goal ≥ {2 * SURVIVAL_BEFORE}) |", "|---|---|---|---|---|"]
    lengths = (res.get("episode_length") or {}).get("per_seed") or []
    for i, seed in enumerate(res.get("seeds", [])):
        cal = ((res.get("calibration") or {}).get(str(seed)) or {}).get("imagined") or {}
        pos = (((res.get("training") or {}).get(str(seed)) or {}).get("imagine") or {}).get("holdout_pos_frac")
        length = lengths[i] if i < len(lengths) else None
        lines.append(f"| {seed} | {ratio_text(cal.get('reward'))} | {(cal.get('reward') or {}).get('verdict', DASH)} | "
                     f"{DASH if pos is None else f'{pos:.2f}'} | {DASH if length is None else f'{length:.0f}'} |")
    return lines


# --------------------------------------------------------------------------- claims


def milestone_fraction(episodes: list[dict], milestones: Sequence[str]) -> float:
    """Mean over episodes of the fraction of `milestones` reached (the success claims' per-seed value)."""
    return statistics.fmean(sum(e["milestones"][m] is not None for m in milestones) / len(milestones)
                            for e in episodes)


def _reached(episodes: list[dict], m: str, min_success: float) -> list[int] | None:
    hit = [e["milestones"][m] for e in episodes if e["milestones"][m] is not None]
    return hit if hit and len(hit) / len(episodes) >= min_success else None


def claim_values(claim: dict, seeds: dict[str, dict[int, dict]], min_success: float) -> tuple[dict, dict]:
    """Per-seed values of a claim's kind for its two rows, at the training seeds both rows have →
    ({row: {seed: {claim id: value}}}, info). (A seed one row has alone pairs with nothing; for speed it
    also need not reach the shared milestones.)"""
    kind, rows = claim["kind"], (claim["better"], claim["worse"])
    have = {r: seeds.get(r) or {} for r in rows}
    common = sorted(set(have[rows[0]]) & set(have[rows[1]]))
    info: dict = {}
    out: dict = {}
    if kind == "speed":  # milestones both rows reach often enough at every seed they both have
        shared = [m for m in claim["milestones"]
                  if common and all(_reached(have[r][s]["episodes_detail"], m, min_success) for r in rows for s in common)]
        info["shared"] = shared
        if not shared:
            return {}, info
    for r in rows:
        for s in common:
            eps = have[r][s]["episodes_detail"]
            if kind == "success":
                v = milestone_fraction(eps, claim["milestones"])
            elif kind == "speed":
                v = statistics.fmean(statistics.fmean(_reached(eps, m, min_success)) for m in info["shared"])
            elif kind == "survival":
                v = statistics.fmean(e["length"] for e in eps)
            else:  # crafter
                v = crafter_score(list(achievement_rates(eps).values()))
            out.setdefault(r, {})[s] = {claim["id"]: v}
    return out, info


def check_claim(claim: dict, seeds: dict[str, dict[int, dict]], min_success: float) -> dict:
    """One spec claim on per-seed values (`seeds`: {row id: {seed: evaluation record}}), decided by
    `dreamer4.report.claims` (ratio better / worse, its interval over the seeds both rows have)."""
    from dreamer4.experiments.spec import Check

    out = {"id": claim["id"], "name": claim["name"], "kind": claim["kind"], "better": claim["better"],
           "worse": claim["worse"], "milestones": list(claim.get("milestones") or []), "expect": claim["expect"],
           "tolerance": claim["tolerance"]}
    missing = [r for r in (claim["better"], claim["worse"]) if not seeds.get(r)]
    if missing:
        return {**out, "verdict": C.NOT_EVALUATED, "detail": f"no result for {', '.join(missing)}"}
    values, info = claim_values(claim, seeds, min_success)
    out.update(info)
    if not values:
        return {**out, "verdict": C.INCONCLUSIVE, "detail": "no milestone reached often enough by both rows at every seed"}
    check = Check(metric=claim["id"], row=claim["better"], vs=claim["worse"], expect=claim["expect"],
                  tolerance=float(claim["tolerance"]))
    res = C.evaluate_check(check, values)
    per = {r: {str(s): v[claim["id"]] for s, v in sorted(values.get(r, {}).items())} for r in (check.row, check.vs)}
    iv = res.interval
    detail = C.describe(res)
    return {**out, "verdict": res.verdict, "detail": detail, "per_seed": per,
            "ratio": iv.ratio if iv else None, "ci95": [iv.lo, iv.hi] if iv else None,
            "method": iv.method if iv else None, "seeds": iv.seeds if iv else None}


# --------------------------------------------------------------------------- writing


def write_tables(spec: Spec, results: dict[str, dict], cfg: Config, out: Path,
                 seeds: dict[str, dict[int, dict]] | None = None) -> dict:
    """success.*, timing.*, crafter.*, calibration.md, summary.md, deaths.md, claims.json and diamond.md.
    `results`: {row id: aggregate or single evaluation}; `seeds`: {row id: {seed: evaluation}} for the
    claims (default: each result as one evaluation, which must then carry its `episodes_detail`)."""
    out = Path(out)
    if seeds is None:
        seeds = {rid: single(rec) for rid, rec in results.items()}
    ours = sum(r.id in results for r in spec.rows)
    labels = {"success": "tab:rl_success_ours", "timing": "tab:rl_timing_ours"}
    paths = {}
    for which in ("success", "timing"):
        t = build_table(spec, results, which, cfg)
        paths[which] = [atomic_write_text(out / f"{which}.md", to_markdown(t)),
                        atomic_write_text(out / f"{which}.csv", to_csv(t)),
                        atomic_write_text(out / f"{which}.tex", to_latex(t, labels[which], ours))]
    ct = crafter_table(spec, results, cfg)
    paths["crafter"] = [atomic_write_text(out / "crafter.md", to_markdown(ct)),
                        atomic_write_text(out / "crafter.csv", to_csv(ct))]
    cal = calibration_lines(spec, results)
    cal_md = "\n".join([f"# Calibration of the reward and continuation heads, profile {cfg.profile}", "",
                        "Raw head outputs, no offset or rescaling (`dreamer4.agent.calibration`): teacher-forced on "
                        "holdout windows, and along imagined rollouts from the same starts with the agent's own "
                        "policy. Ratio = predicted / recorded; its interval is the recorded rate's Clopper–Pearson "
                        "interval. Goal (issue 20): within ×2.", "", *cal]) + "\n"
    paths["calibration"] = atomic_write_text(out / "calibration.md", cal_md)
    summ = summary_lines(spec, results)
    paths["summary"] = atomic_write_text(out / "summary.md", "\n".join(
        [f"# Rows at a glance, profile {cfg.profile}", "", _seeds_note(results) + ".", "", *summ]) + "\n")
    deaths = death_lines(spec, results)
    if deaths:
        paths["deaths"] = atomic_write_text(out / "deaths.md", "\n".join(
            [f"# What the episodes died of, profile {cfg.profile}", "",
             "The source of each death's final blow (`dreamer4.envs.crafter.health_lost`: lava, creatures — a "
             "zombie's or an arrow's hit — or needs — food, drink or energy at 0), over every seed's episodes.",
             "", *deaths]) + "\n")
    claims = [check_claim(c, seeds, cfg.diamond.min_success) for c in spec.claims]
    atomic_write_json(out / "claims.json", {"spec_version": spec.version, "profile": cfg.profile,
                                            "rules": "dreamer4.report.claims (ratio interval over seeds)",
                                            "claims": claims})
    md = [f"# Offline diamond challenge, profile {cfg.profile}", "",
          "Generated by `dreamer4 diamond eval` (`dreamer4/experiments/diamond.py`) from the per-row result "
          "files; do not edit by hand. Protocol: docs/agent.md.", "", "## Claims (paper §4.1) and goals", "",
          "| claim | verdict | detail |", "|---|---|---|"]
    md += [f"| {c['name']} | **{c['verdict']}** | {c['detail']} |" for c in claims]
    md += ["", "Verdicts (`dreamer4.report.claims`): the ratio better / worse of each claim's per-seed values with "
           "its 95% interval over the training seeds both rows have (paired t on logs when they correlate, else "
           "Welch); reproduced / contradicted when the interval lies wholly on one side of the rule, otherwise "
           "inconclusive. One seed gives no interval.", "", "## Rows", "", *summ, ""]
    goals = goal_lines(results)
    if goals:
        md += ["## Goals of issue 20 (Dreamer 4, per training seed)", "", *goals, ""]
    term = termination_lines(results)
    if term:
        md += ["## Deaths in the training data (what the continuation head learns from)", "", *term, ""]
    if deaths:
        md += ["## What the episodes died of", "", *deaths, ""]
    md += [(out / "success.md").read_text(), (out / "timing.md").read_text(), (out / "crafter.md").read_text(),
           "## Calibration", "", *cal, ""]
    paths["diamond"] = atomic_write_text(out / "diamond.md", "\n".join(md))
    return {"out": str(out), "claims": claims, "rows": [r.id for r in spec.rows if r.id in results]}
