"""Regression gates (`make regress`, `dreamer4 regress ...`): fail when interactive FPS falls, or the
final cascade row's FVD rises, beyond a stated tolerance against committed baselines.

- **fps** — the profile's final model generating at batch 1, K = 4, KV cache, each frame decoded,
  as frames per unit of a fixed plain-torch reference workload timed interleaved with it (normalized
  FPS: the measurement is `dreamer4.experiments.fps`, its module docstring says why). Baseline: `benchmarks/baselines/<profile>-fps.json`, the `--benchmark-json` output of
  `benchmarks/test_bench_regress.py` (`make regress-baseline`); the number is in its `extra_info`.
  Gate: fail when normalized FPS < (1 − FPS_TOLERANCE) × baseline.
- **fvd** — the current result of the spec's final row (`results/ablations/<profile>/nz256.json`, current
  = same config hash and spec version, `cascade.staleness`) against
  `results/ablations/<profile>/fvd_baseline.json`: that row's FVD measured with `seed=k` for k in ≥ 3
  seeds (`baseline_fvd`, `dreamer4 regress baseline-fvd`), their mean and sample std. Gate: fail when
  FVD > mean + max(FVD_K · std, FVD_FLOOR · mean). The floor keeps a lucky low-spread baseline from
  failing on noise; 2σ keeps a one-sided false alarm near 2% if the seed spread is roughly normal.

Choices (why):
- The per-seed runs reuse the cascade: `run_cascade` on the one row with a `seed=k` override, each
  seed in its own results root (`results/ablations/<profile>/seeds/seed<k>/`) and work folder
  (`runs/<profile>/regress/seed<k>/`), so the row's main result is never touched and a rerun skips
  the seeds already measured. By default the shared stages (data, tokenizer, BC policy, FVD
  reference) keep the profile's seed and are the main cascade's own (`runs/<profile>/shared`,
  trained there if missing): the spread is that of what one row's measure adds (dynamics init,
  training noise and batch timing under the time budget, generation draws), which is what a rerun of
  the row after a code change resamples. `reseed_shared=True` reseeds them too (each seed trains its
  own tokenizer: about 30 more minutes per seed at `small`).
- A baseline made for other inputs (profile model config, K, threads, reference workload; the row's
  config hash, spec version, FVD N or extractor) is refused as stale (exit 2) rather than compared.

Exit codes: 0 pass, 1 regression, 2 missing or stale inputs (the message names the command that makes
them). `check` runs both gates: 1 if either regressed, else 2 if either lacks inputs, else 0.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

from dreamer4.config import REPO_ROOT, ConfigError
from dreamer4.records import provenance, run_record
from dreamer4.experiments.cascade import (
    Measure,
    Stage,
    read_result,
    result_path,
    seed_path,
    results_dir,
    run_cascade,
    spec_relpath,
    staleness,
)
from dreamer4.experiments.fps import FPS_PROTOCOLS, measure_fps
from dreamer4.experiments.resolve import resolve, select
from dreamer4.experiments.spec import load_spec
from dreamer4.io import atomic_write_json

if TYPE_CHECKING:
    from dreamer4.experiments.spec import ResolvedRow, Spec

FPS_TOLERANCE = 0.15  # normalized FPS may fall at most 15% below its baseline
FVD_K = 2.0  # FVD may rise at most max(FVD_K · seed std, FVD_FLOOR · seed mean) above the seed mean
FVD_FLOOR = 0.05
FVD_MIN_SEEDS = 3
BASELINE_FORMAT = 1
CASCADE = REPO_ROOT / "ablations" / "cascade.yaml"
BASELINES = REPO_ROOT / "benchmarks" / "baselines"
EXIT = {"pass": 0, "fail": 1, "missing": 2}


def fps_baseline_path(profile: str) -> Path:
    return BASELINES / f"{profile}-fps.json"


def fvd_baseline_path(spec: Spec, profile: str, results_root: str | Path = "results") -> Path:
    return results_dir(results_root, spec, profile) / "fvd_baseline.json"


def fps_baseline_command(profile: str) -> str:
    return f"make regress-baseline PROFILE={profile}"


def fvd_baseline_command(profile: str) -> str:
    return f"dreamer4 regress baseline-fvd --profile {profile} --seeds 0 1 2"


@dataclass(frozen=True)
class Gate:
    """One gate's verdict: `status` pass | fail (a regression) | missing (inputs absent or stale)."""

    name: str
    status: str
    message: str

    @property
    def code(self) -> int:
        return EXIT[self.status]


def exit_code(gates: Iterable[Gate]) -> int:
    """1 if any gate regressed, else 2 if any lacks inputs, else 0."""
    codes = {g.code for g in gates}
    return 1 if 1 in codes else 2 if 2 in codes else 0


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}%"


# --------------------------------------------------------------------------- fps gate

BASELINE_KEYS = ("profile", "steps", "decode", "threads", "device", "reference", "model_hash")


class BaselineError(ValueError):
    """A baseline file that is missing, unreadable or made for other inputs."""


def read_fps_baseline(path: str | Path) -> dict:
    """The FPS gate's entry (`extra_info` with gate "fps") of a pytest-benchmark JSON, plus its
    `datetime` and `commit_info`."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BaselineError(f"no FPS baseline at {path}") from None
    except (OSError, ValueError) as e:
        raise BaselineError(f"FPS baseline {path} is unreadable ({e})") from None
    for bench in data.get("benchmarks", []) if isinstance(data, dict) else []:
        info = bench.get("extra_info", {})
        if info.get("gate") == "fps" and isinstance(info.get("fps_normalized"), (int, float)):
            return {**info, "datetime": data.get("datetime"), "commit_info": data.get("commit_info", {})}
    raise BaselineError(f"FPS baseline {path} holds no FPS-gate benchmark (a pytest-benchmark JSON of "
                        f"benchmarks/test_bench_regress.py)")


def judge_fps(measured: dict, baseline: dict, tolerance: float = FPS_TOLERANCE) -> Gate:
    """Compare a `measure_fps` result with a baseline entry (`read_fps_baseline`)."""
    profile = measured["profile"]
    where = f"fps gate [{profile}]"
    differ = [f"{k} {baseline.get(k)!r} → {measured.get(k)!r}" for k in BASELINE_KEYS
              if baseline.get(k) != measured.get(k)]
    if differ:
        return Gate("fps", "missing", f"{where}: the baseline was made for other inputs ({'; '.join(differ)}); "
                                      f"refresh it: {fps_baseline_command(profile)}")
    cur, base = measured["fps_normalized"], baseline["fps_normalized"]
    change = cur / base - 1
    ok = cur >= (1 - tolerance) * base
    detail = (f"normalized FPS {cur:.3f} frames/reference unit vs baseline {base:.3f} ({_pct(change)}, "
              f"tolerance -{100 * tolerance:.0f}%); raw FPS {measured['fps']:.2f} (baseline {baseline['fps']:.2f}), "
              f"reference unit {1e3 * measured['reference_s']:.2f} ms "
              f"(baseline {1e3 * baseline['reference_s']:.2f} ms); "
              f"K={measured['steps']}, decode, {measured['threads']} thread(s), {measured['device']}")
    if not ok:
        return Gate("fps", "fail", f"{where}: REGRESSION — {detail}")
    note = "" if change <= tolerance else f" (faster than the baseline by more than {100 * tolerance:.0f}%: " \
                                          f"consider refreshing it with {fps_baseline_command(profile)})"
    return Gate("fps", "pass", f"{where}: pass — {detail}{note}")


def fps_gate(profile: str, baseline_path: str | Path | None = None, threads: int = 1, overrides: Iterable[str] = (),
             log: Callable[[str], None] = print) -> Gate:
    if profile not in FPS_PROTOCOLS:
        return Gate("fps", "missing", f"fps gate [{profile}]: not measurable at this profile (the gate runs at "
                                      f"{', '.join(FPS_PROTOCOLS)})")
    path = Path(baseline_path) if baseline_path is not None else fps_baseline_path(profile)
    try:
        baseline = read_fps_baseline(path)
    except BaselineError as e:
        return Gate("fps", "missing", f"fps gate [{profile}]: {e}; make it with: {fps_baseline_command(profile)}")
    log(f"fps gate [{profile}]: measuring (baseline {spec_relpath(path)}, {baseline.get('datetime')})")
    return judge_fps(measure_fps(profile, threads, overrides), baseline)


# --------------------------------------------------------------------------- fvd gate


def fvd_threshold(mean: float, std: float, k: float = FVD_K, floor: float = FVD_FLOOR) -> float:
    return mean + max(k * std, floor * mean)


def _target(spec: Spec, profile: str, overrides: Iterable[str], row: str | None) -> ResolvedRow:
    """The gated row at the spec's first seed (the one the gate reads)."""
    rows = resolve(spec, profile, list(overrides))
    target = rows[-1] if row is None else select(rows, [row])[0]
    return target.at_seed(spec.seeds_at(profile)[0])


def judge_fvd(record: dict, baseline: dict, row: ResolvedRow, spec: Spec, profile: str) -> Gate:
    """Compare a current result record of `row` with an FVD baseline (`baseline_fvd`'s file)."""
    where = f"fvd gate [{profile}] row {row.id}"
    m = record["metrics"]
    want = {"row": row.id, "config_hash": row.config_hash, "spec version": spec.version,
            "fvd_chunks": m.get("fvd_chunks"), "fvd_extractor": m.get("fvd_extractor")}
    have = {"row": baseline.get("row"), "config_hash": baseline.get("config_hash"),
            "spec version": baseline.get("spec", {}).get("version"), "fvd_chunks": baseline.get("fvd_chunks"),
            "fvd_extractor": baseline.get("fvd_extractor")}
    differ = [f"{k} {have[k]!r} → {want[k]!r}" for k in want if have[k] != want[k]]
    fvds = [s.get("fvd") for s in baseline.get("seeds", [])]
    if not differ and len(fvds) < FVD_MIN_SEEDS:
        differ = [f"{len(fvds)} seed(s), at least {FVD_MIN_SEEDS} needed"]
    if differ:
        return Gate("fvd", "missing", f"{where}: the baseline was made for other inputs ({'; '.join(differ)}); "
                                      f"refresh it: {fvd_baseline_command(profile)}")
    mean, std = statistics.mean(fvds), statistics.stdev(fvds)
    limit = fvd_threshold(mean, std)
    fvd = m["fvd"]
    detail = (f"FVD {fvd:.2f} (N={m['fvd_chunks']}) vs baseline {mean:.2f} ± {std:.2f} over seeds "
              f"{[s.get('seed') for s in baseline['seeds']]} ({_pct(fvd / mean - 1)}); limit {limit:.2f} = mean + "
              f"max({FVD_K:g}·std, {100 * FVD_FLOOR:.0f}% of mean)")
    if fvd > limit:
        return Gate("fvd", "fail", f"{where}: REGRESSION — {detail}")
    return Gate("fvd", "pass", f"{where}: pass — {detail}")


def fvd_gate(profile: str, spec_path: str | Path = CASCADE, results_root: str | Path = "results",
             row: str | None = None, overrides: Iterable[str] = ()) -> Gate:
    spec = load_spec(spec_path)
    target = _target(spec, profile, overrides, row)
    where = f"fvd gate [{profile}] row {target.id}"
    path = seed_path(results_root, spec, profile, target.id, target.config.seed)
    record = read_result(path)
    why = staleness(record, target, spec)
    if why is None and not isinstance(record["metrics"].get("fvd"), (int, float)):
        why = "no FVD in it"
    if why is not None:
        return Gate("fvd", "missing", f"{where}: no current result at {path} ({why}); make it with: "
                                      f"dreamer4 cascade run --profile {profile} --rows {target.id}")
    bpath = fvd_baseline_path(spec, profile, results_root)
    baseline = read_result(bpath)
    if baseline is None:
        return Gate("fvd", "missing", f"{where}: no FVD baseline at {bpath}; make it with: "
                                      f"{fvd_baseline_command(profile)}")
    return judge_fvd(record, baseline, target, spec, profile)


# --------------------------------------------------------------------------- fvd baseline


def _profile_seed_stages(stages: Iterable[Stage], seed: int, shared_dir: Path) -> tuple[Stage, ...]:
    """The shared stages run at the profile's `seed` in the main cascade's shared folder (module docstring)."""

    def at(stage: Stage) -> Stage:
        def run(cfg, shared, work_dir):
            return stage.run(dataclasses.replace(cfg, seed=seed), shared, shared_dir)

        return Stage(stage.name, run, stage.sections)

    return tuple(at(s) for s in stages)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def baseline_fvd(profile: str, seeds: Iterable[int] = (0, 1, 2), spec_path: str | Path = CASCADE,
                 row: str | None = None, overrides: Iterable[str] = (), results_root: str | Path = "results",
                 reseed_shared: bool = False, measure: Measure | None = None, stages: Iterable[Stage] | None = None,
                 log: Callable[[str], None] = _stderr) -> dict:
    """Measure the row once per seed (resumable: a seed with a current result is kept) and write
    `fvd_baseline.json`; return its content. `measure` / `stages`: as `run_cascade` (None = its defaults)."""
    from dreamer4.experiments import cascade

    seeds, overrides = list(dict.fromkeys(seeds)), list(overrides)
    if len(seeds) < FVD_MIN_SEEDS:
        raise ValueError(f"an FVD baseline needs at least {FVD_MIN_SEEDS} seeds, got {seeds}")
    spec = load_spec(spec_path)
    target = _target(spec, profile, overrides, row)
    cfg = target.config
    runs = cfg.path(cfg.runs_dir)
    stages = tuple(cascade.DEFAULT_STAGES if stages is None else stages)
    if not reseed_shared:
        stages = _profile_seed_stages(stages, cfg.seed, runs / "shared")
    per_seed = []
    for k in seeds:
        root = results_dir(results_root, spec, profile) / "seeds" / f"seed{k}"
        (record,) = run_cascade(profile, spec_path, [target.id], measure, stages=stages, overrides=overrides,
                                results_root=root, work_dir=runs / "regress" / f"seed{k}", seeds=[k],
                                any_seeds=True, log=log)
        m = record["metrics"]
        per_seed.append({"seed": k, "fvd": m["fvd"], "fvd_spread": m.get("fvd_spread"), "fvd_chunks": m["fvd_chunks"],
                         "fvd_extractor": m["fvd_extractor"], "config_hash": record["config_hash"],
                         "result": spec_relpath(seed_path(root, spec, profile, target.id, k)),
                         "git_commit": record.get("code_version", {}).get("git_commit"),
                         "wall_s": record.get("wall_s")})
    protocol = {(s["fvd_chunks"], s["fvd_extractor"]) for s in per_seed}
    if len(protocol) != 1:
        raise ValueError(f"the seeds' FVDs were measured under different protocols (N, extractor): {sorted(protocol)}")
    fvds = [s["fvd"] for s in per_seed]
    mean, std = statistics.mean(fvds), statistics.stdev(fvds)
    header = run_record(cfg)
    shared_dir = spec_relpath(runs / "shared")
    baseline = {
        "baseline_format": BASELINE_FORMAT, "experiment": spec.experiment,
        "spec": {"path": spec_relpath(spec.path), "version": spec.version}, "profile": profile,
        "row": target.id, "row_name": target.name, "config_hash": header["config_hash"],
        "fvd_chunks": per_seed[0]["fvd_chunks"], "fvd_extractor": per_seed[0]["fvd_extractor"],
        "seeds": per_seed, "mean": mean, "std": std, "n": len(fvds),
        "gate": {"rule": "fail when fvd > mean + max(k·std, floor·mean)", "k": FVD_K, "floor": FVD_FLOOR,
                 "threshold": fvd_threshold(mean, std)},
        "shared_stages": ("reseeded per seed" if reseed_shared else
                          f"profile seed {cfg.seed}, the main cascade's ({shared_dir})"),
        "overrides": overrides, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "config": header["config"], "provenance": provenance(),
    }
    path = fvd_baseline_path(spec, profile, results_root)
    atomic_write_json(path, baseline)
    log(f"fvd baseline [{profile}] row {target.id}: {mean:.2f} ± {std:.2f} over seeds {seeds} → {path}")
    return baseline


# --------------------------------------------------------------------------- CLI


def _spec_file(path: str) -> str:
    return path if Path(path).exists() or Path(path).is_absolute() else str(REPO_ROOT / path)


def _fvd(args) -> Gate:
    return fvd_gate(args.profile, _spec_file(args.spec), args.results, args.row, args.overrides)


def _fps(args) -> Gate:
    return fps_gate(args.profile, args.baseline, args.threads, args.overrides)


def _run(*gates: Callable[[], Gate]) -> None:
    """Run the gates in order, printing each verdict as it comes; exit with `exit_code`."""
    done = []
    for gate in gates:
        done.append(gate())
        print(done[-1].message, file=sys.stdout if done[-1].status == "pass" else sys.stderr, flush=True)
    code = exit_code(done)
    if code:
        raise SystemExit(code)


def _cmd_check(args):
    _run(lambda: _fvd(args), lambda: _fps(args))  # the cheap one first


def _cmd_fps(args):
    _run(lambda: _fps(args))


def _cmd_fvd(args):
    _run(lambda: _fvd(args))


def _cmd_baseline_fvd(args):
    # `--seeds 0 1 2 key=value` would hand the overrides to --seeds: take them back
    seeds = [s for s in args.seeds if "=" not in s]
    args.overrides = [*args.overrides, *(s for s in args.seeds if "=" in s)]
    bad = [s for s in seeds if not s.lstrip("-").isdigit()]
    if bad:
        print(f"dreamer4: regress baseline-fvd: --seeds takes integers, got {bad}", file=sys.stderr)
        raise SystemExit(2)
    try:
        baseline_fvd(args.profile, [int(s) for s in seeds], _spec_file(args.spec), args.row, args.overrides,
                     args.results, reseed_shared=args.reseed_shared)
    except ConfigError:
        raise  # `dreamer4.cli.main` prints it, exit 2
    except (ValueError, NotImplementedError) as e:  # too few seeds; a placeholder stage or measure
        print(f"dreamer4: regress baseline-fvd: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def add_parser(sub) -> None:
    """Register `regress check|fps|fvd|baseline-fvd` on an argparse subparsers object (for `dreamer4.cli`)."""
    from dreamer4.config import PROFILES

    grp = sub.add_parser("regress", help="regression gates: FPS and FVD against committed baselines "
                                         "(exit 1 on a regression, 2 on missing inputs)"
                         ).add_subparsers(dest="sub", required=True)
    for name, func, text in (
            ("check", _cmd_check, "both gates (make regress)"),
            ("fps", _cmd_fps, f"normalized interactive FPS vs benchmarks/baselines/<profile>-fps.json "
                              f"(fails below -{100 * FPS_TOLERANCE:.0f}%%)"),
            ("fvd", _cmd_fvd, "the final cascade row's FVD vs results/<experiment>/<profile>/fvd_baseline.json "
                              f"(fails above mean + max({FVD_K:g}·std, {100 * FVD_FLOOR:.0f}%% of mean))"),
            ("baseline-fvd", _cmd_baseline_fvd, "measure the final row per seed and write fvd_baseline.json "
                                                "(trains one model per seed; resumable)")):
        p = grp.add_parser(name, help=text)
        p.add_argument("--profile", default="small", choices=PROFILES)
        p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides of the profile config")
        if name != "fps":
            p.add_argument("--spec", default="ablations/cascade.yaml", help="spec file (default: %(default)s)")
            p.add_argument("--results", default="results", help="results root (default: %(default)s)")
            p.add_argument("--row", default=None, help="row id (default: the spec's last row)")
        if name in ("check", "fps"):
            p.add_argument("--baseline", default=None,
                           help="FPS baseline (default: benchmarks/baselines/<profile>-fps.json)")
            p.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
        if name == "baseline-fvd":
            p.add_argument("--seeds", nargs="+", default=["0", "1", "2"], metavar="K",
                           help=f"seeds (at least {FVD_MIN_SEEDS}; default: 0 1 2)")
            p.add_argument("--reseed-shared", action="store_true",
                           help="reseed the shared stages too (each seed trains its own tokenizer)")
        p.set_defaults(func=func)
