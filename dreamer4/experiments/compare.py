"""`dreamer4 compare A B`: did my change help? Two world models on the same holdout windows and the same
generation seeds, every metric as a paired difference A − B with a 95% interval and a one-line verdict
(README "Did my change help?"; docs/cascade.md "Regression gates").

A and B are each a bundle folder (`dreamer4.world_model`), `golden` (the shipped `checkpoints/<profile>/`),
or a run folder: a dynamics run (`config.yaml` + `checkpoints/last.pt`, or a cascade row folder holding
`dynamics/`) with its tokenizer run (`--tokenizer-a/-b`, else the one tokenizer run under
`runs/<profile>/` whose tokenizer config the dynamics was trained with).

Protocol: the quality gate's (`dreamer4.experiments.quality`: context frames encoded by each model's own
tokenizer, continuations from the recorded actions, batch k's noise seeded `seed + k`, fp32, one thread)
on `--windows` windows of the committed gate frames, or of a dataset's holdout (`--data`). Metrics:
- PSNR / SSIM: per window (mean over the H steps) and per step; the interval is a percentile bootstrap
  over windows of the paired differences (the windows are the unit: A and B see the same one).
- FVD / KVD (I3D fp32, one 16-frame clip per window): a paired bootstrap over the same clips — each
  resample draws windows and uses A's, B's and the recorded clips of those windows, so the interval is
  of FVD(A) − FVD(B) under resampling of the evaluation set. FVD at N ≪ 400 features is biased upward
  (both sides alike; the difference is what is judged); KVD is unbiased.
- FPS: normalized interactive FPS (`dreamer4.experiments.fps`: batch 1, KV cache, each model at its own K,
  decoded, fastest frame and reference unit) of A and B measured alternately in one process, each
  bracketed by the reference workload; the ratio A / B with a t-interval over the repeats on the log scale.
Verdict per metric: "A better" / "A worse" when the 95% interval excludes 0 (1 for the FPS ratio),
else "no detectable difference at this N". Writes `compare.json` (everything, with provenance) and
`compare.md` (`dreamer4.report.compare`, from the JSON only) into `--out`.
"""

from __future__ import annotations

import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from dreamer4.config import REPO_ROOT
from dreamer4.errors import ConfigError
from dreamer4.experiments import quality as Q
from dreamer4.io import atomic_write_json, atomic_write_text

RESAMPLES = 1000  # bootstrap resamples for PSNR / SSIM / KVD
FVD_RESAMPLES = 300  # FVD needs two 400×400 eigendecompositions per model and resample (~0.1 s)
LEVEL = 0.95
HIGHER_IS_BETTER = {"psnr": True, "ssim": True, "fvd": False, "kvd": False, "fps": True}


# --------------------------------------------------------------------------- models


def _is_bundle(path: Path) -> bool:
    return (path / "dynamics.json").is_file() or (path / "dynamics.pt").is_file()


def _dynamics_run(path: Path) -> Path:
    if (path / "dynamics" / "config.yaml").is_file() and not (path / "config.yaml").is_file():
        return path / "dynamics"  # a cascade row folder
    return path


def find_tokenizer_run(dynamics_run: Path, profile: str) -> Path:
    """The tokenizer run a dynamics run was trained on: the one candidate under `runs/<profile>/`
    (`tokenizer`, `shared/tokenizer-*`) or beside the run whose tokenizer config equals the run's."""
    import yaml

    from dreamer4.config import Config
    from dreamer4.config_load import merge
    from dreamer4.records import to_dict

    def tok_section(run: Path):
        data = yaml.safe_load((run / "config.yaml").read_text())
        return to_dict(merge(Config(), data, str(run / "config.yaml")).tokenizer)

    want = tok_section(dynamics_run)
    roots = [dynamics_run.parent, dynamics_run.parent.parent, REPO_ROOT / "runs" / profile,
             REPO_ROOT / "runs" / profile / "shared"]
    found = []
    for root in roots:
        for cand in sorted(root.glob("tokenizer*")) if root.is_dir() else []:
            if (cand / "config.yaml").is_file() and (cand / "checkpoints" / "last.pt").is_file() \
                    and cand.resolve() not in found and tok_section(cand) == want:
                found.append(cand.resolve())
    if len(found) != 1:
        what = "no tokenizer run" if not found else f"{len(found)} tokenizer runs ({', '.join(map(str, found))})"
        raise ConfigError(f"dynamics run {str(dynamics_run)!r}: {what} with its tokenizer config under "
                          f"runs/{profile}/; name it with --tokenizer-a/--tokenizer-b")
    return found[0]


def _rel(path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path)


def resolve_model(spec: str, profile: str, tokenizer: str | None = None):
    """(WorldModel, identity dict) of `golden`, a bundle folder or a run folder (module docstring)."""
    from dreamer4.world_model import from_runs, load_world_model, sha256_file

    if spec == "golden":
        wm = load_world_model("golden", profile)
        return wm, {"spec": spec, "kind": "bundle", "path": _rel(Q.bundle_dir(profile)),
                    "sha256": {p: wm.cards[p].get("sha256") for p in wm.cards}}
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(f"no model at {spec!r}: expected 'golden', a bundle folder or a run folder")
    if _is_bundle(path):
        wm = load_world_model(path, profile)
        return wm, {"spec": spec, "kind": "bundle", "path": _rel(path),
                    "sha256": {p: wm.cards[p].get("sha256") for p in wm.cards}}
    dyn = _dynamics_run(path)
    tok = Path(tokenizer) if tokenizer else find_tokenizer_run(dyn, profile)
    wm = from_runs(tok, dyn)
    return wm, {"spec": spec, "kind": "runs", "dynamics_run": _rel(dyn), "tokenizer_run": _rel(tok),
                "sha256": {"tokenizer": sha256_file(tok / "checkpoints" / "last.pt"),
                           "dynamics": sha256_file(dyn / "checkpoints" / "last.pt")}}


def _describe(wm, ident: dict) -> dict:
    cfg = wm.cfg
    return {**ident, "name": wm.name, "config_hash": wm.cards.get("dynamics", {}).get("config_hash"),
            "steps": wm.cards.get("dynamics", {}).get("steps"), "sampling_steps": cfg.sampling.steps,
            "context_signal": cfg.sampling.context_signal, "prediction": cfg.objective.prediction,
            "shortcut": cfg.objective.shortcut, "interim": wm.cards.get("dynamics", {}).get("interim", False),
            "params": {p: sum(x.numel() for x in getattr(wm, p).parameters()) for p in ("tokenizer", "dynamics")}}


# --------------------------------------------------------------------------- statistics


def _interval(boot: np.ndarray) -> list[float]:
    a = (1 - LEVEL) / 2
    return [float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a))]


def verdict(metric: str, ci: list[float], null: float = 0.0) -> str:
    """'A better' / 'A worse' when the interval excludes `null`, else no detectable difference."""
    if ci[0] > null or ci[1] < null:
        up = ci[0] > null
        return "A better" if up == HIGHER_IS_BETTER[metric] else "A worse"
    return "no detectable difference at this N"


def paired_mean(a: np.ndarray, b: np.ndarray, rng: np.random.Generator) -> dict:
    """Mean of a − b over the units (rows) and its percentile-bootstrap interval over units."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    idx = rng.integers(len(d), size=(RESAMPLES, len(d)))
    return {"a": float(np.mean(a)), "b": float(np.mean(b)), "diff": float(d.mean()),
            "ci95": _interval(d[idx].mean(axis=1))}


def paired_distribution_metric(fn: Callable[[np.ndarray, np.ndarray], float], gen_a: np.ndarray, gen_b: np.ndarray,
                               ref: np.ndarray, rng: np.random.Generator, resamples: int) -> dict:
    """fn(gen, ref) for A and B and the paired bootstrap of fn(A) − fn(B) over windows (module docstring)."""
    a, b = fn(gen_a, ref), fn(gen_b, ref)
    n, boot = len(ref), []
    for _ in range(resamples):
        i = rng.integers(n, size=n)
        boot.append(fn(gen_a[i], ref[i]) - fn(gen_b[i], ref[i]))
    return {"a": a, "b": b, "diff": a - b, "ci95": _interval(np.asarray(boot)), "resamples": resamples}


def _fvd(gen: np.ndarray, ref: np.ndarray) -> float:
    from dreamer4.metrics.fvd import FVDStats, fvd_from_stats

    return fvd_from_stats(FVDStats.from_features(gen, "x"), FVDStats.from_features(ref, "x")).fvd


def _kvd(gen: np.ndarray, ref: np.ndarray) -> float:
    from dreamer4.metrics.fvd import kvd

    return kvd(gen, ref)


def fps_pair(models: list, repeats: int, frames: int, log: Callable[[str], None]) -> dict:
    """Normalized FPS of two models measured alternately (module docstring): ratio A / B with a
    t-interval over the repeats on the log scale."""
    from scipy import stats

    from dreamer4.experiments.fps import ReferenceWorkload, frame_seconds
    from dreamer4.sampling import InteractiveSampler, StreamDecoder

    samplers = [InteractiveSampler(wm.dynamics, wm.cfg.objective, wm.cfg.sampling, decode=StreamDecoder(wm.tokenizer))
                for wm in models]
    ref = ReferenceWorkload("cpu")
    with Q._one_thread():
        ref.seconds(1)
        for s in samplers:  # warm-up: allocator, kernels
            frame_seconds(s, frames=1)
        # ref, A, ref, B, ref, A, ref, B, …, ref: repeat r of model m sits between ref timings 2r + m and 2r + m + 1
        ref_s, raw = [ref.seconds(3)], {0: [], 1: []}
        for r in range(repeats):
            for m, s in enumerate(samplers):
                raw[m].append(1.0 / min(frame_seconds(s, frames=frames, seed=r)))  # fastest frame, as the FPS gate
                ref_s.append(ref.seconds(3))
    norm = {m: [raw[m][r] * (ref_s[2 * r + m] + ref_s[2 * r + m + 1]) / 2 for r in range(repeats)] for m in (0, 1)}
    logs = np.log(np.asarray(norm[0]) / np.asarray(norm[1]))
    mean = float(logs.mean())
    half = (float(stats.t.ppf(0.5 + LEVEL / 2, len(logs) - 1)) * float(logs.std(ddof=1)) / math.sqrt(len(logs))
            if len(logs) > 1 else math.inf)
    log(f"compare: FPS A {statistics.median(raw[0]):.2f}, B {statistics.median(raw[1]):.2f} (raw, 1 thread)")
    return {"a": statistics.median(norm[0]), "b": statistics.median(norm[1]), "ratio": math.exp(mean),
            "ci95": [math.exp(mean - half), math.exp(mean + half)], "repeats": repeats, "frames": frames,
            "raw_fps_a": statistics.median(raw[0]), "raw_fps_b": statistics.median(raw[1]),
            "steps_a": samplers[0].steps, "steps_b": samplers[1].steps, "normalized_a": norm[0],
            "normalized_b": norm[1], "reference_s": ref_s, "threads": 1, "unit": "frames per reference unit"}


# --------------------------------------------------------------------------- compare


def compare(a: str, b: str, profile: str = "small", windows: int | None = None, data: str | None = None,
            seed: int = 0, tokenizer_a: str | None = None, tokenizer_b: str | None = None, fps: bool = True,
            fps_repeats: int = 5, fps_frames: int = 16, extractor=None, out: str | Path | None = None,
            log: Callable[[str], None] = print) -> dict:
    """Run the comparison (module docstring); write compare.json / compare.md into `out`; return the record."""
    import dataclasses

    from dreamer4.records import provenance
    from dreamer4.report.compare import render

    t0 = time.perf_counter()
    base = Q.PROTOCOLS.get(profile, Q.PROTOCOLS["small"])
    wm_a, id_a = resolve_model(a, profile, tokenizer_a)
    wm_b, id_b = resolve_model(b, profile, tokenizer_b)
    context = min(Q.FRAME_CONTEXT, wm_a.dynamics.context - 1, wm_b.dynamics.context - 1)
    if data is not None:
        with tempfile.TemporaryDirectory() as tmp:
            all_frames = Q.load_frames(Q.make_frames(data, Path(tmp) / "frames.npz", windows=windows or 64,
                                                     context=context, horizon=Q.HORIZON))
        source = f"holdout of {data}"
    else:
        all_frames = Q.load_frames()
        source = f"committed gate frames {Q.FRAMES_PATH.relative_to(REPO_ROOT)}"
    n = min(windows or len(all_frames.ids), len(all_frames.ids))
    prot = dataclasses.replace(base, windows=n, context=context, seed=seed, batch=min(base.batch, n))
    frames = Q.select(all_frames, prot)
    extractor = extractor if extractor is not None else Q.make_extractor(prot)
    log(f"compare: {n} windows ({source}), context {context}, horizon {prot.horizon}, seed {seed}; "
        f"A = {wm_a.name}, B = {wm_b.name}")
    evs = []
    for label, wm in (("A", wm_a), ("B", wm_b)):
        evs.append(Q.evaluate(wm, frames, prot, extractor))
        v = evs[-1]["values"]
        log(f"compare: {label}: PSNR {v['psnr']:.2f} dB, SSIM {v['ssim']:.4f}, FVD {v['fvd']:.1f}, "
            f"KVD {v['kvd']:.3f} ({evs[-1]['eval_s']:.0f} s)")
    ea, eb = evs
    rng = np.random.default_rng(seed)
    metrics = {}
    for m, key in (("psnr", "psnr_ws"), ("ssim", "ssim_ws")):
        entry = paired_mean(ea[key].mean(1), eb[key].mean(1), rng)
        entry["by_step"] = [paired_mean(ea[key][:, t], eb[key][:, t], rng) for t in range(prot.horizon)]
        for s in entry["by_step"]:
            s["verdict"] = verdict(m, s["ci95"])
        metrics[m] = entry
    ref = ea["ref_features"]
    metrics["fvd"] = paired_distribution_metric(_fvd, ea["gen_features"], eb["gen_features"], ref, rng, FVD_RESAMPLES)
    metrics["kvd"] = paired_distribution_metric(_kvd, ea["gen_features"], eb["gen_features"], ref, rng, RESAMPLES)
    for m in ("psnr", "ssim", "fvd", "kvd"):
        metrics[m]["verdict"] = verdict(m, metrics[m]["ci95"])
    if fps:
        f = fps_pair([wm_a, wm_b], fps_repeats, fps_frames, log)
        f["verdict"] = verdict("fps", f["ci95"], null=1.0)
        metrics["fps"] = f
    from dreamer4.experiments.fps import machine_class

    record = {"format": 1, "profile": profile, "a": _describe(wm_a, id_a), "b": _describe(wm_b, id_b),
              "protocol": {**dataclasses.asdict(prot), "frames": source, "frames_sha256": frames.sha256,
                           "window_ids": frames.ids, "fvd_extractor": extractor.extractor_id,
                           "resamples": RESAMPLES, "fvd_resamples": FVD_RESAMPLES, "level": LEVEL},
              "metrics": metrics, "machine_class": machine_class(), "wall_s": time.perf_counter() - t0,
              "provenance": provenance()}
    out = Path(out) if out is not None else REPO_ROOT / "results" / "compare" / profile / "latest"
    atomic_write_json(out / "compare.json", record)
    atomic_write_text(out / "compare.md", render(record))
    record["out"] = str(out)
    return record


def _cmd_compare(args):
    record = compare(args.a, args.b, args.profile, args.windows, args.data, args.seed, args.tokenizer_a,
                     args.tokenizer_b, fps=not args.no_fps, fps_repeats=args.fps_repeats, out=args.out,
                     log=lambda s: print(s, file=sys.stderr, flush=True))
    print((Path(record["out"]) / "compare.md").read_text(), end="")
    print(f"wrote {record['out']}/compare.{{json,md}}", file=sys.stderr)


def add_parser(sub) -> None:
    """Register `dreamer4 compare A B` (for `dreamer4.cli`)."""
    from dreamer4.config import PROFILES

    p = sub.add_parser("compare", help="two world models on the same holdout windows and seeds: paired "
                                       "differences with 95%% intervals and verdicts (did my change help?)")
    p.add_argument("a", metavar="A", help="'golden', a bundle folder, or a (dynamics) run folder")
    p.add_argument("b", metavar="B", help="the same for the model to compare against")
    p.add_argument("--profile", default="small", choices=PROFILES)
    p.add_argument("--windows", type=int, default=None, help="holdout windows (default: all of the frames file, 32)")
    p.add_argument("--data", default=None, help="draw the windows from this dataset's holdout instead")
    p.add_argument("--seed", type=int, default=0, help="generation and bootstrap seed (default: %(default)s)")
    p.add_argument("--tokenizer-a", default=None, help="tokenizer run of A when A is a run folder")
    p.add_argument("--tokenizer-b", default=None, help="tokenizer run of B when B is a run folder")
    p.add_argument("--no-fps", action="store_true", help="skip the FPS comparison")
    p.add_argument("--fps-repeats", type=int, default=5, help="alternating FPS repeats (default: %(default)s)")
    p.add_argument("--out", default=None, help="output folder (default: results/compare/<profile>/latest)")
    p.set_defaults(func=_cmd_compare)
