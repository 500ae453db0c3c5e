"""The action-generalization table (`fig:actgen`'s numbers; `dreamer4 actgen table`) from the result
files alone: relative scores with a paired bootstrap over windows, "not resolved at this scale" when
the reference gap is within the evaluation noise, the paper's stated values beside ours.
The spec and the current-result rule are `dreamer4.experiments.actgen_spec`, the runner that writes
the result files `dreamer4.experiments.actgen` (never imported here); docs/actgen.md.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

import numpy as np

from dreamer4.data.episodes import DOMAINS
from dreamer4.experiments.actgen_spec import (
    METRICS,
    SPEC_PATH,
    TOTAL_HOURS,
    ActgenSpec,
    current,
    load_actgen_spec,
    resolve_actgen,
)
from dreamer4.experiments.cascade import read_result, result_path, results_dir
from dreamer4.experiments.spec import ResolvedRow
from dreamer4.io import atomic_write_text

NOT_RESOLVED = "not resolved at this scale"


# --------------------------------------------------------------------------- normalisation


def normalise(m: float, m0: float, m100: float) -> float:
    """fig:actgen's relative score: 0 at the no-action model, 1 at the all-action model."""
    return (m - m0) / (m100 - m0)


def resolved(gap: float, se: float, sigma: float) -> bool:
    """Is the reference gap m100 − m0 distinguishable from noise: positive and > sigma · se?"""
    return bool(gap > 0 and gap > sigma * se)


def relative_scores(per_window: dict[str, np.ndarray], zero: str, full: str, *, resamples: int, sigma: float,
                    seed: int = 0, level: float = 0.95) -> dict:
    """Relative scores of every row in `per_window` ({row: (N,) per-window metric}, the same windows
    in the same order for every row) with a paired bootstrap over windows.

    Returns {"gap", "gap_se", "resolved", "windows", "resamples", "rows": {row: {"mean", "rel",
    "rel_low", "rel_high"}}}; rel and its interval are None when the gap is not resolved."""
    vals = {k: np.asarray(v, np.float64) for k, v in per_window.items()}
    N = len(vals[zero])
    for k, v in vals.items():
        if v.shape != (N,):
            raise ValueError(f"row {k!r} has {v.shape} per-window values, the zero row {zero!r} has ({N},)")
    idx = np.random.default_rng(seed).integers(N, size=(resamples, N))
    boot = {k: v[idx].mean(1) for k, v in vals.items()}  # (resamples,)
    mean = {k: float(v.mean()) for k, v in vals.items()}
    gap, gap_b = mean[full] - mean[zero], boot[full] - boot[zero]
    se = float(gap_b.std(ddof=1)) if resamples > 1 else 0.0
    ok = resolved(gap, se, sigma)
    rows = {}
    q = (100 * (1 - level) / 2, 100 * (1 + level) / 2)
    for k in vals:
        entry = {"mean": mean[k], "rel": None, "rel_low": None, "rel_high": None}
        if ok:
            good = gap_b > 0
            rel_b = (boot[k][good] - boot[zero][good]) / gap_b[good]
            lo, hi = np.percentile(rel_b, q) if len(rel_b) else (math.nan, math.nan)
            entry.update(rel=normalise(mean[k], mean[zero], mean[full]), rel_low=float(lo), rel_high=float(hi))
        rows[k] = entry
    return {"gap": gap, "gap_se": se, "resolved": ok, "windows": N, "resamples": resamples, "rows": rows}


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


def build_table(spec: ActgenSpec, profile: str, rows: list[ResolvedRow], records: dict[str, dict],
                missing: dict[str, str]):
    """One line per (panel, row): labels, absolute PSNR / SSIM, relative scores or "not resolved",
    the paper's relative scores (a `dreamer4.report.tables.Table`)."""
    from dreamer4.report.tables import DASH, Table, hardware

    protocol = spec.protocol_at(profile)
    by_id = {r.id: r for r in rows}
    header = ["Experiment", "Model", "Actions (paper)", "Actions (ours)", "Eval", "N", "PSNR", "SSIM",
              "PSNR rel.", "SSIM rel.", "Paper PSNR rel.", "Paper SSIM rel."]
    csv_header = ["panel", "id", "model", "paper_hours", "labelled_episodes", "train_episodes", "labelled_frac",
                  "eval_domains", "windows"] + [f"{m}{s}" for m in METRICS
                                                for s in ("", "_rel", "_rel_low", "_rel_high", "_gap", "_gap_se",
                                                          "_resolved")] + ["paper_psnr_rel", "paper_ssim_rel"]
    cells, raw, notes = [], [], []
    for panel in spec.panels:
        have = [rid for rid in panel.rows if rid in records]
        evald = "+".join(panel.eval_domains)

        def per_window(rid: str, m: str) -> np.ndarray:
            d = records[rid]["metrics"]["domains"]
            return np.concatenate([np.asarray(d[dom][f"{m}_per_window"]) for dom in panel.eval_domains])

        ids = {rid: sum((records[rid]["metrics"]["domains"][d]["window_ids"] for d in panel.eval_domains), [])
               for rid in have}
        refs_ok = panel.zero in records and panel.full in records
        rel: dict[str, dict] = {}
        if refs_ok:
            bad = [rid for rid in have if ids[rid] != ids[panel.zero]]
            if bad:
                notes.append(f"{panel.name}: rows {bad} were evaluated on other windows than {panel.zero!r}; "
                             f"no relative scores (re-run them)")
                refs_ok = False
        if refs_ok:
            for m in METRICS:
                rel[m] = relative_scores({rid: per_window(rid, m) for rid in have}, panel.zero, panel.full,
                                         resamples=protocol["bootstrap"], sigma=protocol["sigma"], seed=protocol["seed"])
                r = rel[m]
                unit = " dB" if m == "psnr" else ""
                verdict = "resolved" if r["resolved"] else NOT_RESOLVED
                notes.append(f"{panel.name}, {m.upper()}: gap all − no actions = {r['gap']:.4g}{unit} ± "
                             f"{r['gap_se']:.2g} (bootstrap SE over {r['windows']} windows, {r['resamples']} "
                             f"resamples; needs > {protocol['sigma']:g} SE): {verdict}.")
        else:
            notes.append(f"{panel.name}: relative scores need both references ({panel.zero}, {panel.full}).")
        for rid in panel.rows:
            row, rec = by_id[rid], records.get(rid)
            met = rec["metrics"] if rec else None
            line = [panel.name, row.name, _paper_hours(row.paper)]
            line.append(_labels_cell(met["labels"]) if met else DASH)
            line.append(evald)
            n = sum(met["domains"][d]["windows"] for d in panel.eval_domains) if met else None
            line.append(str(n) if n is not None else DASH)
            vals = {m: float(np.mean(per_window(rid, m))) if met else None for m in METRICS}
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
                elif not r["resolved"]:
                    line.append(NOT_RESOLVED)
                else:
                    line.append(f"{_pct(e['rel'])} [{_pct(e['rel_low'])}, {_pct(e['rel_high'])}]")
                raw_m += [vals[m], e["rel"] if e else None, e["rel_low"] if e else None, e["rel_high"] if e else None,
                          r["gap"] if r else None, r["gap_se"] if r else None, r["resolved"] if r else None]
            paper = row.paper
            for m in METRICS:
                v = paper.get(f"{m}_rel")
                tag = " (def.)" if rid in (panel.zero, panel.full) else ""
                line.append(f"{v:g}%{tag}" if v is not None else "n/a (figure only)")
            cells.append(line)
            lab = met["labels"] if met else {}
            raw.append([panel.id, rid, row.name, paper.get("hours"), lab.get("episodes"), lab.get("train_episodes"),
                        lab.get("frac_realised"), evald, n] + raw_m + [paper.get("psnr_rel"), paper.get("ssim_rel")])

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
        notes.append("Rel. = (m − m_none)/(m_all − m_none) with its paired-bootstrap 95% interval over windows; "
                     "one training seed per row, so training noise is not in the interval.")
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
    """Write table.md / table.csv / table.tex from the result files that are current."""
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
    out = results_dir(results_root, spec.spec, profile)
    tex = to_latex(table).replace("dreamer4 cascade table", "dreamer4 actgen table")
    return {"md": atomic_write_text(out / "table.md", to_markdown(table)),
            "csv": atomic_write_text(out / "table.csv", to_csv(table)),
            "tex": atomic_write_text(out / "table.tex", tex)}
