"""Action generalization (paper §4.3, `fig:actgen`): how many action labels ground the world model,
and whether the grounding extrapolates to a domain seen only in unlabeled video.
`make table-actgen` = `dreamer4 actgen run` then `dreamer4 actgen table`; docs/actgen.md.

Spec (`ablations/actgen.yaml`; format, loading and the current-result rule in
`dreamer4.experiments.actgen_spec`): rows differ in their action labels alone.

Pipeline, per invocation (every stage resumable, every row skipped while its result is current):
1. shared: a dataset of both domains (`collect`, overworld then nether into one folder), one
   tokenizer trained on all of it, one latent cache (`encode_dataset`), the evaluation windows;
2. per row: a dynamics model (`train_dynamics`) on all videos with the row's labels — the *first*
   episodes in dataset order (`dreamer4.data.loader`), counted and recorded (`label_stats`);
3. evaluation: N holdout windows per domain of C context + H generated frames; the model generates
   H frames from the C true context latents with the true actions (`InteractiveSampler`), decoded to
   pixels by the tokenizer (`StreamDecoder`, context prefilled), PSNR / SSIM per frame against the
   recorded frames (`dreamer4.metrics.image`), averaged per window. A model that never saw a label
   (the 0% reference) is evaluated unlabeled: its action embeddings never received a gradient, and
   "trained without actions" means no action conditioning at all.

Normalisation (table time, from the result files only): rel = (m − m0)/(m100 − m0) with m0, m100 the
zero and full rows on the same windows. All models are evaluated on the same windows with the same
noise, so a paired bootstrap over windows (`actgen_report.relative_scores`) estimates the evaluation noise of the
gap m100 − m0 and of each row's relative score; the spec's claims are decided from those 95%
intervals (reproduced / contradicted / inconclusive, docs/actgen.md "Verdicts"), and rel is shown only
where the gap itself is reproduced. Training-seed noise is not estimated (one model per row).

Result files: `results/actgen/<profile>/<row>.json` (`dreamer4.experiments.cascade.make_record`:
metrics, run_record provenance, spec version, row diff; plus the measured `protocol`), written
atomically; a row is re-measured when its config hash, the spec version or the measured protocol
change. Tables: `table.{md,csv,tex}` next to them, rendered by `dreamer4.report.tables`. Frames of
a few windows per row for the rollout strip (`paper_figs/fig_openl.py`): `frames/<row>.{npz,json}`
(`write_frames`), written with the row's result.

Dimension letters: N windows, T = C + H frames per window, B windows per generation batch.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from dreamer4.config import Config
from dreamer4.records import config_hash
from dreamer4.data.episodes import DOMAINS
from dreamer4.experiments.actgen_spec import (
    SPEC_PATH,
    RECIPE_STAGES,
    GoldenSource,
    context_frames,
    current,
    load_actgen_spec,
    measured_protocol,
    resolve_actgen,
    tokenizer_config,
)
from dreamer4.experiments.cascade import Progress, claim, make_record, read_result, result_path, results_dir
from dreamer4.experiments.windows import Windows, generate_pixels, holdout_windows, summarise, tokenizer_ceiling
from dreamer4.experiments.resolve import select
from dreamer4.experiments.spec import ResolvedRow, Spec
from dreamer4.io import atomic_write_bytes, atomic_write_json

FRAME_WINDOWS = 2  # windows per evaluation domain whose frames are kept (`write_frames`, fig:openl)
FRAMES_FORMAT = 1  # bump when the frames file layout changes


# --------------------------------------------------------------------------- labels


def label_stats(dataset, loader_cfg) -> dict:
    """Which train episodes keep their action labels under `loader_cfg` — the loader's rule
    (`SequenceLoader._label_mask`: eligible domains, then the prefix in dataset order nearest to
    `action_label_frac` of the eligible frames), counted without reading any episode."""
    from dreamer4.data.loader import labeled_prefix

    train = dataset.select("train")
    doms = loader_cfg.action_label_domains
    eligible = [e for e in train if doms is None or e.domain in doms]
    k = labeled_prefix(np.array([e.frames for e in eligible], np.int64), loader_cfg.action_label_frac) if eligible else 0
    labelled = eligible[:k]
    train_frames = sum(e.frames for e in train)
    frames = sum(e.frames for e in labelled)
    return {
        "frac_nominal": loader_cfg.action_label_frac,
        "domains_nominal": list(doms) if doms is not None else list(DOMAINS),
        "episodes": k, "train_episodes": len(train), "eligible_episodes": len(eligible),
        "frames": frames, "train_frames": train_frames,
        "frac_realised": frames / train_frames if train_frames else 0.0,
        "by_domain": {d: sum(e.domain == d for e in labelled) for d in DOMAINS},
        "files": [e.file for e in labelled],
    }


# --------------------------------------------------------------------------- evaluation


def generate_scores(model, tok, cfg: Config, win: Windows, *, actions: bool, batch: int, seed: int,
                    frames: Path | None = None) -> dict:
    """The protocol for one model (module docstring, step 3); `actions=False`: unlabeled throughout.
    `frames`: also keep a few windows' frames there for the rollout strip (`write_frames`)."""
    pixels = generate_pixels(model, tok, cfg, win, batch=batch, seed=seed, actions=actions)
    if frames is not None:
        write_frames(frames, win, pixels, cfg, actions)
    return summarise([pixels], win)


def frames_path(results_root: str | Path, spec: Spec, profile: str, row_id: str) -> Path:
    """`results/actgen/<profile>/frames/<row>.npz` (+ its `.json` sidecar): the rollout strip's frames."""
    return results_dir(results_root, spec, profile) / "frames" / f"{row_id}.npz"


def write_frames(path: str | Path, win: Windows, pixels: np.ndarray, cfg: Config, eval_actions: bool,
                 per_domain: int = FRAME_WINDOWS) -> Path:
    """The first `per_domain` windows of every domain as uint8 arrays, for `paper_figs/fig_openl.py`.

    `<row>.npz`: `truth`, `generated` (W, H, h, w, 3) the recorded and the generated frames of the
    H generated steps; `context` (W, h, w, 3) the last context frame (absent when C = 0); `action`
    (W, H) the recorded actions, `action[:, t]` produced frame t (fed only when `eval_actions`).
    `<row>.json`: what the arrays are, the windows, the row's config hash, provenance. Both atomic,
    the sidecar last (a reader checks the sidecar's config hash against the row's result file)."""
    from dreamer4.records import provenance
    from dreamer4.envs.crafter import ACTION_NAMES

    path = Path(path)
    keep = [i for d in dict.fromkeys(win.domain) for i in [j for j, x in enumerate(win.domain) if x == d][:per_domain]]
    C = win.context
    arrays = {"truth": win.image[keep, C:], "generated": pixels[keep], "action": win.action[keep, C:]}
    if C:
        arrays["context"] = win.image[keep, C - 1]
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    meta = {"format": FRAMES_FORMAT, "experiment": "actgen", "profile": cfg.profile, "config_hash": config_hash(cfg),
            "context": C, "horizon": win.horizon, "eval_actions": bool(eval_actions),
            "windows": [{"id": win.ids[i], "domain": win.domain[i]} for i in keep],
            "arrays": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
            "action_names": list(ACTION_NAMES) if cfg.dynamics.action_space == "crafter" else None,
            "provenance": provenance()}
    atomic_write_json(path.with_suffix(".json"), meta)
    return path


# --------------------------------------------------------------------------- shared stages and rows


def shared_tokenizer(tok_cfg: Config, data_dir: Path, work_dir: Path, golden: GoldenSource | None,
                     progress: Callable) -> tuple[Path, str, dict]:
    """The run folder of the tokenizer every row shares, a name for its latent cache, and what the
    records say of it: trained here (`tok_cfg`), or the golden bundle's, unpacked once (never trained)."""
    from dreamer4.train.tokenizer import train_tokenizer

    if golden is not None:
        from dreamer4.world_model import load_tokenizer_part, unpack_run

        card = golden.tokenizer_card()
        name = f"golden-{str(card.get('sha256'))[:12]}"
        tok_dir = work_dir / "shared" / f"tokenizer-{name}"
        if not (tok_dir / "checkpoints" / "last.pt").is_file():  # written last, atomically
            progress(f"stage tokenizer (the bundle's: {golden.bundle})")
            tok, cfg, card = load_tokenizer_part(golden.bundle)
            unpack_run(tok_dir, cfg, tok, card.get("steps") or 0)
        about = {"source": str(golden.bundle), "sha256": card.get("sha256"), "steps": card.get("steps"),
                 "psnr": None, "lpips_backbone": ((card.get("trained") or {}).get("provenance") or {}).get("lpips_backbone")}
        return tok_dir, name, about
    tok_hash = config_hash(tok_cfg)
    tok_dir = work_dir / "shared" / f"tokenizer-{tok_hash}"
    done = tok_dir / "results.json"
    if not (done.is_file() and json.loads(done.read_text()).get("config_hash") == tok_hash):
        progress("stage tokenizer (train)")
        train_tokenizer(tok_cfg, run_dir=tok_dir, data_dir=data_dir)
    trained = json.loads(done.read_text())
    return tok_dir, tok_hash, {"psnr": trained.get("final", {}).get("psnr"),
                               "lpips_backbone": trained.get("provenance", {}).get("lpips_backbone")}


def prepare_shared(tok_cfg: Config, protocol: dict, eval_domains: Iterable[str], data_dir: Path, work_dir: Path,
                   progress: Callable, golden: GoldenSource | None = None) -> dict:
    """Dataset (both domains), tokenizer, latent cache, evaluation windows and their ceiling."""
    from dreamer4.data.collect import collect
    from dreamer4.train.encode import encode_dataset, load_tokenizer
    from dreamer4.train.loop import resolve_device

    for domain in DOMAINS:
        progress(f"stage dataset ({domain})")
        ds = collect(tok_cfg, out=data_dir, domain=domain)  # resumable: skips recorded episodes
    tok_dir, tok_name, tok_about = shared_tokenizer(tok_cfg, data_dir, work_dir, golden, progress)
    progress("stage latents (encode)")
    lat_dir = encode_dataset(tok_cfg, run_dir=tok_dir, data_dir=data_dir, out=work_dir / "shared" / f"latents-{tok_name}")
    device = resolve_device(tok_cfg.train.device)
    tok, tok_info = load_tokenizer(tok_dir, tok_cfg, device)
    C = context_frames(protocol, tok_cfg)
    progress("stage evaluation windows")
    windows = holdout_windows(ds, lat_dir, eval_domains, protocol["windows"], C, protocol["horizon"])
    ceiling = {d: {k: v[k] for k in ("psnr", "ssim", "windows")}
               for d, v in tokenizer_ceiling(tok, windows, protocol["batch"]).items()}
    return {"dataset": ds, "data_dir": data_dir, "tokenizer": tok, "tokenizer_info": tok_info | tok_about,
            "latents_dir": lat_dir, "windows": windows, "ceiling": ceiling, "device": device}


def measure(row: ResolvedRow, shared: dict, out_dir: Path, protocol: dict, progress: Callable,
            frames: Path | None = None) -> dict:
    """Train the row's dynamics model (resumable) and evaluate it on every evaluation domain;
    `frames`: where to keep the rollout strip's frames (`write_frames`)."""
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.train.checkpoint import load_model_weights
    from dreamer4.train.dynamics import train_dynamics

    cfg = row.config
    labels = label_stats(shared["dataset"], cfg.loader)
    init, trained = None, {}
    for name, stage_cfg in [*row.stages, ("dynamics", cfg)]:  # each stage continues from the previous one
        run_dir = out_dir / name
        done = run_dir / "results.json"
        if done.is_file() and json.loads(done.read_text()).get("config_hash") == config_hash(stage_cfg):
            record = json.loads(done.read_text())
        else:
            progress(f"train {name} ({labels['episodes']}/{labels['train_episodes']} train episodes labelled)")
            record = train_dynamics(stage_cfg, run_dir=run_dir, latents_dir=shared["latents_dir"],
                                    data_dir=shared["data_dir"], init_from=init)
        init = run_dir / "checkpoints" / "last.pt"
        trained[name] = {k: record.get(k) for k in ("config_hash", "steps", "train_time_s", "stopped_by",
                                                    "train_step_s")}
    device = shared["device"]
    model = DynamicsModel.from_config(cfg).to(device)
    load_model_weights(run_dir / "checkpoints" / "last.pt", model, map_location=device)
    model.eval()
    actions = labels["frames"] > 0  # a model that never saw a label is evaluated without actions
    win = shared["windows"]
    progress(f"evaluate ({len(win.ids)} windows{'' if actions else ', unlabeled'})")
    domains = generate_scores(model, shared["tokenizer"], cfg, win, actions=actions, batch=protocol["batch"],
                              seed=protocol["seed"], frames=frames)
    final = record.get("final", {})
    return {
        "psnr": float(np.mean([v for d in domains.values() for v in d["psnr_per_window"]])),
        "ssim": float(np.mean([v for d in domains.values() for v in d["ssim_per_window"]])),
        "domains": domains,
        "eval_actions": actions,
        "labels": labels,
        "ceiling": shared["ceiling"],
        "train": {k: record.get(k) for k in ("steps", "train_time_s", "stopped_by", "train_step_s", "params")}
        | {"holdout_loss": final.get("holdout_loss"), "rollout_mse": final.get("rollout_mse")}
        | ({"stages": trained} if row.stages else {}),
        "tokenizer": shared["tokenizer_info"],
        "device": str(device),
    }


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_actgen(profile: str, spec_path: str | Path = SPEC_PATH, rows: Iterable[str] | None = None, *,
               overrides: Iterable[str] = (), results_root: str | Path = "results", data_dir: str | Path | None = None,
               work_dir: str | Path | None = None, log: Callable[[str], None] = _stderr,
               prepare_only: bool = False, claims: str | Path | None = None) -> list[dict]:
    """Measure every (selected) row without a current result; return the selected rows' records.
    `data_dir` / `work_dir`: the dataset folder (default: the spec's `data_dir`) and the folder of
    the shared stages and row runs (default `runs/<profile>/actgen`); where, not what, so they are
    not part of any config. `prepare_only`: the shared stages alone (if any row needs measuring).
    `claims`: a folder shared with other processes (`--jobs`, `cascade.run_parallel`): a row is
    measured by whichever process claims it first; rows measured elsewhere are left out."""
    spec = load_actgen_spec(spec_path)
    protocol = spec.protocol_at(profile)
    resolved = resolve_actgen(spec, profile, overrides)
    chosen = select(resolved, rows)
    label = f"{spec.spec.experiment}/{profile}"
    records, todo = {}, []
    for row in chosen:
        record = read_result(result_path(results_root, spec.spec, profile, row.id))
        why = current(record, row, spec, protocol)
        if why is None:
            records[row.id] = record
            log(f"[{label}] row {row.id}: current result kept (config {row.config_hash})")
        else:
            todo.append(row)
            if record is not None:
                log(f"[{label}] row {row.id}: will re-measure ({why})")
    if not todo:
        log(f"[{label}] nothing to do: {len(chosen)} rows have current results")
        return [records[r.id] for r in chosen]

    tok_cfg = tokenizer_config(spec, resolved, profile)
    data_dir = Path(data_dir) if data_dir is not None else tok_cfg.path(tok_cfg.data_dir)
    root = Path(work_dir) if work_dir is not None else tok_cfg.path(tok_cfg.runs_dir) / spec.spec.experiment
    eval_domains = [d for d in DOMAINS if any(d in p.eval_domains for p in spec.panels)]
    progress = Progress(label, len(todo), log)
    log(f"[{label}] {len(todo)} of {len(chosen)} rows to measure: {', '.join(r.id for r in todo)}")
    shared = prepare_shared(tok_cfg, protocol, eval_domains, data_dir, root, progress, spec.golden_at(profile))
    if prepare_only:
        return []
    for k, row in enumerate(todo):
        if claims is not None and not claim(claims, row.id, row.config.seed):
            continue
        progress.start_row(row, f"{k + 1}/{len(todo)}")
        t0 = time.perf_counter()
        metrics = measure(row, shared, root / f"{row.id}-{row.config_hash}", protocol, progress,
                          frames=frames_path(results_root, spec.spec, profile, row.id))
        record = make_record(spec.spec, profile, row, metrics, time.perf_counter() - t0)
        record["protocol"] = measured_protocol(protocol, row, spec)
        if row.stages:  # the earlier stages' resolved configs, beside the final stage's `config`
            from dreamer4.records import to_dict

            record["stages"] = {name: {"config_hash": config_hash(c), "config": to_dict(c)} for name, c in row.stages}
        atomic_write_json(result_path(results_root, spec.spec, profile, row.id), record)
        records[row.id] = record
        progress.end_row()
    return [records[r.id] for r in chosen if r.id in records]


# --------------------------------------------------------------------------- command line


def _cmd_run(args) -> None:
    rows = [r for item in args.rows for r in item.split(",") if r] if args.rows else None
    common = dict(overrides=args.overrides, results_root=args.results, data_dir=args.data, work_dir=args.work_dir)
    if args.jobs > 1:  # shared stages here, then the rows as a work queue over `jobs` processes
        from dreamer4.experiments.cascade import run_parallel

        run_actgen(args.profile, args.spec, rows, prepare_only=True, **common)
        argv = ["actgen", "run", "--spec", args.spec, "--profile", args.profile, "--results", args.results,
                *([f"--rows={','.join(rows)}"] if rows else []), *([f"--data={args.data}"] if args.data else []),
                *([f"--work-dir={args.work_dir}"] if args.work_dir else []), *args.overrides]
        run_parallel(argv, args.jobs)
        return
    run_actgen(args.profile, args.spec, rows, claims=args.claims, **common)


def _cmd_table(args) -> None:
    from dreamer4.experiments.actgen_report import write_tables

    paths = write_tables(args.profile, args.spec, args.results, args.overrides)
    print(paths["md"].read_text(), end="")
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)


def _cmd_show(args) -> None:
    from dreamer4.experiments.resolve import format_rows

    spec = load_actgen_spec(args.spec)
    print(format_rows(spec.spec, resolve_actgen(spec, args.profile, args.overrides), args.profile), end="")
    golden = spec.golden_at(args.profile)
    if golden is not None:
        print(f"\nstages per row: {' → '.join(RECIPE_STAGES)} of {golden.recipe} (shown: the last), on the tokenizer "
              f"of {golden.bundle} (sha256 {str(golden.tokenizer_card().get('sha256'))[:12]}…)")
    p = spec.protocol_at(args.profile)
    print(f"\nprotocol: {p}\npanels: " + "; ".join(f"{q.id}: {', '.join(q.rows)} on {'+'.join(q.eval_domains)} "
                                                   f"(0% = {q.zero}, 100% = {q.full})" for q in spec.panels))


def add_parser(sub) -> None:
    """Register `actgen run` / `actgen table` on an argparse subparsers object (for `dreamer4.cli`)."""
    from dreamer4.config import PROFILES

    grp = sub.add_parser("actgen", help="action generalization (fig:actgen)").add_subparsers(dest="sub", required=True)
    for name, func, text in (("run", _cmd_run, "train and evaluate every row without a current result (resumable)"),
                             ("table", _cmd_table, "write table.{md,csv,tex} from the result files"),
                             ("show", _cmd_show, "resolve the spec at a profile: each row's diff, protocol, panels")):
        p = grp.add_parser(name, help=text)
        p.add_argument("--spec", default=str(SPEC_PATH), help="spec file (default: ablations/actgen.yaml)")
        p.add_argument("--profile", default="small", choices=PROFILES)
        p.add_argument("--results", default="results", help="results root (default: %(default)s)")
        p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides of the profile config")
        if name == "run":
            p.add_argument("--rows", action="append", metavar="ID[,ID...]", help="only these rows (repeatable)")
            p.add_argument("--data", default=None, help="dataset folder (default: the spec's data_dir)")
            p.add_argument("--work-dir", default=None, help="shared stages and row runs (default: runs/<profile>/actgen)")
            p.add_argument("--jobs", type=int, default=1, metavar="N",
                           help="measure rows in N processes at once (one thread each suits a 2-core machine)")
            p.add_argument("--claims", default=None, help=argparse.SUPPRESS)  # --jobs's work queue
        p.set_defaults(func=func)
