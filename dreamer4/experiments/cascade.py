"""Run a spec row by row: the design cascade of `tab:ablations` (`ablations/cascade.yaml`) or any
spec of the same shape (`ablations/nfe.yaml`). `make table-ablations` = `dreamer4 cascade run`
then `dreamer4 cascade table`.

The runner owns the bookkeeping; the science plugs in through one function:

    measure(row: ResolvedRow, shared: dict, out_dir: Path) -> dict of metrics

`row.config` is the row's fully resolved config (`row.sweep` its evaluation points, if the spec
sweeps), `shared` holds the outputs of the shared stages (computed once per invocation, before
the first row that needs measuring) plus `shared["progress"]`, a callable `progress(phase,
fraction=None)` for log lines; `out_dir` is the row's own work folder
(`runs/<profile>/<experiment>/<row id>-<config hash>/`: checkpoints there make an interrupted row
resume; a config change gets a fresh folder). The metrics the tables expect are in docs/cascade.md
and `check_metrics`; for the cascade: `train_step_s`, `fps`, `fvd`, `fvd_chunks` (N),
`fvd_extractor`, optional `<metric>_spread` (one-sigma-like absolute spread, used by the claims).

Every row runs at each of the spec's seeds (`seeds:`; `ResolvedRow.at_seed`: model init, objective
noise, data order and generation noise all follow the seed, so rows at one seed are paired). Per
(row, seed) the runner writes `results/<experiment>/<profile>/<row id>/seed<s>.json` atomically
(`dreamer4.experiments.results`): the metrics, `run_record(cfg)` (resolved config, its hash,
provenance: git commit, versions, machine, precision), the spec version, the row's diff and its
FLOP-derived step count. A (row, seed) is skipped when its file holds the same config hash, spec
version and sweep; so a rerun after an interruption resumes at the first unfinished pair, and
editing one row re-measures it and every row after it (their configs changed too, the cascade is
cumulative). Before each pair the RNGs are seeded from its seed, so a resumed run measures what an
uninterrupted one would have, bit for bit on the same machine (timings apart).

The default `measure` and the unimplemented shared stages are placeholders that fail before any
work is done, naming what provides them.
"""

from __future__ import annotations

import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from dreamer4.config import Config
from dreamer4.records import run_record
from dreamer4.experiments.results import (RESULT_FORMAT, finite, load_results, read_result, result_path,
                                          results_dir, seed_path, spec_relpath, staleness, sweep_record)
from dreamer4.experiments.resolve import flatten, resolve, select
from dreamer4.experiments.spec import ResolvedRow, Spec, SpecError, load_spec
from dreamer4.io import atomic_write_json

# Re-exported for the runners that share the result layout (actgen, regress).
__all__ = ["run_cascade", "make_record", "load_results", "read_result", "result_path", "results_dir", "seed_path",
           "staleness", "spec_relpath", "RESULT_FORMAT"]
MEASURE_ISSUE = "the cascade measurement issue (lead / dynamics engineer)"

Measure = Callable[[ResolvedRow, dict, Path], dict]


class MeasureError(ValueError):
    """A measure returned metrics that the tables cannot use; nothing was written for the row."""


# --------------------------------------------------------------------------- plug-in points


class Placeholder:
    """A callable standing in for a piece that is not written yet. `run_cascade` refuses to start
    while any is plugged in, before doing any work, and lists them all."""

    def __init__(self, what: str, provided_by: str, hint: str = ""):
        self.what, self.provided_by, self.hint = what, provided_by, hint

    @property
    def message(self) -> str:
        hint = f" ({self.hint})" if self.hint else ""
        return f"{self.what} is not implemented yet: provided by {self.provided_by}{hint}"

    def __call__(self, *args, **kwargs):
        raise NotImplementedError(self.message)

    def __repr__(self) -> str:
        return f"Placeholder({self.what!r})"


placeholder_measure = Placeholder(
    "cascade measure (train the row's dynamics model, median train-step seconds, interactive FPS, FVD)",
    MEASURE_ISSUE, "plug a `measure(row, shared, out_dir) -> metrics` into DEFAULT_MEASURE; contract in docs/cascade.md")


@dataclass(frozen=True)
class Stage:
    """A shared stage: `run(config, shared, work_dir) -> value`, stored as `shared[name]`.

    `sections`: dotted config prefixes the stage reads. Every row being measured must agree on
    them (checked), since the stage runs once with the first such row's config."""

    name: str
    run: Callable[[Config, dict, Path], Any]
    sections: tuple[str, ...]


def _dataset(cfg: Config, shared: dict, work_dir: Path):
    from dreamer4.data.collect import collect  # resumable; skips recorded episodes

    return collect(cfg)


_DATA = ("seed", "data_dir", "env", "contractor", "collect")


def _lazy(name: str, module: str = "measure"):
    """`dreamer4.experiments.<module>.<name>`, imported on first call (it pulls in torch; `cascade table`
    and `spec show` stay light)."""

    def run(*args):
        import importlib

        return getattr(importlib.import_module(f"dreamer4.experiments.{module}"), name)(*args)

    run.__name__ = run.__qualname__ = name
    return run


DEFAULT_STAGES: tuple[Stage, ...] = (
    Stage("dataset", _dataset, _DATA),
    Stage("tokenizer", _lazy("tokenizer_stage"), _DATA + ("tokenizer",)),
    Stage("bc_policy", _lazy("bc_policy_stage", module="bc_policy"), _DATA + ("tokenizer", "dynamics.action_space")),
    Stage("fvd_reference", _lazy("fvd_reference_stage"), _DATA),
)
DEFAULT_MEASURE: Measure = _lazy("measure")


def _placeholders(measure: Measure, stages: Iterable[Stage]) -> list[str]:
    found = [measure.message] if isinstance(measure, Placeholder) else []
    return found + [s.run.message for s in stages if isinstance(s.run, Placeholder)]


def _check_sections(stages: Iterable[Stage], rows: list[ResolvedRow]) -> None:
    first = flatten(rows[0].config)
    for stage in stages:
        for row in rows[1:]:
            other = flatten(row.config)
            for key, value in first.items():
                if any(key == s or key.startswith(s + ".") for s in stage.sections) and other[key] != value:
                    raise MeasureError(
                        f"shared stage {stage.name!r} runs once, but rows {rows[0].id!r} and {row.id!r} differ "
                        f"in {key} ({value!r} vs {other[key]!r}); a row may not change what a shared stage reads")


# --------------------------------------------------------------------------- results


def _check_point(m: Any, metrics: tuple[str, ...], where: str) -> None:
    if not isinstance(m, dict):
        raise MeasureError(f"{where}: metrics must be a dict, got {type(m).__name__}")
    for key in metrics:
        if not finite(m.get(key)):
            raise MeasureError(f"{where}: metric {key!r} must be a finite number, got {m.get(key)!r} "
                               f"(required: {', '.join(metrics)})")
        spread = m.get(f"{key}_spread")
        if spread is not None and not (finite(spread) and spread >= 0):
            raise MeasureError(f"{where}: {key}_spread must be a finite number ≥ 0, got {spread!r}")
    if "kvd" in metrics and not isinstance(m.get("kvd_chunks"), int):
        raise MeasureError(f"{where}: 'kvd_chunks' (N) must be an int, got {m.get('kvd_chunks')!r}")
    if "fvd" in metrics:
        n = m.get("fvd_chunks")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise MeasureError(f"{where}: 'fvd_chunks' (N, the number of generated 16-frame chunks) must be "
                               f"an int ≥ 1, got {n!r}; FVD is reported with its N (DESIGN §8)")
        if not isinstance(m.get("fvd_extractor"), str) or not m["fvd_extractor"]:
            raise MeasureError(f"{where}: 'fvd_extractor' (the feature extractor's id) must be a non-empty "
                               f"string, got {m.get('fvd_extractor')!r}")


def check_metrics(metrics: Any, spec: Spec, row: ResolvedRow) -> None:
    """What the tables need from a measure (see the module docstring and docs/cascade.md)."""
    where = f"measure of row {row.id!r} at seed {row.config.seed}"
    if not spec.sweep:
        _check_point(metrics, spec.metrics, where)
        return
    if not isinstance(metrics, dict) or not isinstance(metrics.get("sweep"), list):
        raise MeasureError(f"{where}: a sweep spec's metrics need 'sweep': a list with one dict per "
                           f"{spec.sweep.key} value, each with 'value' and {', '.join(spec.metrics)}")
    got = [p.get("value") if isinstance(p, dict) else None for p in metrics["sweep"]]
    if [str(v) for v in got] != [str(v) for v in spec.sweep.values]:
        raise MeasureError(f"{where}: sweep values {got} ≠ the spec's {list(spec.sweep.values)} (same order)")
    for point in metrics["sweep"]:
        _check_point(point, spec.metrics, f"{where} at {spec.sweep.key}={point['value']}")


def make_record(spec: Spec, profile: str, row: ResolvedRow, metrics: dict, wall_s: float,
                seed: int | None = None) -> dict:
    """The result file of `row` (already at `seed`): metrics, spec, row diff and the standard header."""
    header = run_record(row.config)
    prov = header["provenance"]
    return {
        "result_format": RESULT_FORMAT,
        "experiment": spec.experiment,
        "spec": {"path": spec_relpath(spec.path), "version": spec.version},
        "profile": profile,
        "seed": seed,
        "row": {"id": row.id, "name": row.name, "index": row.index, "parent": row.parent,
                "diff": {k: [a, b] for k, (a, b) in row.diff.items()}, "model": row.model,
                "flops_per_step": row.flops_per_step, "train_steps": row.config.train.steps},
        "sweep": sweep_record(spec),
        "metrics": metrics,
        "paper": row.paper,
        "wall_s": wall_s,
        "code_version": {"git_commit": prov.get("git_commit"), "git_dirty": prov.get("git_dirty")},
        **header,
    }


# --------------------------------------------------------------------------- progress


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class Progress:
    """Log lines: which row, which phase, elapsed time and ETA (mean of the rows measured so far in
    this invocation × rows left)."""

    def __init__(self, label: str, todo: int, log: Callable[[str], None]):
        self.label, self.todo, self.log = label, todo, log
        self.t0 = time.perf_counter()
        self.durations: list[float] = []
        self.row: ResolvedRow | None = None
        self.row_t0: float | None = None  # set while a row is being measured
        self.position = ""

    def start_row(self, row: ResolvedRow, position: str) -> None:
        self.row, self.position, self.row_t0 = row, position, time.perf_counter()
        self("start")

    def end_row(self) -> float:
        seconds = time.perf_counter() - self.row_t0
        self.durations.append(seconds)
        self.row_t0 = None
        self(f"done in {_hms(seconds)}")
        return seconds

    def eta(self) -> str:
        if not self.durations:
            return "ETA after the first row"
        mean = sum(self.durations) / len(self.durations)
        left = mean * (self.todo - len(self.durations))
        if self.row_t0 is not None:  # the current row is part of what is left, partly done
            left -= min(time.perf_counter() - self.row_t0, mean)
        return f"ETA {_hms(max(left, 0.0))}"

    def __call__(self, phase: str, fraction: float | None = None) -> None:
        frac = f" {100 * fraction:.0f}%" if fraction is not None else ""
        where = f"row {self.position} {self.row.id} ({self.row.name})" if self.row else "shared"
        self.log(f"[{self.label}] {where}: {phase}{frac} | elapsed {_hms(time.perf_counter() - self.t0)}, "
                 f"{self.eta()}")


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _seed(seed: int) -> None:
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --------------------------------------------------------------------------- runner


def run_cascade(
    cfg_profile: str,
    spec_path: str | Path,
    rows: Iterable[str] | None = None,
    measure: Measure | None = None,
    *,
    stages: Iterable[Stage] | None = None,
    overrides: Iterable[str] = (),
    results_root: str | Path = "results",
    work_dir: str | Path | None = None,
    seeds: Iterable[int] | None = None,
    any_seeds: bool = False,
    prepare_only: bool = False,
    claims: str | Path | None = None,
    log: Callable[[str], None] = _stderr,
) -> list[dict]:
    """Measure every (selected) row × seed of the spec at profile `cfg_profile` that has no current
    result; return the selected (row, seed) records in spec order, seeds inner. `overrides`: dotted
    config overrides applied to the profile config before the spec. `seeds`: a subset of the spec's
    seeds (None = all; `--jobs` runs seed groups in parallel processes). `work_dir`: folder for the
    shared stages and the rows' work folders (default `runs/<profile>/<experiment>`). `measure` /
    `stages` None = the module's `DEFAULT_MEASURE` / `DEFAULT_STAGES`, looked up at call time.

    The shared stages run once, with the first row's config at the spec's *first* seed whichever seeds
    are being run, so every seed of every row uses the same tokenizer, BC policy and FVD reference.
    `prepare_only`: run the shared stages (if any pair needs measuring) and return nothing.
    `any_seeds`: allow seeds outside the spec's (the FVD regression baseline's own seeds).
    `claims`: a folder shared with other processes running the same pairs (`run_parallel`): a pair is
    measured by whichever process claims it first (`claim`); the records of pairs measured elsewhere
    are left out of the returned list."""
    spec = load_spec(spec_path)
    measure = DEFAULT_MEASURE if measure is None else measure
    stages = tuple(DEFAULT_STAGES if stages is None else stages)
    resolved = resolve(spec, cfg_profile, overrides)
    chosen = select(resolved, rows)
    all_seeds = spec.seeds_at(cfg_profile)
    run_seeds = all_seeds if seeds is None else tuple(seeds)
    unknown = [s for s in run_seeds if s not in all_seeds]
    if unknown and not any_seeds:
        raise SpecError(f"{spec.path}: seeds {unknown} are not among the spec's seeds {list(all_seeds)} at "
                        f"profile {cfg_profile!r}")
    label = f"{spec.experiment}/{cfg_profile}"
    records: dict[tuple[str, int], dict] = {}
    todo: list[tuple[ResolvedRow, int]] = []
    for row in chosen:
        for seed in run_seeds:
            record = read_result(seed_path(results_root, spec, cfg_profile, row.id, seed))
            why = staleness(record, row.at_seed(seed), spec)
            if why is None:
                records[row.id, seed] = record
                log(f"[{label}] row {row.id} seed {seed}: current result kept (config "
                    f"{row.at_seed(seed).config_hash}, spec v{spec.version})")
            else:
                todo.append((row, seed))
                if record is not None:
                    log(f"[{label}] row {row.id} seed {seed}: will re-measure ({why})")
    order = [(r.id, s) for r in chosen for s in run_seeds]
    if not todo:
        log(f"[{label}] nothing to do: {len(order)} (row, seed) pairs have current results")
        return [] if prepare_only else [records[k] for k in order]

    missing = _placeholders(measure, stages)
    if missing:
        raise NotImplementedError("cannot run the cascade yet:\n  - " + "\n  - ".join(missing))
    for seed in run_seeds:
        _check_sections(stages, [r.at_seed(seed) for r, s in todo if s == seed] or [todo[0][0]])
    # the shared stages' seed: the spec's first, or (seeds outside the spec, e.g. the FVD baseline's) the first run
    first = todo[0][0].at_seed(run_seeds[0] if any_seeds else all_seeds[0])
    runs = first.config.path(first.config.runs_dir)
    root = Path(work_dir) if work_dir is not None else runs / spec.experiment
    # One shared folder per profile: every spec (cascade, nfe) reuses the same tokenizer, latents, BC
    # policy and FVD statistics — each stage names its outputs by the hash of what it depends on.
    shared_dir = root / "shared" if work_dir is not None else runs / "shared"
    progress = Progress(label, len(todo), log)
    log(f"[{label}] {len(todo)} of {len(order)} (row, seed) pairs to measure: "
        f"{', '.join(f'{r.id}@{s}' for r, s in todo)}")

    shared: dict = {"progress": progress}
    for stage in stages:
        progress(f"stage {stage.name}")
        shared[stage.name] = stage.run(first.config, shared, shared_dir)
    if prepare_only:
        return []

    for k, (row, seed) in enumerate(todo):
        seeded = row.at_seed(seed)
        if claims is not None and not claim(claims, row.id, seed):
            log(f"[{label}] row {row.id} seed {seed}: measured by another job")
            continue
        progress.start_row(seeded, f"{k + 1}/{len(todo)} seed {seed}")
        _seed(seeded.config.seed)
        t0 = time.perf_counter()
        metrics = measure(seeded, shared, root / f"{row.id}-{seeded.config_hash}")
        wall = time.perf_counter() - t0
        check_metrics(metrics, spec, seeded)
        record = make_record(spec, cfg_profile, seeded, metrics, wall, seed=seed)
        atomic_write_json(seed_path(results_root, spec, cfg_profile, row.id, seed), record)
        records[row.id, seed] = record
        progress.end_row()
    return [records[k] for k in order if k in records]


def claim(folder: str | Path, row_id: str, seed: int) -> bool:
    """Take the (row, seed) pair for this process: True for the one process whose exclusive create of
    `<folder>/<row>@<seed>` succeeds, False for every other."""
    import os

    try:
        os.close(os.open(Path(folder) / f"{row_id}@{seed}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def run_parallel(argv: list[str], jobs: int, log: Callable[[str], None] = _stderr) -> None:
    """Measure the pairs in `jobs` processes at once (`dreamer4 cascade run --jobs N`, and `actgen run
    --jobs N` with rows for pairs), as a work queue:
    each runs `python -m dreamer4 <argv> --claims <folder>` over every pair, in the
    same order, and measures the next pair no other process has claimed — so the processes stay busy
    until the last pair, whatever the number of seeds (a seed per process left one core idle for a
    third of a 3-seed run). The caller has run the shared stages first, so the processes only load
    them. One process per core at one thread each is what a 2-core machine sustains (a third slows
    every one). A pair's result does not depend on which process measures it: the RNGs are seeded
    per pair."""
    import shutil
    import subprocess
    import tempfile

    folder = tempfile.mkdtemp(prefix="dreamer4-claims-")
    try:
        cmd = [sys.executable, "-m", "dreamer4", *argv, "--claims", folder]
        log(f"[{argv[0]}] {jobs} jobs sharing the work: {' '.join(cmd[2:])}")
        procs = [subprocess.Popen(cmd) for _ in range(max(1, jobs))]
        codes = [p.wait() for p in procs]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    bad = [f"job {i} exited {rc}" for i, rc in enumerate(codes) if rc]
    if bad:
        raise MeasureError(f"parallel {argv[0]} jobs failed: " + "; ".join(bad))
