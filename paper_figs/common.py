"""What the figure scripts share: the command line, finding current result files, provenance lines.

Every figure reads result files under `results/` only, and only those the tables would use:
- cascade specs (`ablations/cascade.yaml`, `ablations/nfe.yaml`): the rows whose JSON is current
  for the spec at the profile (`dreamer4.experiments.results.load_results`: same config hash,
  spec version, sweep), each row's seeds averaged (`results.aggregate`), as `dreamer4 cascade table`;
- actgen: the same plus the measured protocol (`dreamer4.experiments.actgen_spec.current`);
- diamond: the rows in the last `diamond eval`'s `success.csv` (the tables list exactly the rows
  that were current; their checkpoints live under `runs/`, which figures do not read), each row's
  JSON with the spec's version.
Whatever is missing raises `MissingResults`, whose message names the file and the command that
makes it; the scripts exit with status 2 on it.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Callable, Iterable, Sequence

from dreamer4.config import REPO_ROOT

EXIT_MISSING = 2
SPECS = {"ablations": REPO_ROOT / "ablations" / "cascade.yaml", "nfe": REPO_ROOT / "ablations" / "nfe.yaml"}


class MissingResults(FileNotFoundError):
    """A figure's input result file is missing or not current; the message says how to make it."""


def make_command(experiment: str, profile: str) -> str:
    """The command that produces `results/<experiment>/<profile>/`."""
    return {
        "ablations": f"make table-ablations PROFILE={profile}",
        "actgen": f"make table-actgen PROFILE={profile}",
        "diamond": f"make table-diamond PROFILE={profile}",
        "nfe": f"make figure-nfe PROFILE={profile}",
    }[experiment]


def missing(path: str | Path, why: str, experiment: str, profile: str) -> MissingResults:
    return MissingResults(f"{path} {why}; run `{make_command(experiment, profile)}`")


# --------------------------------------------------------------------------- loading


def cascade_records(experiment: str, profile: str, results: str | Path, overrides: Sequence[str] = (),
                    need: Iterable[str] | None = None):
    """(spec, rows, {row id: current record}) of a cascade spec; `need`: row ids that must have one
    (None: at least one row)."""
    from dreamer4.experiments.results import aggregate, load_results, results_dir, seed_path
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    spec = load_spec(SPECS[experiment])
    rows = resolve(spec, profile, overrides, check=False)
    by_seed, why = load_results(spec, profile, rows, results)
    records = {rid: aggregate(spec, seeds) for rid, seeds in by_seed.items()}
    result_path = lambda results, spec, profile, rid: seed_path(results, spec, profile, rid, spec.seeds_at(profile)[0])  # noqa: E731
    if need is None and not records:
        whys = sorted(set(why.values()))
        reasons = "; ".join(whys)
        word = "holds no result" if all(w.endswith(": no result") or w == "no result" for w in whys) \
            else f"holds no current result ({reasons})"
        raise missing(results_dir(results, spec, profile) / "*.json", word, experiment, profile)
    _check_needed(list(need or []), records, why, lambda rid: result_path(results, spec, profile, rid),
                  experiment, profile)
    return spec, rows, records


def _check_needed(need: list[str], records: dict, why: dict, path: Callable, experiment: str, profile: str) -> None:
    gone = [rid for rid in need if rid not in records]
    if gone:
        whys = sorted({why[rid] for rid in gone})
        reasons = "; ".join(whys)
        word = "not found" if all(w.endswith(": no result") or w == "no result" for w in whys) \
            else f"not current ({reasons})"
        raise missing(", ".join(str(path(rid)) for rid in gone), word, experiment, profile)


def actgen_records(profile: str, results: str | Path, overrides: Sequence[str] = (), need: Iterable[str] = ()):
    """(spec, rows, {row id: current record}, protocol at the profile, {row id: why it has none}) of
    `ablations/actgen.yaml`."""
    from dreamer4.experiments import actgen_spec as A
    from dreamer4.experiments.cascade import read_result, result_path

    spec = A.load_actgen_spec()
    protocol = spec.protocol_at(profile)
    rows = A.resolve_actgen(spec, profile, overrides, check=False)
    records, why = {}, {}
    for row in rows:
        rec = read_result(result_path(results, spec.spec, profile, row.id))
        reason = A.current(rec, row, spec, protocol)
        if reason is None:
            records[row.id] = rec
        else:
            why[row.id] = reason
    _check_needed(list(need), records, why, lambda rid: result_path(results, spec.spec, profile, rid), "actgen",
                  profile)
    return spec, rows, records, protocol, why


def diamond_records(profile: str, results: str | Path, need: Iterable[str] = ()):
    """(spec, {row id: record}) of the rows in `results/diamond/<profile>/success.csv` (module docstring)."""
    from dreamer4.experiments import diamond_spec as D

    spec = D.load_spec()
    out = Path(results) / "diamond" / profile
    table = out / "success.csv"
    if not table.is_file():
        raise missing(table, "not found", "diamond", profile)
    with open(table, newline="") as f:
        header = next(csv.reader(f))
    listed = [c[: -len("_success")] for c in header[1:] if not c.startswith("paper_") and c.endswith("_success")]
    records = {}
    for rid in listed:
        path = out / f"{rid}.json"
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            raise missing(path, "not found or unreadable", "diamond", profile) from None
        if rec.get("spec_version") != spec.version:
            raise missing(path, f"not current (spec version {rec.get('spec_version')} ≠ {spec.version})", "diamond",
                          profile)
        records[rid] = rec
    gone = [rid for rid in need if rid not in records]
    if gone:
        raise missing(out / f"{{{','.join(gone)}}}.json", "not in the last evaluation's tables", "diamond", profile)
    return spec, records


def diamond_config(profile: str, record: dict):
    """The profile config with the `env` and `diamond` sections a diamond record was evaluated with
    (what `diamond.build_table`'s notes describe)."""
    from dreamer4.config_load import load_config, merge

    return merge(load_config(profile), {k: record["config"][k] for k in ("env", "diamond")})


# --------------------------------------------------------------------------- provenance


def machine_line(prov: dict, device: str | None = None) -> str:
    m = prov.get("machine", {})
    parts = [f"GPU {m['gpu']}"] if m.get("gpu") else []
    parts.append(f"CPU {m.get('cpu', '?')} ({m.get('cpu_count', '?')} cores, {m.get('torch_threads', '?')} torch threads)")
    if device and device != "cpu" and not m.get("gpu"):
        parts.append(f"device {device}")
    return ", ".join(parts)


def provenance_lines(records: dict[str, dict]) -> list[str]:
    """Machines, code versions and library versions of a set of records, one fact per line."""
    machines: dict[str, list[str]] = {}
    commits: dict[str, list[str]] = {}
    versions: dict[str, list[str]] = {}
    for rid, rec in records.items():
        prov = rec.get("provenance", {})
        device = (rec.get("metrics") or {}).get("device")
        machines.setdefault(machine_line(prov, device), []).append(rid)
        commit = (prov.get("git_commit") or "?")[:10] + ("+dirty" if prov.get("git_dirty") else "")
        commits.setdefault(commit, []).append(rid)
        v = prov.get("versions", {})
        lib = f"python {prov.get('python', '?')}, " + ", ".join(f"{k} {v[k]}" for k in sorted(v) if v[k])
        versions.setdefault(lib, []).append(rid)

    def lines(kind: str, d: dict[str, list[str]]) -> list[str]:
        if len(d) == 1:
            return [f"{kind}: {next(iter(d))}"]
        return [f"{kind}: {k} [{', '.join(ids)}]" for k, ids in d.items()]

    return lines("machine", machines) + lines("code", commits) + lines("libraries", versions)


# --------------------------------------------------------------------------- command line


def parser(doc: str | None, overrides: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=(doc or "").strip().splitlines()[0] if doc else None)
    p.add_argument("--profile", default="small", help="profile whose results to plot (default: %(default)s)")
    p.add_argument("--results", default="results", help="results root to read (default: %(default)s)")
    p.add_argument("--out", default="results/figures",
                   help="figures root; files go to OUT/<profile>/ (default: %(default)s)")
    if overrides:  # cascade / actgen results are matched by config hash, which overrides change
        p.add_argument("overrides", nargs="*", metavar="key=value",
                       help="the dotted overrides the results were made with (they change config hashes)")
    return p


def out_dir(args) -> Path:
    return Path(args.out) / args.profile


def cli(main: Callable[[argparse.Namespace], Sequence[Path]], doc: str | None, argv: Sequence[str] | None = None,
        configure: Callable[[argparse.ArgumentParser], None] | None = None, overrides: bool = True) -> int:
    """Parse, render with the Agg backend, print the written paths; exit 2 on missing results."""
    import matplotlib

    matplotlib.use("Agg")
    p = parser(doc, overrides)
    if configure is not None:
        configure(p)
    args = p.parse_args(argv)
    try:
        paths = main(args)
    except MissingResults as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return EXIT_MISSING
    for path in paths:
        print(path)
    return 0


def try_load(load: Callable, *args, **kwargs):
    """`load(...)`, or None after printing why (for the notebooks: a missing result is a message)."""
    try:
        return load(*args, **kwargs)
    except MissingResults as e:
        print(f"missing: {e}")
        return None
