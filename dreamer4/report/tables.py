"""Tables from result files only → `results/<experiment>/<profile>/table.{md,csv,tex}` (+ claims.md).

`make table-ablations`'s table (tab:ablations): per row our train-step seconds, inference FPS and
FVD with N (FVD chunks) beside the paper's three numbers, and each value's ratio to the first row,
ours and the paper's — ratios travel across machines, seconds do not. Row order, names and the
paper's numbers come from the spec; our numbers only from the result files that are current for
the spec at this profile (same config hash and spec version, see
`dreamer4.experiments.cascade.staleness`). A row without one renders as "—" (empty in the CSV)
with a note saying why; nothing is ever filled in.

Sweep specs (`ablations/nfe.yaml`) render as one line per sweep value with one column per row.

The CSV holds raw numbers (for notebooks and figure scripts); Markdown and LaTeX hold the
formatted cells "value (×ratio)".
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from dreamer4.experiments.results import aggregate, load_results, results_dir, row_path, spec_relpath
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import ResolvedRow, Spec, load_spec
from dreamer4.io import atomic_write_json, atomic_write_text
from dreamer4.report import claims as claims_mod
from dreamer4.report.paper import HARDWARE

DASH = "—"
LABELS = {"train_step_s": "Train step s", "fps": "FPS", "fvd": "FVD", "kvd": "KVD"}
FORMATS = {"train_step_s": "{:.2f}", "fps": "{:.1f}", "fvd": "{:.0f}", "kvd": "{:.1f}"}


@dataclass
class Table:
    """A rendered table: `header` and `rows` of display cells (md/tex), `csv_header` and `csv_rows`
    of raw values (None = missing), and notes printed under it."""

    title: str
    header: list[str]
    rows: list[list[str]]
    csv_header: list[str]
    csv_rows: list[list]
    notes: list[str] = field(default_factory=list)


def _fmt(metric: str, value: float | None) -> str:
    return DASH if value is None else FORMATS[metric].format(value)


def _ratio(value: float | None, first: float | None) -> float | None:
    if value is None or first is None or first == 0:
        return None
    return value / first


def _cell(metric: str, value: float | None, ratio: float | None, half: float | None = None) -> str:
    if value is None:
        return DASH
    ci = f" ± {FORMATS[metric].format(half)}" if half is not None else ""
    return _fmt(metric, value) + ci + (f" (×{ratio:.2f})" if ratio is not None else "")


def hardware(records: Iterable[dict]) -> list[str]:
    """Distinct machines the records were measured on, as one line each."""
    seen: dict[str, list[str]] = {}
    for rec in records:
        m = rec.get("provenance", {}).get("machine", {})
        device = rec.get("metrics", {}).get("device")
        parts = []
        if m.get("gpu"):
            parts.append(f"GPU {m['gpu']}")
        parts.append(f"CPU {m.get('cpu', '?')} ({m.get('cpu_count', '?')} cores, "
                     f"{m.get('torch_threads', '?')} torch threads)")
        if device and device != "cpu" and not m.get("gpu"):
            parts.append(f"device {device}")
        seen.setdefault(", ".join(parts), []).append(rec.get("row", {}).get("id", "?"))
    if len(seen) <= 1:
        return list(seen)
    return [f"{line} [rows {', '.join(ids)}]" for line, ids in seen.items()]


def _precisions(records: Iterable[dict]) -> str:
    found = sorted({str((r.get("provenance", {}).get("precision") or {}).get("resolved", "?")) for r in records})
    return ", ".join(found)


def _commits(records: Iterable[dict]) -> str:
    commits = sorted({f"{(r.get('code_version') or {}).get('git_commit') or '?'}"[:10]
                      + ("+dirty" if (r.get("code_version") or {}).get("git_dirty") else "") for r in records})
    return ", ".join(commits)


def _missing_notes(spec: Spec, profile: str, rows: list[ResolvedRow], missing: dict[str, str]) -> list[str]:
    if not missing:
        return []
    ids = [r.id for r in rows if r.id in missing]
    by_reason: dict[str, list[str]] = {}
    for rid in ids:
        by_reason.setdefault(missing[rid], []).append(rid)
    why = "; ".join(f"{reason}: {', '.join(rids)}" for reason, rids in by_reason.items())
    return [f"{DASH} = no current result ({why}). Run `dreamer4 cascade run --spec {spec_relpath(spec.path)} "
            f"--profile {profile} --rows {','.join(ids)}`."]


def cascade_table(spec: Spec, profile: str, rows: list[ResolvedRow], records: dict[str, dict],
                  missing: dict[str, str]) -> Table:
    """Rows × (ours, ratios to row 1, N, paper, paper ratios)."""
    metrics = list(spec.metrics)
    ours = {r.id: records[r.id]["metrics"] for r in rows if r.id in records}
    first_id = rows[0].id
    first_ours = ours.get(first_id, {})
    first_paper = rows[0].paper
    has_fvd = "fvd" in metrics
    paper_metrics = [m for m in metrics if any(r.paper.get(m) is not None for r in rows)]
    header = ["Model"] + [LABELS[m] for m in metrics] + ["S"] + (["N"] if has_fvd else []) \
        + [f"Paper {LABELS[m]}" for m in paper_metrics]
    csv_header = ["id", "model"] + metrics + [f"{m}_ci95" for m in metrics] + ["seeds"] \
        + (["fvd_chunks"] if has_fvd else []) + [f"{m}_ratio" for m in metrics] \
        + [f"paper_{m}" for m in paper_metrics] + [f"paper_{m}_ratio" for m in paper_metrics]
    cells, raw = [], []
    for r in rows:
        m = ours.get(r.id)
        values = [m.get(k) if m else None for k in metrics]
        halves = [m.get(f"{k}_ci95") if m else None for k in metrics]
        ratios = [_ratio(v, first_ours.get(k)) for v, k in zip(values, metrics)]
        paper = [r.paper.get(k) for k in paper_metrics]
        paper_ratios = [_ratio(v, first_paper.get(k)) for v, k in zip(paper, paper_metrics)]
        n = m.get("fvd_chunks") if m and has_fvd else None
        S = len(records[r.id]["seeds"]) if r.id in records else None
        cells.append([r.name] + [_cell(k, v, q, h) for k, v, q, h in zip(metrics, values, ratios, halves)]
                     + [str(S) if S else DASH] + ([str(n) if n is not None else DASH] if has_fvd else [])
                     + [_cell(k, v, q) for k, v, q in zip(paper_metrics, paper, paper_ratios)])
        raw.append([r.id, r.name] + values + halves + [S] + ([n] if has_fvd else []) + ratios + paper + paper_ratios)

    recs = [records[r.id] for r in rows if r.id in records]
    notes = [f"Ours: mean over S seeds ± the half-width of its 95% t-interval over seeds; ratios (×) are to "
             f"the first row ({rows[0].name}), ours and the paper's; compare ratios, not seconds, across "
             f"machines. Verdicts use the paired per-seed ratios (claims.md)."]
    if recs:
        notes.append(f"Ours: profile {profile}; " + "; ".join(hardware(recs)) + f"; precision "
                     f"{_precisions(recs)}; code {_commits(recs)}.")
        retimed = [rec["retimed"] for rec in recs if rec.get("retimed")]
        if retimed:
            prov = retimed[0].get("provenance") or {}
            cpu = (prov.get("machine") or {}).get("cpu", "?")
            notes.append(f"FPS: re-timed after training from the rows' checkpoints in one process (`dreamer4 cascade "
                         f"retime`; {len(retimed)} of {len(recs)} rows; code {_commits([{'code_version': prov}])}, "
                         f"CPU {cpu}), in place of the FPS timed during the run.")
        budget = spec.budget.get(profile)
        if budget is not None:
            notes.append(f"Training: an equal compute budget of {budget:.3g} FLOPs per row (steps = budget / the "
                         f"row's FLOPs per step: " + ", ".join(f"{r.id} {r.config.train.steps}" for r in rows) + ").")
        if has_fvd:
            ids = sorted({rec["metrics"].get("fvd_extractor", "?") for rec in recs})
            notes.append(f"Our FVD/KVD: N = generated 16-frame chunks over all seeds of a row (column N), features "
                         f"{', '.join(ids)}; FVD at small N is biased upward (KVD is not), so compare rows at "
                         f"equal N.")
    if first_id not in ours and recs:
        notes.append(f"Our ratios need the first row ({first_id}), which has no result.")
    notes.append(HARDWARE.get(spec.experiment, "paper: see the paper for its protocol") + ".")
    notes += _missing_notes(spec, profile, rows, missing)
    return Table(title=f"{spec.experiment} ({spec.path.name} v{spec.version}), profile {profile}",
                 header=header, rows=cells, csv_header=csv_header, csv_rows=raw, notes=notes)


def sweep_table(spec: Spec, profile: str, rows: list[ResolvedRow], records: dict[str, dict],
                missing: dict[str, str]) -> Table:
    """One line per sweep value, one column per (row, metric) and the row's N."""
    key = spec.sweep.key
    has_fvd = "fvd" in spec.metrics
    header, csv_header = [key], [key]
    for r in rows:
        for m in spec.metrics:
            header.append(f"{r.name} {LABELS[m]}")
            csv_header.append(f"{r.id}_{m}")
        if has_fvd:
            header.append(f"{r.name} N")
            csv_header.append(f"{r.id}_fvd_chunks")
    points = {r.id: {str(p["value"]): p for p in records[r.id]["metrics"]["sweep"]} for r in rows if r.id in records}
    cells, raw = [], []
    for value in spec.sweep.values:
        line, line_raw = [str(value)], [value]
        for r in rows:
            p = points.get(r.id, {}).get(str(value))
            for m in spec.metrics:
                v = p.get(m) if p else None
                line.append(_fmt(m, v))
                line_raw.append(v)
            if has_fvd:
                n = p.get("fvd_chunks") if p else None
                line.append(str(n) if n is not None else DASH)
                line_raw.append(n)
        cells.append(line)
        raw.append(line_raw)
    recs = [records[r.id] for r in rows if r.id in records]
    notes = []
    if recs:
        notes.append(f"Ours: profile {profile}; " + "; ".join(hardware(recs)) + f"; code {_commits(recs)}.")
    notes += _missing_notes(spec, profile, rows, missing)
    return Table(title=f"{spec.experiment} ({spec.path.name} v{spec.version}), profile {profile}",
                 header=header, rows=cells, csv_header=csv_header, csv_rows=raw, notes=notes)


# --------------------------------------------------------------------------- formats


def to_markdown(t: Table) -> str:
    def line(cells):
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    out = [f"# {t.title}", "", line(t.header), "|" + "|".join([":---"] + ["---:"] * (len(t.header) - 1)) + "|"]
    out += [line(r) for r in t.rows]
    out += [""] + [f"- {n}" for n in t.notes]
    return "\n".join(out) + "\n"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(t.csv_header)
    for r in t.csv_rows:
        w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
    return buf.getvalue()


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def tex_escape(s: str) -> str:
    s = "".join(_TEX.get(ch, ch) for ch in s)
    return s.replace("×", r"$\times$").replace(DASH, "---").replace("≤", r"$\le$").replace("±", r"$\pm$")


def to_latex(t: Table) -> str:
    cols = "l" + "r" * (len(t.header) - 1)
    out = [f"% {t.title} -- generated by `dreamer4 cascade table` from result files; do not edit.",
           r"\begin{tabular}{" + cols + "}", r"\toprule",
           " & ".join(tex_escape(h) for h in t.header) + r" \\", r"\midrule"]
    out += [" & ".join(tex_escape(c) for c in r) + r" \\" for r in t.rows]
    out += [r"\bottomrule", r"\end{tabular}"]
    out += [f"% {tex_escape(n)}" for n in t.notes]
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- entry point


def build(spec: Spec, profile: str, results_root: str | Path = "results", overrides: Iterable[str] = ()):
    """(table, claims markdown or None, {row id: seed aggregate}) for `spec` at `profile`, from its
    result files."""
    rows = resolve(spec, profile, overrides, check=False)  # hashes only; the run validated the rows
    by_seed, missing = load_results(spec, profile, rows, results_root)
    records = {rid: aggregate(spec, seeds) for rid, seeds in by_seed.items()}
    table = (sweep_table if spec.sweep else cascade_table)(spec, profile, rows, records, missing)
    claims_md = None
    if spec.claims:
        ours = claims_mod.evaluate_claims(spec, claims_mod.values_from_records(spec, by_seed))
        paper_values = claims_mod.values_from_paper(spec)
        paper = claims_mod.evaluate_claims(spec, paper_values, exact=True) if paper_values else None
        seeds = spec.seeds_at(profile)
        note = f"Seeds per row: {len(seeds)} ({', '.join(map(str, seeds))})."
        if "fvd" in spec.metrics and records:
            n = sorted({rec["metrics"].get("fvd_chunks") // max(len(rec["seeds"]), 1) for rec in records.values()
                        if isinstance(rec["metrics"].get("fvd_chunks"), int)} if not spec.sweep else set())
            if n:
                note += f" FVD/KVD: N = {', '.join(map(str, n))} generated chunks per seed."
        claims_md = claims_mod.render_claims(spec, profile, ours, paper, note)
    return table, claims_md, records


def write_tables(spec_path: str | Path, profile: str, results_root: str | Path = "results",
                 overrides: Iterable[str] = ()) -> dict[str, Path]:
    """Write table.md / table.csv / table.tex (and claims.md) next to the result files, and each row's
    seed aggregate `<row id>.json` (what figures read)."""
    spec = load_spec(spec_path)
    table, claims_md, records = build(spec, profile, results_root, overrides)
    out = results_dir(results_root, spec, profile)
    paths = {
        "md": atomic_write_text(out / "table.md", to_markdown(table)),
        "csv": atomic_write_text(out / "table.csv", to_csv(table)),
        "tex": atomic_write_text(out / "table.tex", to_latex(table)),
    }
    for rid, record in records.items():
        atomic_write_json(row_path(results_root, spec, profile, rid), record)
    if claims_md is not None:
        paths["claims"] = atomic_write_text(out / "claims.md", claims_md)
    return paths
