"""A reproduction beside the committed results: `dreamer4 cascade compare --results DIR [--against
results]` → `DIR/<experiment>/<profile>/reproduction.md` (docs/cascade.md "Reproducing into a
fresh folder").

Reads result files only. Per row and metric: the committed mean and the fresh mean over seeds, their
ratio (fresh / committed) with a 95% interval over the seeds both have (paired by seed: the same
seed draws the same noise), and whether the interval excludes 1. Per claim: both verdicts. Timings
(train step s, FPS) are machine-bound; compare them only when both ran on the same machine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from dreamer4.experiments.results import load_results, results_dir
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import SpecError, load_spec
from dreamer4.io import atomic_write_text
from dreamer4.report import claims as C

FORMATS = {"train_step_s": "{:.3f}", "fps": "{:.1f}", "fvd": "{:.0f}", "kvd": "{:.2f}"}


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def compare(spec_path: str | Path, profile: str, fresh_root: str | Path, committed_root: str | Path = "results",
            overrides: Iterable[str] = ()) -> tuple[str, dict]:
    """(Markdown, summary) of a fresh reproduction against the committed results."""
    spec = load_spec(spec_path)
    if spec.sweep:
        raise SpecError(f"{spec.path}: `cascade compare` handles specs without a sweep (this one sweeps "
                        f"{spec.sweep.key})")
    rows = resolve(spec, profile, overrides, check=False)
    ours, _ = load_results(spec, profile, rows, committed_root)
    fresh, missing = load_results(spec, profile, rows, fresh_root)
    lines = [f"# Reproduction of {spec.experiment} ({spec.path.name} v{spec.version}), profile {profile}", "",
             f"Fresh results `{fresh_root}` against the committed `{committed_root}`; ratio = fresh / committed "
             f"of the seed means, 95% interval over the seeds both have (paired by seed). \"same\" = the interval "
             f"contains ×1.00; timings compare only on one machine.", "",
             "| row | metric | committed | fresh | ratio [95%] | S | |", "|:---|:---|---:|---:|---:|---:|:---|"]
    summary = {"rows": 0, "differ": [], "missing": sorted(missing)}
    for row in rows:
        a, b = ours.get(row.id, {}), fresh.get(row.id, {})
        seeds = sorted(set(a) & set(b))
        if not seeds:
            lines.append(f"| {row.id} | — | {'—' if not a else len(a)} | {'—' if not b else len(b)} | no common seeds | 0 | |")
            continue
        summary["rows"] += 1
        for metric in spec.metrics:
            x = [a[s]["metrics"][metric] for s in seeds]
            y = [b[s]["metrics"][metric] for s in seeds]
            fmt = FORMATS.get(metric, "{:.3g}")
            if min(x) <= 0 or min(y) <= 0:
                cell, same = "ratio undefined", True
            else:
                iv = C.ratio_interval(y, x) if x != y else C.ratio_interval(y, x, exact=True)
                same = iv.lo <= 1.0 <= iv.hi
                cell = f"×{iv.ratio:.2f}" + ("" if iv.method in ("exact", "one seed", "no seed spread") else f" [{iv.lo:.2f}, {iv.hi:.2f}]")
                if x == y:
                    cell += " (bit-identical)"
            if not same:
                summary["differ"].append(f"{row.id}.{metric}")
            lines.append(f"| {row.id} | {metric} | {fmt.format(_mean(x))} | {fmt.format(_mean(y))} | {cell} | "
                         f"{len(seeds)} | {'same' if same else '**differs**'} |")
    if spec.claims:
        lines += ["", "| claim | committed | fresh |", "|:---|:---|:---|"]
        va, vb = C.values_from_records(spec, ours), C.values_from_records(spec, fresh)
        for ra, rb in zip(C.evaluate_claims(spec, va), C.evaluate_claims(spec, vb)):
            lines.append(f"| {ra.claim.claim} | {C.verdict_text(ra)} | {C.verdict_text(rb)} |")
    if missing:
        lines += ["", f"Fresh rows with missing seeds: {', '.join(f'{k} ({v})' for k, v in missing.items())}."]
    lines += ["", f"Summary: {summary['rows']} rows compared; {len(summary['differ'])} metrics differ beyond their "
                  f"interval{': ' + ', '.join(summary['differ']) if summary['differ'] else ''}."]
    return "\n".join(lines) + "\n", summary


def write_comparison(spec_path: str | Path, profile: str, fresh_root: str | Path, committed_root: str | Path = "results",
                     overrides: Iterable[str] = ()) -> Path:
    text, _ = compare(spec_path, profile, fresh_root, committed_root, overrides)
    spec = load_spec(spec_path)
    return atomic_write_text(results_dir(fresh_root, spec, profile) / "reproduction.md", text)
