"""The action-generalization table and claims (`fig:actgen`'s numbers; `dreamer4 actgen table`) from
the result files alone: the all − none gap and every relative score with a paired-bootstrap
percentile interval over windows, three-way verdicts read off those intervals by the spec's
`claims` (fixed before the run), the paper's stated values beside ours.

Rules (docs/actgen.md "Verdicts"), with [lo, hi] the `protocol.level` (0.95) interval:
- gap m_all − m_none: reproduced ("labels help") when lo > 0, contradicted when hi < 0,
  inconclusive otherwise. rel = (m − m_none)/(m_all − m_none) is defined only when the gap is
  reproduced; otherwise its cell says why ("undefined: gap inconclusive").
- a claim `gain_above` t: reproduced when the gain's lo > t, contradicted when hi < t; `rel_above`
  t: the same on rel's interval, and "not evaluated" unless the panel's gap is reproduced.
One training seed per row: every interval covers evaluation noise only (windows, generation noise).

The spec and the current-result rule are `dreamer4.experiments.actgen_spec`, the runner that writes
the result files `dreamer4.experiments.actgen` (never imported here); docs/actgen.md.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from dreamer4.data.episodes import DOMAINS
from dreamer4.experiments.actgen_spec import (
    METRICS,
    SPEC_PATH,
    TOTAL_HOURS,
    ActgenClaim,
    ActgenSpec,
    Panel,
    current,
    load_actgen_spec,
    resolve_actgen,
)
from dreamer4.experiments.cascade import read_result, result_path, results_dir
from dreamer4.experiments.spec import ResolvedRow
from dreamer4.io import atomic_write_text
from dreamer4.report.claims import CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED, REPRODUCED, VERDICTS

UNITS = {"psnr": " dB", "ssim": ""}
CLAIMS_CSV_HEADER = ["id", "name", "panel", "row", "metric", "expect", "threshold", "verdict", "value", "low", "high",
                     "level", "windows", "resamples", "paper", "reason", "spec_version"]


# --------------------------------------------------------------------------- normalisation and verdicts


def normalise(m: float, m0: float, m100: float) -> float:
    """fig:actgen's relative score: 0 at the no-action model, 1 at the all-action model."""
    return (m - m0) / (m100 - m0)


def decide_above(lo: float, hi: float, threshold: float) -> str:
    """A quantity claimed to exceed `threshold`, decided by its interval [lo, hi] alone."""
    return REPRODUCED if lo > threshold else CONTRADICTED if hi < threshold else INCONCLUSIVE


def relative_scores(per_window: dict[str, np.ndarray], zero: str, full: str, *, resamples: int, level: float = 0.95,
                    seed: int = 0) -> dict:
    """Gains and relative scores of every row in `per_window` ({row: (N,) per-window metric}, the same
    windows in the same order for every row) with a paired bootstrap over windows: `resamples` draws
    of N window indices, the same draws for every row, and `level` percentile intervals.

    Returns {"gap", "gap_low", "gap_high", "gap_verdict", "level", "windows", "resamples",
    "rows": {row: {"mean", "gain", "gain_low", "gain_high", "rel", "rel_low", "rel_high"}}}, gain =
    m(row) − m(zero) (the gap is the full row's gain). rel and its interval are None unless the gap
    verdict is reproduced: rel is undefined where the gap may be ≤ 0."""
    vals = {k: np.asarray(v, np.float64) for k, v in per_window.items()}
    N = len(vals[zero])
    for k, v in vals.items():
        if v.shape != (N,):
            raise ValueError(f"row {k!r} has {v.shape} per-window values, the zero row {zero!r} has ({N},)")
    idx = np.random.default_rng(seed).integers(N, size=(resamples, N))  # (resamples, N), shared by all rows
    boot = {k: v[idx].mean(1) for k, v in vals.items()}  # (resamples,)
    mean = {k: float(v.mean()) for k, v in vals.items()}
    q = (100 * (1 - level) / 2, 100 * (1 + level) / 2)
    gap_b = boot[full] - boot[zero]
    gap_lo, gap_hi = (float(x) for x in np.percentile(gap_b, q))
    gap = mean[full] - mean[zero]
    verdict = decide_above(gap_lo, gap_hi, 0.0)
    rows = {}
    for k in vals:
        gain_b = boot[k] - boot[zero]
        lo, hi = np.percentile(gain_b, q)
        entry = {"mean": mean[k], "gain": mean[k] - mean[zero], "gain_low": float(lo), "gain_high": float(hi),
                 "rel": None, "rel_low": None, "rel_high": None}
        if verdict == REPRODUCED:
            # A reproduced gap leaves fewer than (1 − level)/2 of the resamples with gap ≤ 0, where rel is
            # undefined; they are left out (rel's interval is conditional on a positive gap).
            good = gap_b > 0
            rel_lo, rel_hi = np.percentile(gain_b[good] / gap_b[good], q)
            entry.update(rel=normalise(mean[k], mean[zero], mean[full]), rel_low=float(rel_lo), rel_high=float(rel_hi))
        rows[k] = entry
    return {"gap": gap, "gap_low": gap_lo, "gap_high": gap_hi, "gap_verdict": verdict, "level": level,
            "windows": N, "resamples": resamples, "rows": rows}


def score_panels(spec: ActgenSpec, protocol: dict, records: dict[str, dict]) -> tuple[dict, list[str]]:
    """{panel id: {metric: relative_scores(...)}} over each panel's rows that have a current record,
    for the panels whose two references have one and whose rows share the references' windows; plus
    notes saying why the other panels are not scored."""
    scores, notes = {}, []
    for panel in spec.panels:
        have = [rid for rid in panel.rows if rid in records]
        if panel.zero not in records or panel.full not in records:
            notes.append(f"{panel.name}: relative scores need both references ({panel.zero}, {panel.full}).")
            continue
        ids = {rid: sum((records[rid]["metrics"]["domains"][d]["window_ids"] for d in panel.eval_domains), [])
               for rid in have}
        bad = [rid for rid in have if ids[rid] != ids[panel.zero]]
        if bad:
            notes.append(f"{panel.name}: rows {bad} were evaluated on other windows than {panel.zero!r}; "
                         f"no relative scores (re-run them)")
            continue
        scores[panel.id] = {m: relative_scores({rid: per_window(records[rid], panel, m) for rid in have}, panel.zero,
                                               panel.full, resamples=protocol["bootstrap"], level=protocol["level"],
                                               seed=protocol["seed"]) for m in METRICS}
    return scores, notes


def per_window(record: dict, panel: Panel, metric: str) -> np.ndarray:
    """A record's (N,) per-window values of `metric` over the panel's evaluation domains, in order."""
    d = record["metrics"]["domains"]
    return np.concatenate([np.asarray(d[dom][f"{metric}_per_window"], np.float64) for dom in panel.eval_domains])


# --------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class ClaimVerdict:
    claim: ActgenClaim
    verdict: str
    value: float | None = None  # the gain (metric units) or rel (fraction)
    low: float | None = None
    high: float | None = None
    windows: int | None = None
    resamples: int | None = None
    level: float | None = None
    reason: str = ""  # why "not evaluated"


def evaluate_claims(spec: ActgenSpec, scores: dict, missing: dict[str, str] | None = None) -> list[ClaimVerdict]:
    """Every claim of the spec on `score_panels`' scores; "not evaluated" (with the reason) where a row
    has no current result, a panel is not scored, or — for `rel_above` — the panel's gap is not
    reproduced. Never a guessed number."""
    out, missing = [], missing or {}
    for c in spec.claims:
        s = scores.get(c.panel, {}).get(c.metric)
        if s is None or c.row not in s["rows"]:
            need = [c.row] if s is not None else [rid for rid in spec.claim_rows(c) if rid in missing]
            why = f"no current result: {', '.join(need)}" if need else f"panel {c.panel} not scored"
            out.append(ClaimVerdict(c, NOT_EVALUATED, reason=why))
            continue
        e, common = s["rows"][c.row], {"windows": s["windows"], "resamples": s["resamples"], "level": s["level"]}
        if c.expect == "gain_above":
            out.append(ClaimVerdict(c, decide_above(e["gain_low"], e["gain_high"], c.threshold), e["gain"],
                                    e["gain_low"], e["gain_high"], **common))
        elif s["gap_verdict"] != REPRODUCED:
            out.append(ClaimVerdict(c, NOT_EVALUATED, reason=f"gap {s['gap_verdict']}: rel undefined", **common))
        else:
            out.append(ClaimVerdict(c, decide_above(e["rel_low"], e["rel_high"], c.threshold), e["rel"],
                                    e["rel_low"], e["rel_high"], **common))
    return out


def _paper_rel(spec: ActgenSpec, c: ActgenClaim) -> float | None:
    """The paper's rel (a fraction) for a rel_above claim, as its text states it; None otherwise."""
    v = spec.spec.row(c.row).paper.get(f"{c.metric}_rel") if c.expect == "rel_above" else None
    return None if v is None else v / 100


def _describe(spec: ActgenSpec, r: ClaimVerdict) -> str:
    """E.g. "psnr rel. actions_10h = 48% [31%, 66%] (95% paired bootstrap, N = 128 windows, …; expect > 50%)"."""
    c = r.claim
    panel = next(p for p in spec.panels if p.id == c.panel)
    if c.expect == "gain_above":
        what, fmt = f"{c.metric} gain {c.row} − {panel.zero}", (lambda x: f"{x:+.4g}{UNITS[c.metric]}")
        expect = f"expect > {c.threshold:g}{UNITS[c.metric]}"
    else:
        what, fmt = f"{c.metric} rel. {c.row}", (lambda x: f"{100 * x:.0f}%")
        expect = f"expect > {100 * c.threshold:g}%"
    if r.value is None:
        return f"{what} = — ({expect})"
    return (f"{what} = {fmt(r.value)} [{fmt(r.low)}, {fmt(r.high)}] ({100 * r.level:g}% paired bootstrap, "
            f"N = {r.windows} windows, {r.resamples} resamples; {expect})")


def render_claims(spec: ActgenSpec, profile: str, results: list[ClaimVerdict]) -> str:
    """claims.md: one line per claim — verdict, value with its interval, N, the paper's value."""
    lines = [f"# Claims of {spec.spec.experiment} ({spec.spec.path.name} v{spec.spec.version}), profile {profile}", "",
             "Generated by `dreamer4 actgen table` from result files only. Rules (panel, row, metric, expectation, "
             "threshold; the protocol's level) are the spec's `claims`, fixed before the run; a verdict is read off "
             "the paired-bootstrap percentile interval over windows: reproduced when it lies wholly above the "
             "threshold, contradicted when wholly below, inconclusive otherwise (docs/actgen.md \"Verdicts\"). "
             "Gain = m(row) − m(no actions); rel. = gain / gain of the all-action row, defined only when that gap "
             "is reproduced (otherwise \"not evaluated\").", "",
             "One training seed per row: the intervals cover evaluation noise only (which windows, the generation "
             "noise), not training noise.", ""]
    for r in results:
        verdict = f"not evaluated ({r.reason})" if r.verdict == NOT_EVALUATED else r.verdict
        line = f"- **{verdict}** — {r.claim.name}: {_describe(spec, r)}"
        paper = _paper_rel(spec, r.claim)
        if paper is not None:
            line += f" · paper: {100 * paper:g}% ({decide_above(paper, paper, r.claim.threshold)})"
        lines.append(line)
    counts = {v: sum(r.verdict == v for r in results) for v in VERDICTS}
    lines += ["", "Summary: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + f" (of {len(results)})."]
    return "\n".join(lines) + "\n"


def claims_csv(spec: ActgenSpec, results: list[ClaimVerdict]) -> str:
    """claims.csv: the claims' verdicts and intervals as raw numbers (what the scorecard reads)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CLAIMS_CSV_HEADER)
    for r in results:
        c = r.claim
        cells = [c.id, c.name, c.panel, c.row, c.metric, c.expect, c.threshold, r.verdict, r.value, r.low, r.high,
                 r.level, r.windows, r.resamples, _paper_rel(spec, c), r.reason, spec.spec.version]
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in cells])
    return buf.getvalue()


# --------------------------------------------------------------------------- table


def _pct(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{100 * x:.0f}%"


def _share(x: float) -> str:
    """A share in percent with enough digits for small shares: 0.39%, 3.9%, 39%, 100%."""
    v = 100 * x
    return "0%" if v == 0 else f"{v:.0f}%" if v >= 10 else f"{v:.1f}%" if v >= 1 else f"{v:.2f}%"


def _labels_cell(lab: dict) -> str:
    doms = "" if set(lab["domains_nominal"]) == set(DOMAINS) else f" ({', '.join(lab['domains_nominal'])} only)"
    return f"{lab['episodes']}/{lab['train_episodes']} ep., {_share(lab['frac_realised'])} of frames{doms}"


def _paper_hours(paper: dict) -> str:
    h = paper.get("hours")
    return "overworld only" if h is None else f"{h:g} of {TOTAL_HOURS} h ({_share(h / TOTAL_HOURS)})"


def models_note(record: dict) -> str | None:
    """How the rows' models were made, from a result file: each training stage's objective and
    steps, the tokenizer (the shipped bundle's, by sha256, or trained here), the sampler; None for a
    record without its config."""
    if "config" not in record:
        return None
    m, cfg = record["metrics"], record["config"]
    configs = {name: s["config"] for name, s in record.get("stages", {}).items()} | {"dynamics": cfg}
    steps = m["train"].get("stages") or {"dynamics": {"steps": m["train"].get("steps")}}

    def objective(c: dict) -> str:
        o = c["objective"]
        name = "shortcut forcing" if o["shortcut"] else "diffusion forcing"
        return name + (" + context skip" if c["dynamics"].get("context_skip") else "")

    stages = " → ".join(f"{name} ({steps[name]['steps']:,} steps, {objective(configs[name])})"
                        for name in configs if name in steps)
    tok = m["tokenizer"]
    trained = tok.get("step")
    where = (f"the shipped golden tokenizer (sha256 {tok['sha256'][:12]})" if tok.get("sha256")
             else "a tokenizer trained here" + (f" ({trained:,} steps)" if trained else ""))
    s = cfg["sampling"]
    sampler = "mean prediction" if s.get("mean") else f"sampled, K = {s['steps']}"
    return (f"Models: every row's dynamics model starts from scratch: {stages}, on {where}; generations {sampler}, "
            f"context signal {s['context_signal']:g}.")


def build_table(spec: ActgenSpec, profile: str, rows: list[ResolvedRow], records: dict[str, dict],
                missing: dict[str, str]):
    """One line per (panel, row): labels, absolute PSNR / SSIM, relative scores with their intervals
    (or why they are undefined), the paper's relative scores (a `dreamer4.report.tables.Table`); the
    notes give each panel's gap with its interval and verdict."""
    from dreamer4.report.tables import DASH, Table, hardware

    protocol = spec.protocol_at(profile)
    by_id = {r.id: r for r in rows}
    header = ["Experiment", "Model", "Actions (paper)", "Actions (ours)", "Eval", "N", "PSNR", "SSIM",
              "PSNR rel.", "SSIM rel.", "Paper PSNR rel.", "Paper SSIM rel."]
    csv_header = ["panel", "id", "model", "paper_hours", "labelled_episodes", "train_episodes", "labelled_frac",
                  "eval_domains", "windows"] + [f"{m}{s}" for m in METRICS
                                                for s in ("", "_rel", "_rel_low", "_rel_high", "_gap", "_gap_low",
                                                          "_gap_high", "_gap_verdict")] + ["paper_psnr_rel",
                                                                                           "paper_ssim_rel"]
    scores, notes = score_panels(spec, protocol, records)
    level = f"{100 * protocol['level']:g}%"
    cells, raw = [], []
    for panel in spec.panels:
        evald = "+".join(panel.eval_domains)
        rel = scores.get(panel.id, {})
        for m, r in rel.items():
            notes.append(f"{panel.name}, {m.upper()}: gap all − no actions = {r['gap']:+.4g}{UNITS[m]} "
                         f"[{r['gap_low']:+.4g}, {r['gap_high']:+.4g}] ({level} paired-bootstrap interval over "
                         f"{r['windows']} windows, {r['resamples']} resamples): {r['gap_verdict']}.")
        for rid in panel.rows:
            row, rec = by_id[rid], records.get(rid)
            met = rec["metrics"] if rec else None
            line = [panel.name, row.name, _paper_hours(row.paper)]
            line.append(_labels_cell(met["labels"]) if met else DASH)
            line.append(evald)
            n = sum(met["domains"][d]["windows"] for d in panel.eval_domains) if met else None
            line.append(str(n) if n is not None else DASH)
            vals = {m: float(np.mean(per_window(rec, panel, m))) if met else None for m in METRICS}
            line += [f"{vals['psnr']:.2f}" if met else DASH, f"{vals['ssim']:.3f}" if met else DASH]
            raw_m = []
            for m in METRICS:
                r = rel.get(m)
                e = r["rows"].get(rid) if r else None
                if rid == panel.zero and met:
                    line.append("0% (ref.)")
                elif rid == panel.full and met:
                    line.append("100% (ref.)")
                elif e is None:
                    line.append(DASH)
                elif r["gap_verdict"] != REPRODUCED:
                    line.append(f"undefined: gap {r['gap_verdict']}")
                else:
                    line.append(f"{_pct(e['rel'])} [{_pct(e['rel_low'])}, {_pct(e['rel_high'])}]")
                raw_m += [vals[m], e["rel"] if e else None, e["rel_low"] if e else None, e["rel_high"] if e else None]
                raw_m += [r[k] for k in ("gap", "gap_low", "gap_high", "gap_verdict")] if r else [None] * 4
            paper = row.paper
            for m in METRICS:
                v = paper.get(f"{m}_rel")
                tag = " (def.)" if rid in (panel.zero, panel.full) else ""
                line.append(f"{v:g}%{tag}" if v is not None else "n/a (figure only)")
            cells.append(line)
            lab = met["labels"] if met else {}
            raw.append([panel.id, rid, row.name, paper.get("hours"), lab.get("episodes"), lab.get("train_episodes"),
                        lab.get("frac_realised"), evald, n] + raw_m + [paper.get("psnr_rel"), paper.get("ssim_rel")])
    notes.append(f"Gap verdict: reproduced (action labels help) when its {level} interval lies wholly above 0, "
                 f"contradicted when wholly below, inconclusive otherwise. Rel. = (m − m_none)/(m_all − m_none) "
                 f"with its {level} paired-bootstrap interval over windows, shown only when the gap is reproduced "
                 f"(undefined where the gap may be ≤ 0). Claims: claims.md.")

    recs = [records[r.id] for r in rows if r.id in records]
    same = {}
    for r in recs:
        same.setdefault(tuple(r["metrics"]["labels"]["files"]), []).append(r["row"]["id"])
    for group in same.values():
        if len(group) > 1:
            notes.append(f"Rows {', '.join(group)} labelled the same episodes at this scale (labels go to whole "
                         f"episodes, the prefix nearest to the nominal fraction): they trained on identical data.")
    if recs:
        m0, p0 = recs[0]["metrics"], recs[0]["protocol"]
        ceil = "; ".join(f"{d} {c['psnr']:.2f} dB / {c['ssim']:.3f}" for d, c in m0["ceiling"].items())
        notes.append(f"Ours: profile {profile}; {p0['horizon']}-step generations after {p0['context']} context "
                     f"frames from holdout episodes, ground-truth actions, decoded by the tokenizer, PSNR/SSIM per "
                     f"frame on uint8 against the recorded frames; N = holdout windows ({p0['windows']} per domain, "
                     f"the same windows and noise for every model); the no-action model is evaluated unlabeled. "
                     f"Tokenizer ceiling (true latents decoded): {ceil}.")
        if note := models_note(recs[0]):
            notes.append(note)
        notes.append("One training seed per row: the intervals cover evaluation noise only (windows, generation "
                     "noise), not training noise.")
        notes.append("; ".join(hardware(recs)) + ".")
    notes.append(f"Paper (§4.3): VPT, {TOTAL_HOURS} h; 16-step generations given 320 context frames; its "
                 f"extrapolation is evaluated on the Nether and End. Only values the text states are shown; "
                 f"the figure's other values are not in the LaTeX source (n/a).")
    if missing:
        notes.append(f"{DASH} = no current result ({'; '.join(f'{k}: {v}' for k, v in missing.items())}). "
                     f"Run `dreamer4 actgen run --profile {profile}`.")
    return Table(title=f"{spec.spec.experiment} ({spec.spec.path.name} v{spec.spec.version}), profile {profile}",
                 header=header, rows=cells, csv_header=csv_header, csv_rows=raw, notes=notes)


def write_tables(profile: str, spec_path: str | Path = SPEC_PATH, results_root: str | Path = "results",
                 overrides: Iterable[str] = ()) -> dict[str, Path]:
    """Write table.md / table.csv / table.tex and claims.md / claims.csv from the result files that are
    current (rows that are not current are dashes; claims needing them are "not evaluated")."""
    from dreamer4.report.tables import to_csv, to_latex, to_markdown

    spec = load_actgen_spec(spec_path)
    protocol = spec.protocol_at(profile)
    rows = resolve_actgen(spec, profile, overrides, check=False)
    records, missing = {}, {}
    for row in rows:
        record = read_result(result_path(results_root, spec.spec, profile, row.id))
        why = current(record, row, spec, protocol)
        if why is None:
            records[row.id] = record
        else:
            missing[row.id] = why
    table = build_table(spec, profile, rows, records, missing)
    claims = evaluate_claims(spec, score_panels(spec, protocol, records)[0], missing)
    out = results_dir(results_root, spec.spec, profile)
    tex = to_latex(table).replace("dreamer4 cascade table", "dreamer4 actgen table")
    return {"md": atomic_write_text(out / "table.md", to_markdown(table)),
            "csv": atomic_write_text(out / "table.csv", to_csv(table)),
            "tex": atomic_write_text(out / "table.tex", tex),
            "claims_md": atomic_write_text(out / "claims.md", render_claims(spec, profile, claims)),
            "claims_csv": atomic_write_text(out / "claims.csv", claims_csv(spec, claims))}
