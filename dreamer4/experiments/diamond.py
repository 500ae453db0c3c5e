"""The offline diamond challenge (paper §4.1; `tab:rl_success`, `tab:rl_timing`): `dreamer4 diamond eval`.

`run(profile, spec)` reads `ablations/diamond.yaml` (format and row configs:
`dreamer4.experiments.diamond_spec`), makes sure every row's agent exists at every training seed
(training what is missing: dataset, the labelled extra source, tokenizer, world model, Phase 2 /
Phase 3 runs, each skipped when its results are current), plays every row on the same evaluation
worlds, reads each learned agent's calibration, and writes

    results/diamond/<profile>/<row>/seed<S>.json  one row at one training seed: per-milestone success and
                                             steps, achievements, per-episode records, calibration,
                                             training summary, world model, run_record provenance
    results/diamond/<profile>/<row>.json     the row over its current seeds (means, intervals)
    results/diamond/<profile>/{success,timing}.{md,csv,tex}, crafter.{md,csv}, calibration.md,
                              summary.md, claims.json, diamond.md   (`dreamer4.experiments.diamond_report`)

Order and resumability: seed by seed (every row at the first seed, then the next), each (row, seed)
trained and evaluated before the next, every file written atomically — an interrupted run resumes at
the stage it stopped in, and `seeds=` (`--seeds`) runs a subset in one sitting.

Protocol (as the paper's, scaled; unchanged from spec v1):
- Worlds: `diamond.episodes` episodes on world seeds `diamond.seed + i` of the deterministic
  `CrafterEnv` (the dataset's domain), starting from an empty inventory. The datasets' episodes play
  seeds below 10^6 (`collect.seed + i`; the extra source `collect.seed + 100000 + i`), and the overlap
  with their manifests' seeds is checked, so every evaluation world is unseen. Each world is generated
  once and deep-copied for every row and seed (identical starts for all agents).
- Episodes last `diamond.steps` env steps or until death (the paper: 60 minutes).
- Learned agents see pixels only (`dreamer4.agent.policy.PixelPolicy`) and the task id of the prompt
  ladder (`envs.tasks.PromptLadder`, updated from the inventory counts before every action, the
  paper's rule); they never see the inventory or world state. No-task agents get the same ids and
  ignore them. `diamond.envs` episodes play in lockstep with one batched policy call per step.
- Success of a milestone = reached at least once in the episode; steps-to-milestone = env steps
  until it was first reached, averaged over the successful episodes; timings are omitted below
  `diamond.min_success` (0.5%, as the paper). Our time unit is env steps (the paper's: minutes).
  Beside them Crafter's conventions: each achievement's success rate and the Crafter score.
- Reference rows (untrained, played once): uniform random actions, and the scripted contractor that
  recorded the dataset (it plans over the world state: an upper reference, not an offline agent).
- Training seeds: a learned row at seed S trains with `seed = loader.seed = S` and acts with a
  generator seeded by (diamond.seed, S, chunk); results are a function of (config, checkpoints,
  diamond.envs) — tested with the random agent.
- World model (`diamond.world_model`): "runs" trains / reuses `<runs_dir>/dynamics`; "golden" or a
  bundle folder uses a shipped world model (`dreamer4.world_model`), unpacked once into
  `<runs_dir>/world_models/<sha256[:12]>/` (tokenizer and dynamics run layout, its latents, its agent
  runs), and the rows take its tokenizer / dynamics / objective config. Every row records which world
  model it used (source, dynamics config hash, sha256); an agent made on another one is an error.

Claims (spec `claims`): per-seed values of each claim's kind, decided by `dreamer4.report.claims`
(ratio better / worse with its interval over seeds; `diamond_report.check_claim`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Sequence

from dreamer4.config import Config
from dreamer4.errors import ConfigError
from dreamer4.records import run_record
from dreamer4.io import atomic_write_json
from dreamer4.experiments.diamond_play import (  # noqa: F401 (re-exported)
    Actor,
    ContractorActor,
    PolicyActor,
    RandomActor,
    Worlds,
    fresh_worlds,
    play,
    play_chunk,
)
from dreamer4.experiments.diamond_report import aggregate, summarize, wilson, write_tables  # noqa: F401 (re-exported)
from dreamer4.experiments.diamond_spec import (
    LEARNED,
    SPEC,
    STAGE_SECTIONS,
    Row,
    Spec,
    config_sections,
    load_spec,
    result_sections,
    row_configs,
    seeded,
)


# --------------------------------------------------------------------------- stages (train what is missing)


def _check_current(results: Path, cfg: Config, sections: Sequence[str], what: str) -> bool:
    """True when `results` exists and was made with the same config sections; an existing result
    of another config is an error (never mix two configurations silently)."""
    if not results.is_file():
        return False
    old = config_sections(json.loads(results.read_text()).get("config", {}), sections)
    ours = config_sections(cfg, sections)
    diff = [k for k in sections if old[k] != ours[k]]
    if diff:
        raise ConfigError(f"{results} ({what}) was made with another config (sections {diff} differ); "
                          f"remove {results.parent} to retrain it, or point runs_dir elsewhere")
    return True


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def ensure_data(cfg: Config) -> Path:
    from dreamer4.data.collect import collect
    from dreamer4.data.episodes import Dataset, DatasetError

    root = cfg.path(cfg.data_dir)
    try:
        ds = Dataset.open(root)
        have = sum(1 for e in ds.episodes if e.domain == cfg.env.domain)
    except DatasetError:
        have = -1
    if have < cfg.collect.episodes:
        collect(cfg, out=root, domain=cfg.env.domain)
    return root


def ensure_extra_data(cfg: Config) -> Path:
    """The labelled extra source (`agent.extra_source`: a weaker player's episodes, for their deaths),
    recorded by `collect` into `<data_dir>-extra-<source>` when missing or short."""
    from dreamer4.data.collect import collect
    from dreamer4.data.episodes import Dataset, DatasetError
    from dreamer4.data.terminations import extra_collect_config, extra_data_dir

    root, ecfg = extra_data_dir(cfg), extra_collect_config(cfg)
    try:
        have = sum(1 for e in Dataset.open(root).episodes if e.domain == cfg.env.domain)
    except DatasetError:
        have = -1
    if have < ecfg.collect.episodes:
        collect(ecfg, out=root, domain=cfg.env.domain)
    return root


def check_unseen(cfg: Config, data_dirs: Path | Sequence[Path], seeds: Sequence[int]) -> None:
    """Evaluation worlds must not be dataset worlds (by world seed, from the manifests)."""
    from dreamer4.data.episodes import Dataset

    dirs = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    for data_dir in dirs:
        ds = Dataset.open(data_dir)
        seen = {int(e.seed) for e in ds.episodes if e.domain == cfg.env.domain}
        clash = sorted(seen & set(int(s) for s in seeds))
        if clash:
            raise ConfigError(f"diamond.seed={cfg.diamond.seed}: evaluation seeds {clash[:5]} are dataset worlds "
                              f"({data_dir}); choose diamond.seed ≥ {max(seen) + 1}")


def ensure_tokenizer(cfg: Config, data_dir: Path) -> Path:
    """The trained tokenizer (`runs/<profile>/tokenizer`, as `dreamer4 train tokenizer` makes it)."""
    from dreamer4.train.tokenizer import train_tokenizer

    run = cfg.path(cfg.runs_dir) / "tokenizer"
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["tokenizer"], "tokenizer"):
        train_tokenizer(cfg, run_dir=run, data_dir=data_dir)
    return run


def ensure_latents(cfg: Config, data_dir: Path, tok_dir: Path, out: Path) -> Path:
    """A dataset's latent cache (`dreamer4 encode`; it skips episodes already encoded by this tokenizer)."""
    from dreamer4.train.encode import encode_dataset

    return encode_dataset(cfg, run_dir=tok_dir, data_dir=data_dir, out=out)


def ensure_dynamics(cfg: Config, data_dir: Path, latents: Path) -> Path:
    """The pretrained world model (`runs/<profile>/dynamics`, as `dreamer4 train dynamics` makes it)."""
    from dreamer4.train.dynamics import train_dynamics

    run = cfg.path(cfg.runs_dir) / "dynamics"
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["dynamics"], "dynamics"):
        train_dynamics(cfg, run_dir=run, latents_dir=latents, data_dir=data_dir)
    return run / "checkpoints" / "last.pt"


# --------------------------------------------------------------------------- the world model


@dataclasses.dataclass
class WorldModelChoice:
    """Where the rows' world model comes from (`diamond.world_model`; module docstring)."""

    source: str  # "runs", "golden" or a bundle folder
    root: Path  # where its tokenizer / dynamics run folders, latents and agent runs live
    card_config: Config | None = None  # a bundle's config (None: the profile's, for "runs")
    identity: dict | None = None  # set once the dynamics checkpoint exists

    @property
    def bundled(self) -> bool:
        return self.card_config is not None


def choose_world_model(cfg: Config) -> WorldModelChoice:
    """Resolve `diamond.world_model`; a bundle is verified (sha256s, config hashes) and unpacked once
    into the run layout the stages read: `<root>/{tokenizer,dynamics}/` + `world_model.json`."""
    source = cfg.diamond.world_model
    if source == "runs":
        return WorldModelChoice(source, cfg.path(cfg.runs_dir))
    from dreamer4.world_model import load_world_model, unpack_run

    wm = load_world_model(source, profile=cfg.profile)
    card = wm.cards["dynamics"]
    root = cfg.path(cfg.runs_dir) / "world_models" / str(card["sha256"])[:12]
    identity = {"source": wm.source, "dynamics_config_hash": card.get("config_hash"),
                "dynamics_sha256": card.get("sha256"), "tokenizer_sha256": wm.cards["tokenizer"].get("sha256"),
                "steps": card.get("steps")}
    if not (root / "world_model.json").is_file():
        for part, module in (("tokenizer", wm.tokenizer), ("dynamics", wm.dynamics)):
            unpack_run(root / part, wm.cfg, module, wm.cards[part].get("steps") or 0)
        atomic_write_json(root / "dynamics" / "world_model.json", identity)
        atomic_write_json(root / "world_model.json", identity)
    return WorldModelChoice(source, root, card_config=wm.cfg, identity=identity)


# --------------------------------------------------------------------------- agents


def stage_dir(cfg: Config, row: Row, phase: str, root: Path | None = None) -> Path:
    """`<root>/diamond/<row>/seed<S>/<phase>` (root: the runs folder, or a bundle's unpacked folder)."""
    root = root if root is not None else cfg.path(cfg.runs_dir)
    return root / "diamond" / row.id / f"seed{cfg.seed}" / phase


def checkpoint_path(cfg: Config, row: Row, root: Path | None = None) -> Path | None:
    """Where a learned row's agent checkpoint lives at `cfg.seed` (None for reference rows)."""
    if row.kind not in LEARNED:
        return None
    return stage_dir(cfg, row, "agent" if row.kind == "agent" else "imagine", root) / "checkpoints" / "last.pt"


def ensure_agent(cfg: Config, row: Row, data_dir: Path, latents: Path, dyn_ckpt: Path | None,
                 root: Path | None = None) -> Path:
    from dreamer4.train.agent import train_agent

    run = stage_dir(cfg, row, "agent", root)
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["agent"], f"{row.name} Phase 2"):
        train_agent(cfg, run_dir=run, data_dir=data_dir, dynamics_ckpt=dyn_ckpt, latents_dir=latents)
    return run / "checkpoints" / "last.pt"


def ensure_imagine(cfg: Config, row: Row, data_dir: Path, latents: Path, agent_ckpt: Path,
                   world_model: dict | None, root: Path | None = None) -> Path:
    from dreamer4.train.agent import train_imagine

    run = stage_dir(cfg, row, "imagine", root)
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["imagine"], f"{row.name} Phase 3"):
        train_imagine(cfg, run_dir=run, agent_ckpt=agent_ckpt, data_dir=data_dir, latents_dir=latents,
                      world_model=world_model)
    return run / "checkpoints" / "last.pt"


# --------------------------------------------------------------------------- evaluation


def seed_file(out: Path, row: Row, seed: int) -> Path:
    return out / row.id / f"seed{seed}.json"


def _is_current(path: Path, spec: Spec, row: Row, cfg: Config, sha: str | None, wm: dict | None) -> bool:
    """A seed file is current when made by this spec version with the same config sections, from the
    same agent checkpoint (sha256) on the same world model."""
    if not path.is_file() or (row.kind in LEARNED and sha is None):
        return False
    old = json.loads(path.read_text())
    secs = result_sections(row)
    return (old.get("spec_version") == spec.version and old.get("checkpoint_sha256") == sha
            and _wm_key(old.get("world_model")) == _wm_key(wm)
            and config_sections(old.get("config", {}), secs) == config_sections(cfg, secs))


def _wm_key(wm: dict | None) -> tuple | None:
    return None if not wm else (wm.get("dynamics_config_hash"), wm.get("dynamics_sha256"))


def _training_summary(row: Row, ckpt: Path) -> dict:
    """What the seed file keeps of the training runs behind an agent (its Phase 2, and Phase 3)."""
    from dreamer4.train.agent import agent_record

    out = {}
    rec = agent_record(ckpt)
    phases = [("imagine", rec), ("agent", agent_record(Path(rec["init_from"])) if rec.get("init_from") else {})] \
        if row.kind == "imagine" else [("agent", rec)]
    for phase, r in phases:
        if r:
            out[phase] = {"steps": r.get("steps"), "train_time_s": r.get("train_time_s"),
                          "terminations": r.get("terminations"), "extra_source": r.get("extra_source"),
                          **(r.get("final") or {})}
    return out


class Calibrator:
    """Holdout windows for `dreamer4.agent.calibration`, loaded once per run (latent caches)."""

    def __init__(self, base: Config, data_dir: Path, latents: Path, extra: tuple[Path, Path] | None):
        self.base, self.data_dir, self.latents, self.extra = base, data_dir, latents, extra
        self._windows: dict = {}

    def windows(self, cfg: Config, which: str) -> dict | None:
        from dreamer4.agent.calibration import tiled_windows
        from dreamer4.train.agent import make_loader

        T = cfg.imagine.context + cfg.imagine.horizon
        if (which, T) not in self._windows:
            data, lat = (self.data_dir, self.latents) if which == "data" else self.extra
            lc = dataclasses.replace(cfg.loader, seq_len=T, long_every=0, length_schedule="alternating",
                                     relevant_frac=0.0, single_image_frac=0.0)
            try:
                loader = make_loader(cfg, lc, "holdout", data, lat)
                # the same windows and tasks for every row and seed (seeded by the evaluation seed)
                self._windows[(which, T)] = tiled_windows(loader, T, seed=cfg.diamond.seed,
                                                          limit=cfg.diamond.calibration_windows)
            except ValueError as e:  # a tiny holdout without a window of T frames: nothing to read
                print(f"diamond: no calibration windows of {T} frames in {data} ({e})", file=sys.stderr)
                self._windows[(which, T)] = None
        return self._windows[(which, T)]

    def __call__(self, agent, cfg: Config) -> dict | None:
        from dreamer4.agent.calibration import calibrate

        w = self.windows(cfg, "data")
        if w is None:
            return None
        extra = self.windows(cfg, "extra") if (self.extra and agent.heads.continuation is not None) else None
        return calibrate(agent, cfg, w, seed=cfg.diamond.seed, imagine=cfg.agent.world_model, extra=extra)


def learned_actor(cfg: Config, ckpt: Path, tok_dir: Path, device):
    """A learned row's agent acting from pixels (`PolicyActor`) and its `AgentModel`."""
    from dreamer4.agent.heads import load_agent
    from dreamer4.agent.policy import PixelPolicy
    from dreamer4.train.agent import load_tokenizer

    agent = load_agent(cfg, ckpt, device)
    policy = PixelPolicy.from_config(cfg, load_tokenizer(cfg, tok_dir, device), agent, seed=cfg.diamond.seed,
                                     device=device)
    return PolicyActor(policy, (cfg.diamond.seed, cfg.seed)), agent


def run(profile: str = "small", spec_path: str | Path = SPEC, overrides: Sequence[str] = (),
        rows: Sequence[str] | None = None, out: str | Path | None = None, progress: bool = True,
        files: Sequence[str | Path] = (), seeds: Sequence[int] | None = None) -> dict:
    """`dreamer4 diamond eval`: train what is missing, evaluate, write tables (module docstring).
    `rows`: row ids to (re)evaluate (default all); `seeds`: training seeds to run (default the spec's);
    tables show every row with a current result at any of the spec's seeds. `files` / `overrides`: the
    command line's --config files and key=value overrides (applied to every row, after the spec's)."""
    from dreamer4.train.agent import agent_record, check_world_model, world_model_identity
    from dreamer4.train.loop import resolve_device

    t_start = time.perf_counter()
    spec = load_spec(spec_path)
    selected = [spec.row(r) for r in rows] if rows else list(spec.rows)
    run_seeds = list(spec.seeds) if seeds is None else [int(s) for s in seeds]
    unknown = sorted(set(run_seeds) - set(spec.seeds))
    if unknown or not run_seeds:
        raise ConfigError(f"seeds {unknown or run_seeds} are not training seeds of {spec.path} "
                          f"(seeds: {list(spec.seeds)})")
    base, cfgs = row_configs(spec, profile, overrides, files)
    choice = choose_world_model(base)
    out = Path(out) if out is not None else Path("results") / "diamond" / profile
    d = base.diamond
    eval_seeds = [d.seed + i for i in range(d.episodes)]
    if base.train.threads is not None:  # acting too, not only the training stages
        import torch

        torch.set_num_threads(base.train.threads)
    for r in spec.rows:
        if cfgs[r.id].diamond != d or cfgs[r.id].env != base.env:
            raise ConfigError(f"row {r.id!r} overrides diamond.* or env.*: every row must play the same episodes")

    # ---- data (the extra source when a Phase 2 run it needs uses one)
    learned = [r for r in selected if r.kind in LEARNED]
    phase2 = {(spec.row(r.source) if r.kind == "imagine" else r).id for r in learned}
    data_dir = ensure_data(base)
    extra_cfgs = [cfgs[rid] for rid in phase2 if cfgs[rid].agent.extra_source != "none"]
    extra_dir = ensure_extra_data(extra_cfgs[0]) if extra_cfgs else None
    check_unseen(base, [data_dir] + ([extra_dir] if extra_dir else []), eval_seeds)

    # ---- tokenizer, latents, world model (shared by every row and seed)
    tok_dir = latents = extra_latents = dyn_ckpt = None
    if learned:
        if choice.bundled:
            tok_dir = choice.root / "tokenizer"
            latents = ensure_latents(base, data_dir, tok_dir, choice.root / "latents")
        else:
            tok_dir = ensure_tokenizer(base, data_dir)
            latents = ensure_latents(base, data_dir, tok_dir, base.path(base.runs_dir) / "latents")
        if extra_dir is not None:
            from dreamer4.train.agent import extra_latents_dir

            extra_latents = ensure_latents(base, extra_dir, tok_dir, extra_latents_dir(extra_cfgs[0], latents))
        if any(cfgs[rid].agent.world_model for rid in phase2):
            dyn_ckpt = (choice.root / "dynamics" / "checkpoints" / "last.pt" if choice.bundled
                        else ensure_dynamics(base, data_dir, latents))
            choice.identity = world_model_identity(dyn_ckpt)
    root = choice.root if choice.bundled else None
    wm_of = {r.id: (choice.identity if cfgs[r.id].agent.world_model and r.kind in LEARNED else None)
             for r in spec.rows}

    # ---- seed by seed: train what is missing, evaluate what is not current
    device = resolve_device(base.train.device)
    worlds = Worlds(base)
    calibrator = Calibrator(base, data_dir, latents, (extra_dir, extra_latents) if extra_dir else None) \
        if learned else None
    evaluated = []
    for i, seed in enumerate(run_seeds):
        for r in selected:
            if r.kind not in LEARNED and i > 0:
                continue  # reference rows are untrained: played once
            cfg = seeded(cfgs[r.id], seed) if r.kind in LEARNED else cfgs[r.id]
            s = seed if r.kind in LEARNED else 0
            ckpt = sha = None
            if r.kind in LEARNED:
                src = spec.row(r.source) if r.kind == "imagine" else r
                c2 = seeded(cfgs[src.id], seed)
                ckpt = ensure_agent(c2, src, data_dir, latents, dyn_ckpt if c2.agent.world_model else None, root)
                check_world_model(agent_record(ckpt).get("world_model"), wm_of[src.id],
                                  f"{src.name} Phase 2 at seed {seed} ({ckpt})")
                if r.kind == "imagine":
                    ckpt = ensure_imagine(cfg, r, data_dir, latents, ckpt, wm_of[r.id], root)
                sha = sha256_file(ckpt)
            path = seed_file(out, r, s)
            if _is_current(path, spec, r, cfg, sha, wm_of[r.id]):
                continue
            calibration = None
            if r.kind in LEARNED:
                actor, agent = learned_actor(cfg, ckpt, tok_dir, device)
                calibration = calibrator(agent, cfg)
            else:
                actor = RandomActor() if r.kind == "random" else ContractorActor(cfg)
            res = play({r.id: actor}, base, eval_seeds, progress=progress, worlds=worlds)[r.id]
            record = run_record(cfg, agent=True, experiment="diamond")
            record.update({
                "row": r.id, "name": r.name, "kind": r.kind, "paper_column": r.paper, "spec": str(spec.path),
                "spec_version": spec.version, "seed": s, "checkpoint": str(ckpt) if ckpt else None,
                "checkpoint_sha256": sha, "world_model": wm_of[r.id],
                "tokenizer": str(tok_dir) if r.kind in LEARNED else None,
                "protocol": {"episodes": len(eval_seeds), "steps": d.steps, "seeds": [eval_seeds[0], eval_seeds[-1]],
                             "envs": d.envs, "domain": base.env.domain, "sample": d.sample,
                             "min_success": d.min_success, "time_unit": "env steps",
                             "ladder": "envs.tasks.PROMPT_LADDER"},
                "wall_s": res["wall_s"], **summarize(res["episodes"], d.min_success),
                "calibration": calibration, "training": _training_summary(r, ckpt) if ckpt else None,
                "episodes_detail": res["episodes"],
            })
            atomic_write_json(path, record)
            evaluated.append(f"{r.id}@{s}")
            if progress:
                print(f"diamond: {r.id} seed {s} → {path}", file=sys.stderr)

    # ---- the rows over their current seeds, tables: from the result files only
    by_seed: dict[str, dict[int, dict]] = {}
    for r in spec.rows:
        for s in (spec.seeds if r.kind in LEARNED else (0,)):
            path = seed_file(out, r, s)
            cfg = seeded(cfgs[r.id], s) if r.kind in LEARNED else cfgs[r.id]
            ckpt = checkpoint_path(cfg, r, root)
            sha = sha256_file(ckpt) if ckpt is not None and ckpt.is_file() else None
            if _is_current(path, spec, r, cfg, sha, wm_of[r.id]):
                by_seed.setdefault(r.id, {})[s] = json.loads(path.read_text())
    results = {}
    for rid, recs in by_seed.items():
        results[rid] = aggregate(recs, d.min_success)
        atomic_write_json(out / f"{rid}.json", results[rid])
    report = write_tables(spec, results, base, out, seeds=by_seed)
    reused = sorted(f"{rid}@{s}" for rid, recs in by_seed.items() for s in recs if f"{rid}@{s}" not in evaluated)
    report.update(wall_s=time.perf_counter() - t_start, evaluated=sorted(evaluated), reused=reused,
                  world_model=choice.identity or {"source": choice.source})
    return report


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m dreamer4.experiments.diamond --profile P [--rows ID ...] [--seeds S ...] [key=value ...]`."""
    import argparse

    p = argparse.ArgumentParser(description="offline diamond challenge (train what is missing, evaluate, tables)")
    p.add_argument("--profile", default="small")
    p.add_argument("--spec", default=str(SPEC))
    p.add_argument("--rows", nargs="*", default=None, help="row ids (default: all)")
    p.add_argument("--seeds", nargs="*", type=int, default=None, help="training seeds (default: the spec's)")
    p.add_argument("--out", default=None, help="default: results/diamond/<profile>")
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="YAML overlay")
    p.add_argument("overrides", nargs="*", metavar="key=value")
    args = p.parse_args(argv)
    report = run(args.profile, args.spec, args.overrides, args.rows, args.out, files=args.config, seeds=args.seeds)
    for c in report["claims"]:
        print(f"{c['verdict']:>14}: {c['name']} ({c['detail']})")
    print(f"→ {report['out']} in {report['wall_s']:.0f}s (evaluated {report['evaluated']}, reused {report['reused']})")


if __name__ == "__main__":
    main()
