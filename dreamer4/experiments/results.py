"""Where a spec's result files live and when one is current — shared by the runner (`cascade.py`),
which writes them, and the reports (`dreamer4.report`), which only read them.

Layout, under a results root (`results/` by default, `RESULTS=DIR` for a fresh reproduction):

    <root>/<experiment>/<profile>/<row id>/seed<s>.json   one row at one seed: metrics + provenance
    <root>/<experiment>/<profile>/<row id>.json           the row over its seeds (mean, interval), and
    <root>/<experiment>/<profile>/table.{md,csv,tex}, claims.md   written by `cascade table`

A per-seed record is current for a row when it holds the row's config hash at that seed, the spec's
version, the result format and the spec's sweep; writes are atomic, so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from dreamer4.config import REPO_ROOT

RESULT_FORMAT = 2  # 2: one file per (row, seed); bump when the layout of a record changes


def results_dir(results_root: str | Path, spec, profile: str) -> Path:
    return Path(results_root) / spec.experiment / profile


def row_path(results_root: str | Path, spec, profile: str, row_id: str) -> Path:
    """The row's aggregate over seeds (written by `cascade table`)."""
    return results_dir(results_root, spec, profile) / f"{row_id}.json"


result_path = row_path  # a single-seed experiment's record (actgen) lives where an aggregate would


def seed_path(results_root: str | Path, spec, profile: str, row_id: str, seed: int) -> Path:
    return results_dir(results_root, spec, profile) / row_id / f"seed{seed}.json"


def fps_path(path: Path) -> Path:
    """Where `cascade retime` puts a (row, seed) result's re-timed FPS: beside it, `seed<S>.fps.json`."""
    path = Path(path)
    return path.with_name(f"{path.stem}.fps.json")


def with_retimed_fps(record: dict, path: Path) -> dict:
    """`record` with the FPS of its re-timing (`dreamer4.experiments.retime`) in place of the FPS timed
    during the run, when a re-timing of the same config exists; `retimed` then holds its provenance."""
    again = read_result(fps_path(path))
    if again is None or again.get("config_hash") != record.get("config_hash") or not isinstance(again.get("metrics"), dict):
        return record
    metrics, timed = dict(record["metrics"]), again["metrics"]
    if "sweep" in timed and isinstance(metrics.get("sweep"), list):
        by_value = {str(p["value"]): p for p in timed["sweep"]}
        metrics["sweep"] = [{**p, **{k: v for k, v in by_value.get(str(p.get("value")), {}).items() if k != "value"}}
                            for p in metrics["sweep"]]
    else:
        metrics.update({k: v for k, v in timed.items() if k.startswith("fps")})
    return {**record, "metrics": metrics,
            "retimed": {"provenance": again.get("provenance"), "machine": again.get("machine"), "file": str(fps_path(path))}}


def read_result(path: Path) -> dict | None:
    """A result file's content, or None if it is missing or unreadable (a hand-edited or foreign
    file; the suite's own writes are atomic)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def sweep_record(spec) -> dict | None:
    return {"key": spec.sweep.key, "values": list(spec.sweep.values)} if spec.sweep else None


def staleness(record: dict | None, row, spec) -> str | None:
    """None if `record` is a current result of `row` (a `ResolvedRow` at one seed); else why not."""
    if record is None:
        return "no result"
    if record.get("result_format") != RESULT_FORMAT:
        return f"result format {record.get('result_format')} ≠ {RESULT_FORMAT}"
    if record.get("spec", {}).get("version") != spec.version:
        return f"spec version {record.get('spec', {}).get('version')} ≠ {spec.version}"
    if record.get("config_hash") != row.config_hash:
        return f"config changed ({record.get('config_hash')} → {row.config_hash})"
    if record.get("sweep") != sweep_record(spec):
        return "sweep changed"
    if not isinstance(record.get("metrics"), dict):
        return "no metrics"
    return None


def load_results(spec, profile: str, rows: list, results_root: str | Path = "results"
                 ) -> tuple[dict[str, dict[int, dict]], dict[str, str]]:
    """({row id: {seed: current record}}, {row id: why seeds are missing}) for the tables. A row with
    some seeds current appears in both (its missing seeds are named). A re-timed FPS replaces the run's
    (`with_retimed_fps`)."""
    current: dict[str, dict[int, dict]] = {}
    missing: dict[str, str] = {}
    for row in rows:
        why_by_seed = {}
        for seed in row.seeds:
            path = seed_path(results_root, spec, profile, row.id, seed)
            record = read_result(path)
            why = staleness(record, row.at_seed(seed), spec)
            if why is None:
                current.setdefault(row.id, {})[seed] = with_retimed_fps(record, path)
            else:
                why_by_seed[seed] = why
        if why_by_seed:
            reasons = sorted(set(why_by_seed.values()))
            seeds = ", ".join(map(str, why_by_seed))
            missing[row.id] = f"seed{'s' if len(why_by_seed) > 1 else ''} {seeds}: {'; '.join(reasons)}"
    return current, missing


def spec_relpath(path: Path) -> str:
    """`path` relative to the repository when inside it (as recorded in result files)."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def finite(value: Any) -> bool:
    import math

    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def mean_interval(values: list[float], level: float = 0.95) -> tuple[float, float | None]:
    """(mean, half-width of its t-interval over seeds); half-width None for one value."""
    import statistics

    from scipy import stats

    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, None
    half = float(stats.t.ppf((1 + level) / 2, len(values) - 1)) * statistics.stdev(values) / len(values) ** 0.5
    return mean, half


def bootstrap_mean(x, seed: int, resamples: int = 1000) -> tuple[float, list[float]]:
    """Mean of the values x and its 95% percentile-bootstrap interval (resampled with `seed`)."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    rng = np.random.default_rng(seed)
    boot = [x[rng.integers(len(x), size=len(x))].mean() for _ in range(resamples)]
    return float(x.mean()), [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]


def _mean_metrics(per_seed: list[dict], names: tuple[str, ...]) -> dict:
    """The first seed's metrics with every metric in `names` (and its N) replaced by the seed mean,
    plus `<name>_ci95` (half-width) and `<name>_per_seed`."""
    out = dict(per_seed[0])
    for name in names:
        values = [m[name] for m in per_seed if finite(m.get(name))]
        if len(values) != len(per_seed):
            continue
        out[name], out[f"{name}_ci95"] = mean_interval(values)
        out[f"{name}_per_seed"] = values
        n_key = f"{name}_chunks"
        if n_key in out:
            out[n_key] = int(sum(m[n_key] for m in per_seed))  # N over every seed
    return out


def aggregate(spec, by_seed: dict[int, dict]) -> dict:
    """One row's seed records → one record: the first seed's header, `seeds`, and `metrics` whose
    spec metrics are seed means (with `_ci95` half-widths and `_per_seed` values; sweep points alike).
    What figures and notebooks read; the claims use the per-seed values themselves."""
    seeds = sorted(by_seed)
    first = dict(by_seed[seeds[0]])
    per_seed = [by_seed[s]["metrics"] for s in seeds]
    names = tuple(spec.metrics)
    if spec.sweep:
        points = []
        for k, point in enumerate(per_seed[0]["sweep"]):
            points.append(_mean_metrics([m["sweep"][k] for m in per_seed], names))
        metrics = {**per_seed[0], "sweep": points}
    else:
        metrics = _mean_metrics(per_seed, names)
    first.update(seeds=seeds, metrics=metrics, kind="seed aggregate",
                 code_versions=sorted({str((by_seed[s].get("code_version") or {}).get("git_commit")) for s in seeds}))
    first.pop("seed", None)
    return first
