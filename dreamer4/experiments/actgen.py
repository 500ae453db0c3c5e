"""Action generalization (paper §4.3, `fig:actgen`): how many action labels ground the world model,
and whether the grounding extrapolates to a domain seen only in unlabeled video.
`make table-actgen` = `dreamer4 actgen run` then `dreamer4 actgen table`; docs/actgen.md.

Spec (`ablations/actgen.yaml`): the generic spec shape (`version`, `base`, `profiles`, cumulative
`rows`, resolved by `dreamer4.experiments.spec.resolve`) plus three keys of its own: `tokenizer`
(the shared tokenizer's `train.*` budget), `protocol` (evaluation) and `panels` (the figure's two
halves: rows, evaluation domains, the zero and full reference rows). Rows may change only the
action labels (`loader.action_label_frac`, `loader.action_label_domains`); anything else is an error,
so two rows differ in their labels alone.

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
gap m100 − m0; a gap below `protocol.sigma` of its bootstrap standard errors is reported as "not
resolved at this scale" instead of a percentage. Training-seed noise is not estimated (one model
per row).

Result files: `results/actgen/<profile>/<row>.json` (`dreamer4.experiments.cascade.make_record`:
metrics, run_record provenance, spec version, row diff; plus the measured `protocol`), written
atomically; a row is re-measured when its config hash, the spec version or the measured protocol
change. Tables: `table.{md,csv,tex}` next to them, rendered by `dreamer4.report.tables`. Frames of
a few windows per row for the rollout strip (`paper_figs/fig_openl.py`): `frames/<row>.{npz,json}`
(`write_frames`), written with the row's result.

Dimension letters: N windows, T = C + H frames per window, B windows per generation batch.
"""

from __future__ import annotations

import io
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import yaml

from dreamer4.config import REPO_ROOT, Config, _closest, config_hash
from dreamer4.data.episodes import DOMAINS
from dreamer4.experiments.cascade import (
    Progress,
    make_record,
    read_result,
    result_path,
    results_dir,
    staleness,
)
from dreamer4.experiments.windows import Windows, generate_pixels, holdout_windows, summarise, tokenizer_ceiling
from dreamer4.experiments.spec import (
    _ID,
    ResolvedRow,
    RowSpec,
    Spec,
    SpecError,
    _check_keys,
    _fail,
    _parse_overrides,
    resolve,
    select,
)
from dreamer4.io import atomic_write_bytes, atomic_write_json

SPEC_PATH = REPO_ROOT / "ablations" / "actgen.yaml"
TOTAL_HOURS = 2541  # the VPT dataset of the paper's §4.3
METRICS = ("psnr", "ssim")
LABEL_KEYS = ("loader.action_label_frac", "loader.action_label_domains")  # all a row may change

TOP_KEYS = ("version", "experiment", "description", "metrics", "base", "profiles", "rows",
            "tokenizer", "protocol", "panels")
ROW_KEYS = ("id", "name", "overrides", "paper", "note")
PAPER_KEYS = ("hours", "psnr_rel", "ssim_rel")
PANEL_KEYS = ("id", "name", "figure", "eval_domains", "zero", "full", "rows")
# Protocol: keys that define the measurement (a change re-measures) and table-time keys.
MEASURE_KEYS = ("horizon", "context", "windows", "seed")
PROTOCOL_KEYS = MEASURE_KEYS + ("batch", "bootstrap", "sigma")
FRAME_WINDOWS = 2  # windows per evaluation domain whose frames are kept (`write_frames`, fig:openl)
FRAMES_FORMAT = 1  # bump when the frames file layout changes


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class Panel:
    id: str
    name: str
    figure: str
    eval_domains: tuple[str, ...]
    zero: str
    full: str
    rows: tuple[str, ...]


@dataclass(frozen=True)
class ActgenSpec:
    spec: Spec  # the generic part (rows, base, profiles), for `resolve` and the result records
    tokenizer: dict  # profile → `train.*` overrides of the shared tokenizer's training
    protocol: dict  # the base protocol
    protocol_profiles: dict  # profile → protocol overrides
    panels: tuple[Panel, ...]

    def protocol_at(self, profile: str) -> dict:
        return {**self.protocol, **self.protocol_profiles.get(profile, {})}


def _check_protocol(data: Any, where: str, required: bool) -> dict:
    _check_keys(data, PROTOCOL_KEYS, where, required=PROTOCOL_KEYS if required else ())
    out = dict(data)
    for key, value in out.items():
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if key == "context" and value is None:
            continue
        if key in ("horizon", "windows", "batch", "bootstrap") and not (ok and isinstance(value, int) and value >= 1):
            _fail(where, f"{key} must be an integer ≥ 1, got {value!r}")
        if key == "context" and not (ok and isinstance(value, int) and value >= 0):
            _fail(where, f"context must be an integer ≥ 0 or null (= dynamics context − 1), got {value!r}")
        if key == "seed" and not (ok and isinstance(value, int)):
            _fail(where, f"seed must be an integer, got {value!r}")
        if key == "sigma" and not (ok and value > 0):
            _fail(where, f"sigma must be a number > 0, got {value!r}")
    return out


def load_actgen_spec(path: str | Path = SPEC_PATH) -> ActgenSpec:
    """Read and strictly validate an action-generalization spec (see the module docstring)."""
    from dreamer4.config import PROFILES

    path = Path(path)
    if not path.is_file():
        raise SpecError(f"spec file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SpecError(f"spec file {str(path)!r} is not valid YAML: {e}") from None
    where = str(path)
    _check_keys(data, TOP_KEYS, where, required=("version", "experiment", "metrics", "rows", "protocol", "panels"))
    version = data["version"]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        _fail(where, f"version must be an integer ≥ 1, got {version!r}")
    if not isinstance(data["experiment"], str) or not _ID.match(data["experiment"]):
        _fail(where, f"experiment must be a lower-case identifier, got {data['experiment']!r}")
    if list(data["metrics"]) != list(METRICS):
        _fail(where, f"metrics must be {list(METRICS)} (what this runner measures), got {data['metrics']!r}")

    def per_profile(block: Any, bwhere: str) -> dict:
        block = block or {}
        if not isinstance(block, dict):
            _fail(bwhere, f"expected a mapping of profile names, got {block!r}")
        for name in block:
            if name not in PROFILES:
                _fail(bwhere, f"unknown profile {name!r}; {_closest(str(name), PROFILES)}")
        return block

    base = _parse_overrides(data.get("base"), f"{where}: base")
    profiles = {p: _parse_overrides(o, f"{where}: profiles.{p}")
                for p, o in per_profile(data.get("profiles"), f"{where}: profiles").items()}
    tok = _check_keys(data.get("tokenizer") or {}, ("profiles",), f"{where}: tokenizer")
    tokenizer = {}
    for p, o in per_profile(tok.get("profiles"), f"{where}: tokenizer.profiles").items():
        tokenizer[p] = _parse_overrides(o, f"{where}: tokenizer.profiles.{p}")
        for key in tokenizer[p]:
            if not key.startswith("train."):
                _fail(f"{where}: tokenizer.profiles.{p}", f"{key!r}: only train.* keys may be set for the shared "
                                                          f"tokenizer (its architecture is the rows' tokenizer.*)")
    proto = dict(data["protocol"] or {})
    proto_profiles = per_profile(proto.pop("profiles", None), f"{where}: protocol.profiles")
    protocol = _check_protocol(proto, f"{where}: protocol", required=True)
    protocol_profiles = {p: _check_protocol(o, f"{where}: protocol.profiles.{p}", required=False)
                         for p, o in proto_profiles.items()}

    rows_data = data["rows"]
    if not isinstance(rows_data, list) or not rows_data:
        _fail(where, "rows must be a non-empty list")
    rows, seen = [], set()
    for i, r in enumerate(rows_data):
        rwhere = f"{where}: rows[{i}]"
        _check_keys(r, ROW_KEYS, rwhere, required=("id", "name", "paper"))
        if not isinstance(r["id"], str) or not _ID.match(r["id"]) or r["id"] in seen:
            _fail(rwhere, f"id must be a unique lower-case identifier, got {r['id']!r}")
        seen.add(r["id"])
        paper = _check_keys(r["paper"], PAPER_KEYS, f"{rwhere}: paper", required=PAPER_KEYS)
        for key, value in paper.items():
            if value is not None and (not isinstance(value, (int, float)) or isinstance(value, bool)):
                _fail(f"{rwhere}: paper", f"{key} must be a number or null, got {value!r}")
        overrides = _parse_overrides(r.get("overrides"), rwhere)
        for key in overrides:
            if key not in LABEL_KEYS:
                _fail(rwhere, f"override {key!r}: a row may only change the action labels ({', '.join(LABEL_KEYS)}); "
                              f"put everything else in base/profiles so all models differ in labels alone")
        rows.append(RowSpec(id=r["id"], name=str(r["name"]), overrides=overrides, paper=dict(paper),
                            note=str(r.get("note") or "")))

    panels, panel_ids = [], set()
    for i, p in enumerate(data["panels"] or []):
        pwhere = f"{where}: panels[{i}]"
        _check_keys(p, PANEL_KEYS, pwhere, required=PANEL_KEYS)
        if not isinstance(p["id"], str) or not _ID.match(p["id"]) or p["id"] in panel_ids:
            _fail(pwhere, f"id must be a unique lower-case identifier, got {p['id']!r}")
        panel_ids.add(p["id"])
        doms = p["eval_domains"]
        if not isinstance(doms, list) or not doms or any(d not in DOMAINS for d in doms) or len(set(doms)) != len(doms):
            _fail(pwhere, f"eval_domains must be a non-empty list of distinct domains from {DOMAINS}, got {doms!r}")
        for key in ("zero", "full"):
            if p[key] not in seen:
                _fail(pwhere, f"{key}: unknown row {p[key]!r}; {_closest(str(p[key]), seen)}")
        if not isinstance(p["rows"], list) or not p["rows"]:
            _fail(pwhere, "rows must be a non-empty list of row ids")
        for rid in p["rows"]:
            if rid not in seen:
                _fail(pwhere, f"unknown row {rid!r}; {_closest(str(rid), seen)}")
        panels.append(Panel(id=p["id"], name=str(p["name"]), figure=str(p["figure"]), eval_domains=tuple(doms),
                            zero=p["zero"], full=p["full"], rows=tuple(p["rows"])))
    if not panels:
        _fail(where, "panels must be a non-empty list")

    spec = Spec(path=path, version=version, experiment=data["experiment"],
                description=str(data.get("description") or ""), metrics=METRICS, base=base, profiles=profiles,
                rows=tuple(rows), sweep=None, claims=())
    return ActgenSpec(spec=spec, tokenizer=tokenizer, protocol=protocol, protocol_profiles=protocol_profiles,
                      panels=tuple(panels))


def resolve_actgen(spec: ActgenSpec, profile: str, overrides: Iterable[str] = (), check: bool = True) -> list[ResolvedRow]:
    """Every row at `profile` (generic resolution), plus this experiment's checks: rows differ from
    the first row in action labels only, and every panel's zero / full rows are 0% / 100% labelled."""
    rows = resolve(spec.spec, profile, overrides, check=check)
    from dreamer4.experiments.spec import config_diff

    where = f"{spec.spec.path} at profile {profile!r}"
    for row in rows[1:]:
        extra = [k for k in config_diff(rows[0].config, row.config) if k not in LABEL_KEYS]
        if extra:  # unreachable through load_actgen_spec; guards hand-built specs
            _fail(f"{where}: row {row.id!r}", f"differs from {rows[0].id!r} in {extra}, not only in action labels")
    by_id = {r.id: r for r in rows}
    for panel in spec.panels:
        zero, full = by_id[panel.zero].config.loader, by_id[panel.full].config.loader
        if zero.action_label_frac != 0.0:
            _fail(f"{where}: panel {panel.id!r}", f"zero row {panel.zero!r} must have no labels "
                                                  f"(loader.action_label_frac = 0), has {zero.action_label_frac}")
        if full.action_label_frac != 1.0 or full.action_label_domains is not None:
            _fail(f"{where}: panel {panel.id!r}", f"full row {panel.full!r} must label every episode of every domain "
                                                  f"(action_label_frac = 1, action_label_domains = null)")
    return rows


def tokenizer_config(spec: ActgenSpec, rows: list[ResolvedRow], profile: str) -> Config:
    """The shared tokenizer's training config: the spec's first row (every row agrees on the data
    and the tokenizer) with `tokenizer.profiles.<profile>` on top."""
    from dreamer4.experiments.spec import apply_overrides

    first = rows[0].config
    return apply_overrides(first, first, spec.tokenizer.get(profile, {}), f"{spec.spec.path}: tokenizer")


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


def prepare_shared(tok_cfg: Config, protocol: dict, eval_domains: Iterable[str], data_dir: Path, work_dir: Path,
                   progress: Callable) -> dict:
    """Dataset (both domains), tokenizer, latent cache, evaluation windows and their ceiling."""
    from dreamer4.data.collect import collect
    from dreamer4.train.encode import encode_dataset, load_tokenizer
    from dreamer4.train.loop import resolve_device
    from dreamer4.train.tokenizer import train_tokenizer

    for domain in DOMAINS:
        progress(f"stage dataset ({domain})")
        ds = collect(tok_cfg, out=data_dir, domain=domain)  # resumable: skips recorded episodes
    tok_hash = config_hash(tok_cfg)
    tok_dir = work_dir / "shared" / f"tokenizer-{tok_hash}"
    done = tok_dir / "results.json"
    if not (done.is_file() and json.loads(done.read_text()).get("config_hash") == tok_hash):
        progress("stage tokenizer (train)")
        train_tokenizer(tok_cfg, run_dir=tok_dir, data_dir=data_dir)
    progress("stage latents (encode)")
    lat_dir = encode_dataset(tok_cfg, run_dir=tok_dir, data_dir=data_dir, out=work_dir / "shared" / f"latents-{tok_hash}")
    device = resolve_device(tok_cfg.train.device)
    tok, tok_info = load_tokenizer(tok_dir, tok_cfg, device)
    C = measured_protocol(protocol, tok_cfg)["context"]
    progress("stage evaluation windows")
    windows = holdout_windows(ds, lat_dir, eval_domains, protocol["windows"], C, protocol["horizon"])
    ceiling = {d: {k: v[k] for k in ("psnr", "ssim", "windows")}
               for d, v in tokenizer_ceiling(tok, windows, protocol["batch"]).items()}
    return {"dataset": ds, "data_dir": data_dir, "tokenizer": tok, "tokenizer_info": tok_info,
            "tokenizer_results": json.loads(done.read_text()), "latents_dir": lat_dir, "windows": windows,
            "ceiling": ceiling, "device": device}


def measure(row: ResolvedRow, shared: dict, out_dir: Path, protocol: dict, progress: Callable,
            frames: Path | None = None) -> dict:
    """Train the row's dynamics model (resumable) and evaluate it on every evaluation domain;
    `frames`: where to keep the rollout strip's frames (`write_frames`)."""
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.train.checkpoint import load_model_weights
    from dreamer4.train.dynamics import train_dynamics

    cfg = row.config
    labels = label_stats(shared["dataset"], cfg.loader)
    run_dir = out_dir / "dynamics"
    done = run_dir / "results.json"
    if done.is_file() and json.loads(done.read_text()).get("config_hash") == row.config_hash:
        record = json.loads(done.read_text())
    else:
        progress(f"train dynamics ({labels['episodes']}/{labels['train_episodes']} train episodes labelled)")
        record = train_dynamics(cfg, run_dir=run_dir, latents_dir=shared["latents_dir"], data_dir=shared["data_dir"])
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
        | {"holdout_loss": final.get("holdout_loss"), "rollout_mse": final.get("rollout_mse")},
        "tokenizer": shared["tokenizer_info"]
        | {"psnr": shared["tokenizer_results"].get("final", {}).get("psnr"),
           "lpips_backbone": shared["tokenizer_results"].get("provenance", {}).get("lpips_backbone")},
        "device": str(device),
    }


def measured_protocol(protocol: dict, cfg: Config) -> dict:
    """The protocol values that define a measurement, with the context resolved to frames."""
    out = {k: protocol[k] for k in MEASURE_KEYS}
    if out["context"] is None:
        out["context"] = cfg.dynamics.transformer.context - 1
    return out


def current(record: dict | None, row: ResolvedRow, spec: ActgenSpec, protocol: dict) -> str | None:
    """None if `record` is a current result of `row` under `protocol`; else why not."""
    why = staleness(record, row, spec.spec)
    if why is None:
        measured = measured_protocol(protocol, row.config)
        if record.get("protocol") != measured:
            why = f"protocol changed ({record.get('protocol')} → {measured})"
    return why


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_actgen(profile: str, spec_path: str | Path = SPEC_PATH, rows: Iterable[str] | None = None, *,
               overrides: Iterable[str] = (), results_root: str | Path = "results", data_dir: str | Path | None = None,
               work_dir: str | Path | None = None, log: Callable[[str], None] = _stderr) -> list[dict]:
    """Measure every (selected) row without a current result; return the selected rows' records.
    `data_dir` / `work_dir`: the dataset folder (default: the spec's `data_dir`) and the folder of
    the shared stages and row runs (default `runs/<profile>/actgen`); where, not what, so they are
    not part of any config."""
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
    shared = prepare_shared(tok_cfg, protocol, eval_domains, data_dir, root, progress)
    for k, row in enumerate(todo):
        progress.start_row(row, f"{k + 1}/{len(todo)}")
        t0 = time.perf_counter()
        metrics = measure(row, shared, root / f"{row.id}-{row.config_hash}", protocol, progress,
                          frames=frames_path(results_root, spec.spec, profile, row.id))
        record = make_record(spec.spec, profile, row, metrics, time.perf_counter() - t0)
        record["protocol"] = measured_protocol(protocol, row.config)
        atomic_write_json(result_path(results_root, spec.spec, profile, row.id), record)
        records[row.id] = record
        progress.end_row()
    return [records[r.id] for r in chosen]


# --------------------------------------------------------------------------- command line


def _cmd_run(args) -> None:
    rows = [r for item in args.rows for r in item.split(",") if r] if args.rows else None
    run_actgen(args.profile, args.spec, rows, overrides=args.overrides, results_root=args.results,
               data_dir=args.data, work_dir=args.work_dir)


def _cmd_table(args) -> None:
    from dreamer4.experiments.actgen_report import write_tables

    paths = write_tables(args.profile, args.spec, args.results, args.overrides)
    print(paths["md"].read_text(), end="")
    print("wrote " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)


def _cmd_show(args) -> None:
    from dreamer4.experiments.spec import format_rows

    spec = load_actgen_spec(args.spec)
    print(format_rows(spec.spec, resolve_actgen(spec, args.profile, args.overrides), args.profile), end="")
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
        p.set_defaults(func=func)


def main(argv: list[str] | None = None) -> int:
    """`python -m dreamer4.experiments.actgen run|table|show ...` = `dreamer4 actgen ...`."""
    from dreamer4.cli import main as cli_main

    return cli_main(["actgen", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
