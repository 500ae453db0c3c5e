"""`results/scorecard.md`: every claim of the paper's experiments with its verdict, interval, seeds,
N, commit, CPU and precision — read from result files only (`make scorecard`; `--check` fails when
the committed page differs from a fresh rendering).

Sources, per profile:
- the cascade-like specs (`ablations/cascade.yaml`, `cascade_long.yaml`, `nfe.yaml`): their `claims`
  evaluated on the current per-seed results (`dreamer4.report.tables.build`, the rules of
  docs/cascade.md "Verdicts");
- action generalization (`results/actgen/<profile>/claims.csv`): the verdicts and paired-bootstrap
  intervals its table wrote (`dreamer4.experiments.actgen_report`, the spec's `claims`), read as they are;
- the diamond challenge (`results/diamond/<profile>/claims.json`): its own verdicts (spec v2: ratio intervals
  over training seeds, `dreamer4.report.claims`; v1: z-tests).
A source whose results are missing or not current is listed with the command that makes it; no
number is ever filled in.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Iterable

from dreamer4.config import REPO_ROOT
from dreamer4.io import atomic_write_text
from dreamer4.report import claims as C

CASCADE_SPECS = (("ablations/cascade.yaml", "make table-ablations"),
                 ("ablations/cascade_long.yaml", "make table-ablations SPEC=ablations/cascade_long.yaml"),
                 ("ablations/nfe.yaml", "make figure-nfe"))


def _provenance(records: Iterable[dict]) -> str:
    commits, cpus, precisions = set(), set(), set()
    for r in records:
        code = r.get("code_version") or r.get("provenance") or {}  # cascade records / diamond and actgen files
        commits.add(str(code.get("git_commit") or "?")[:10] + ("+dirty" if code.get("git_dirty") else ""))
        prov = r.get("provenance") or {}
        cpus.add(str((prov.get("machine") or {}).get("cpu", "?")))
        precisions.add(str((prov.get("precision") or {}).get("resolved", "?")))
    return f"{', '.join(sorted(commits))} · {'; '.join(sorted(cpus))} · {', '.join(sorted(precisions))}"


def seed_records(folder: Path, row_record: dict) -> list[dict]:
    """The seed files (`folder`/seed<S>.json) of a row file over seeds, which carries only its first
    seed's provenance while each seed may have run at another commit; the row file where none is readable."""
    from dreamer4.experiments.results import read_result

    found = [read_result(folder / f"seed{s}.json") for s in row_record.get("seeds") or []]
    return [r for r in found if r] or [row_record]


def _cascade_lines(spec_path: str, make: str, profile: str, results: Path) -> list[str]:
    from dreamer4.experiments.results import aggregate, load_results
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    spec = load_spec(REPO_ROOT / spec_path)
    if not spec.claims:
        return []
    by_seed, _ = load_results(spec, profile, resolve(spec, profile, check=False), results)
    records = {rid: aggregate(spec, seeds) for rid, seeds in by_seed.items()}
    ours = C.evaluate_claims(spec, C.values_from_records(spec, by_seed))
    seeds = spec.seeds_at(profile)
    lines = [f"### {spec.experiment} (`{spec_path}` v{spec.version}) — `{make} PROFILE={profile}`", ""]
    if not records:
        return lines + [f"No current results: run `{make} PROFILE={profile}`.", ""]
    n = sorted({rec["metrics"].get("fvd_chunks", 0) // len(rec["seeds"]) for rec in records.values()
                if not spec.sweep and isinstance(rec["metrics"].get("fvd_chunks"), int)})
    lines += [f"Seeds per row: {len(seeds)} ({', '.join(map(str, seeds))}); FVD N per seed: "
              f"{', '.join(map(str, n)) or 'see the table'}; code · CPU · precision: "
              f"{_provenance(r for by in by_seed.values() for r in by.values())}.", "",
              "| claim | verdict | evidence (ratio [95% interval], method, S) |", "|:---|:---|:---|"]
    for res in ours:
        lines.append(f"| {res.claim.claim} | **{C.verdict_text(res)}** | "
                     + "; ".join(C.describe(c) for c in res.checks).replace("|", "/") + " |")
    counts = C.summary(ours)
    lines += ["", "Summary: " + ", ".join(f"{k} {v}" for v, k in ((v, counts[v]) for v in C.VERDICTS)
                                          ) + f" (of {len(ours)}).", ""]
    return lines


def _actgen_lines(profile: str, results: Path) -> list[str]:
    folder = results / "actgen" / profile
    lines = [f"### actgen (`ablations/actgen.yaml`) — `make table-actgen PROFILE={profile}`", ""]
    if not (folder / "table.csv").is_file() and not (folder / "claims.csv").is_file():
        return lines + [f"No results: run `make table-actgen PROFILE={profile}`.", ""]
    from dreamer4.experiments.actgen_spec import current, load_actgen_spec, resolve_actgen
    from dreamer4.experiments.results import read_result

    spec = load_actgen_spec()
    resolved = {r.id: r for r in resolve_actgen(spec, profile, check=False)}
    stale = {}
    records = []
    for rid, row in resolved.items():
        rec = read_result(folder / f"{rid}.json")
        why = current(rec, row, spec, spec.protocol_at(profile))
        if why:
            stale[rid] = why
        if rec:
            records.append(rec)
    if len(stale) == len(resolved):
        lines += [f"Not current ({'; '.join(sorted(set(stale.values())))[:200]}): run "
                  f"`make table-actgen PROFILE={profile}`; the last table is not scored.", ""]
        return lines
    # The verdicts and intervals are the table's own (claims.csv, `actgen_report.evaluate_claims`): read,
    # never recomputed here. A claims file from another spec version or claim set is not scored, nor one
    # that decides a claim standing on a row without a current result (the table says "not evaluated").
    path = folder / "claims.csv"
    claims = list(csv.DictReader(path.open())) if path.is_file() else []
    want = [c.id for c in spec.claims]
    needs = {c.id: set(spec.claim_rows(c)) for c in spec.claims}
    if ([c["id"] for c in claims] != want or any(c["spec_version"] != str(spec.spec.version) for c in claims)
            or any(needs[c["id"]] & stale.keys() and c["verdict"] != C.NOT_EVALUATED for c in claims)):
        return lines + [f"Claims not rendered for the current results (`{path.name}` missing, from another "
                        f"spec version or older than them): run `dreamer4 actgen table --profile {profile}`.", ""]
    if stale:
        lines += [f"Rows without a current result ({', '.join(f'{k}: {v}' for k, v in stale.items())[:300]}): "
                  f"the claims that need them are not evaluated; run `make table-actgen PROFILE={profile}`.", ""]
    windows = {c["panel"]: c["windows"] for c in claims if c["windows"]}
    lines += [f"One model per row (one training seed: the intervals cover evaluation noise only); N = windows per "
              f"panel: {', '.join(f'{p} {n}' for p, n in windows.items()) or '—'}; code · CPU · precision: "
              f"{_provenance(records)}.", "",
              "| claim | verdict | evidence (value [interval], N windows) |", "|:---|:---|:---|"]
    for c in claims:
        rel = c["expect"] == "rel_above"

        def fmt(x: str) -> str:
            return f"{100 * float(x):.0f}%" if rel else f"{float(x):+.4g}{' dB' if c['metric'] == 'psnr' else ''}"

        expect = f"expect > {fmt(c['threshold']).lstrip('+')}"
        if c["verdict"] == C.NOT_EVALUATED:
            verdict, evidence = f"not evaluated ({c['reason']})", expect
        else:
            verdict = c["verdict"]
            evidence = (f"{'rel.' if rel else 'gain'} {c['metric']} {c['row']} = {fmt(c['value'])} "
                        f"[{fmt(c['low'])}, {fmt(c['high'])}] ({100 * float(c['level']):g}%, paired bootstrap over "
                        f"{c['windows']} windows; {expect})")
        paper = f" · paper {fmt(c['paper'])}" if c["paper"] else ""
        lines.append(f"| {c['panel']}: {c['name']} | **{verdict}** | {evidence}{paper} |")
    counts = {v: sum(c["verdict"] == v for c in claims) for v in C.VERDICTS}
    summary = ", ".join(f"{n} {v}" for v, n in counts.items())
    return lines + ["", f"Summary: {summary} (of {len(claims)}).", ""]


def _diamond_lines(profile: str, results: Path) -> list[str]:
    path = results / "diamond" / profile / "claims.json"
    lines = [f"### diamond (`ablations/diamond.yaml`) — `make table-diamond PROFILE={profile}`", ""]
    if not path.is_file():
        return lines + [f"No results: run `make table-diamond PROFILE={profile}`.", ""]
    data = json.loads(path.read_text())
    from dreamer4.experiments.diamond_spec import (LEARNED, config_sections, load_spec, result_sections,
                                                   row_configs, seeded)
    from dreamer4.experiments.results import read_result

    spec = load_spec()
    _, cfgs = row_configs(spec, profile)  # as the harness runs them: the world model's sections applied
    stale, records = [], []
    for row in spec.rows:
        rec = read_result(results / "diamond" / profile / f"{row.id}.json")
        # current as the harness decides (`diamond._is_current`) but for the checkpoint hashes, which need
        # the local runs: the config sections that identify the row, at its file's first seed
        cfg = seeded(cfgs[row.id], (rec.get("seeds") or [0])[0]) if rec and row.kind in LEARNED else cfgs[row.id]
        secs = result_sections(row)
        if rec is None or config_sections(rec.get("config", {}), secs) != config_sections(cfg, secs):
            stale.append(row.id)
        elif rec:
            records += seed_records(results / "diamond" / profile / row.id, rec)
    if stale or data.get("spec_version") != spec.version:
        return lines + [f"Not current (rows {', '.join(stale) or '—'}; spec v{data.get('spec_version')} vs "
                        f"v{spec.version}): run `make table-diamond PROFILE={profile}`; the last table is not "
                        f"scored.", ""]
    lines += [f"Code · CPU · precision: {_provenance(records)}.", "", "| claim | verdict | evidence |",
              "|:---|:---|:---|"]
    for c in data["claims"]:
        z = f" (z = {c['z']:.2f})" if c.get("z") is not None else ""  # spec v1 claims were z-tests; v2's carry intervals
        lines.append(f"| {c['name']} | **{c['verdict']}** | {c.get('detail', '')}{z} |")
    return lines + [""]


def render(profile: str = "small", results: str | Path = "results") -> str:
    results = Path(results)
    out = [f"# Scorecard: the paper's claims at profile `{profile}`", "",
           "Generated by `make scorecard` from result files only (dreamer4/report/scorecard.py); verdict rules in "
           "docs/cascade.md \"Verdicts\". A claim is *reproduced* when its 95% interval lies wholly on the paper's "
           "side of its tolerance, *contradicted* when wholly on the other, *inconclusive* otherwise. Departures "
           "from the paper: docs/departures.md.", ""]
    for spec_path, make in CASCADE_SPECS:
        out += _cascade_lines(spec_path, make, profile, results)
    out += _actgen_lines(profile, results)
    out += _diamond_lines(profile, results)
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="small")
    p.add_argument("--results", default="results")
    p.add_argument("--check", action="store_true", help="exit 1 when results/scorecard.md is not current")
    args = p.parse_args(argv)
    text = render(args.profile, args.results)
    path = Path(args.results) / "scorecard.md"
    if args.check:
        if not path.is_file() or path.read_text() != text:
            print(f"{path} is stale: run `make scorecard`", file=sys.stderr)
            return 1
        return 0
    atomic_write_text(path, text)
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
