"""The offline diamond challenge (paper §4.1; `tab:rl_success`, `tab:rl_timing`): `dreamer4 diamond eval`.

`run(profile, spec)` reads `ablations/diamond.yaml` (format and row configs:
`dreamer4.experiments.diamond_spec`), makes sure every row's agent exists (training what is missing:
dataset, tokenizer, world model, Phase 2 / Phase 3 runs, each skipped when its results are current),
plays every row on the same evaluation worlds and writes

    results/diamond/<profile>/<row>.json     per-milestone success and steps, per-episode records,
                                             run_record provenance (resolved config, git, machine)
    results/diamond/<profile>/success.{md,csv,tex}   the layout of tab:rl_success (items × agents)
    results/diamond/<profile>/timing.{md,csv,tex}    the layout of tab:rl_timing
    results/diamond/<profile>/claims.json, diamond.md  the paper's claims checked on our numbers
                                             (tables and claims: `dreamer4.experiments.diamond_report`)

Protocol (as the paper's, scaled):
- Worlds: `diamond.episodes` episodes on world seeds `diamond.seed + i` of the deterministic
  `CrafterEnv` (the dataset's domain), starting from an empty inventory. The dataset's episodes play
  seeds `collect.seed + i` (a few thousand at most); evaluation seeds start at 10^6 and the overlap
  with the manifest's seeds is checked, so every evaluation world is unseen. Each world is generated
  once and deep-copied for every row (identical starts for all agents).
- Episodes last `diamond.steps` env steps or until death (the paper: 60 minutes).
- Learned agents see pixels only (`dreamer4.agent.policy.PixelPolicy`) and the task id of the prompt
  ladder (`envs.tasks.PromptLadder`, updated from the inventory counts before every action, the
  paper's rule); they never see the inventory or world state. No-task agents get the same ids and
  ignore them. `diamond.envs` episodes play in lockstep with one batched policy call per step.
- Success of a milestone = reached at least once in the episode; steps-to-milestone = env steps
  until it was first reached, averaged over the successful episodes; timings are omitted below
  `diamond.min_success` (0.5%, as the paper). Our time unit is env steps (the paper's: minutes).
- Reference rows: uniform random actions, and the scripted contractor that recorded the dataset
  (it plans over the world state: an upper reference, not an offline agent). The paper's columns
  (VPT, VLA, and its own agents, in Minecraft) are printed beside ours, labelled `paper:`.
- Determinism: world seeds, the random agent's per-episode generator, the contractor's seed and the
  policies' seeded generators (one per lockstep chunk) make results a function of
  (config, checkpoints, diamond.envs) — tested with the random agent.

Claims (spec `claims`): `success` compares the mean per-episode fraction of the listed milestones
reached; `speed` the mean steps on milestones both rows reach at least `min_success` of the time
(summed differences over their pooled standard error). z = difference / standard error:
> 2 reproduced, < −2 contradicted, otherwise inconclusive (DESIGN §9; small N is honest this way).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from dreamer4.config import Config, ConfigError, canonical, to_dict
from dreamer4.records import run_record
from dreamer4.envs.crafter import ACTION_NAMES, CrafterEnv
from dreamer4.envs.tasks import MILESTONES, PROMPT_LADDER, PromptLadder, Rung, task_id
from dreamer4.io import atomic_write_json
from dreamer4.experiments.diamond_report import write_tables
from dreamer4.experiments.diamond_spec import SPEC, Row, Spec, load_spec, row_config


# --------------------------------------------------------------------------- actors


class Actor(Protocol):
    def reset(self, envs: list[CrafterEnv], seeds: list[int], chunk: int) -> None: ...
    def act(self, envs: list[CrafterEnv], frames: np.ndarray, tasks: np.ndarray, alive: np.ndarray) -> np.ndarray: ...


class RandomActor:
    """Uniform random actions from a per-episode generator seeded by the world seed."""

    def reset(self, envs, seeds, chunk) -> None:
        self.rngs = [np.random.default_rng([7, s]) for s in seeds]

    def act(self, envs, frames, tasks, alive) -> np.ndarray:
        return np.array([rng.integers(len(ACTION_NAMES)) for rng in self.rngs])


class ContractorActor:
    """The scripted demonstrator (plans over the world state; a reference row only)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg.contractor

    def reset(self, envs, seeds, chunk) -> None:
        from dreamer4.data.contractor import Contractor

        self.agents = [Contractor(self.cfg, s) for s in seeds]

    def act(self, envs, frames, tasks, alive) -> np.ndarray:
        return np.array([a.act(e) if ok else 0 for a, e, ok in zip(self.agents, envs, alive)])


class PolicyActor:
    """A learned agent acting from pixels (`PixelPolicy`), one batched call per step."""

    def __init__(self, policy, seed: int):
        self.policy, self.seed = policy, seed

    def reset(self, envs, seeds, chunk) -> None:
        self.policy.reset(len(envs), seed=int(np.random.SeedSequence([self.seed, chunk]).generate_state(1)[0]))

    def act(self, envs, frames, tasks, alive) -> np.ndarray:
        return self.policy.act(frames, tasks)


# --------------------------------------------------------------------------- episodes


def fresh_worlds(cfg: Config, seeds: Sequence[int]) -> list[CrafterEnv]:
    """Reset envs of the given world seeds (world generation is the slow part: ~1 s each)."""
    envs = []
    for s in seeds:
        env = CrafterEnv.from_config(cfg.env, int(s))
        env.reset()
        envs.append(env)
    return envs


def play_chunk(actor: Actor, worlds: list[CrafterEnv], seeds: Sequence[int], steps: int, chunk: int = 0,
               ladder: Sequence[Rung] = PROMPT_LADDER) -> list[dict]:
    """Play one lockstep chunk of episodes on deep copies of `worlds`; per-episode records."""
    envs = [copy.deepcopy(w) for w in worlds]
    n = len(envs)
    ladders = [PromptLadder(ladder) for _ in range(n)]
    frames = np.stack([e.render() for e in envs])
    alive = np.ones(n, bool)
    first: list[dict[str, int]] = [{} for _ in range(n)]
    prompts: list[list] = [[] for _ in range(n)]
    length, died = np.zeros(n, int), np.zeros(n, bool)
    actor.reset(envs, list(seeds), chunk)
    for t in range(1, steps + 1):
        tasks = np.zeros(n, np.int64)
        for i, (env, lad) in enumerate(zip(envs, ladders)):
            if alive[i]:
                task = lad.update(env.player.inventory, env.player.achievements)
                if not prompts[i] or prompts[i][-1][1] != task:
                    prompts[i].append((t - 1, task))  # prompted from this many steps on
            tasks[i] = task_id(lad.task)
        actions = actor.act(envs, frames, tasks, alive.copy())
        for i in np.flatnonzero(alive):
            obs, _, done, info = envs[i].step(int(actions[i]))
            frames[i] = obs
            length[i] = t
            for event in info["events"]:
                first[i].setdefault(event, t)
            if done:
                alive[i] = False
                died[i] = info["discount"] == 0
        if not alive.any():
            break
    return [{"seed": int(s), "length": int(length[i]), "died": bool(died[i]),
             "milestones": {m.name: (first[i].get(m.achievement) if m.mapped else None) for m in MILESTONES},
             "achievements": dict(sorted(first[i].items())), "prompts": prompts[i],
             "rung": ladders[i].index, "ladder_finished": ladders[i].finished} for i, s in enumerate(seeds)]


def play(actors: dict[str, Actor], cfg: Config, seeds: Sequence[int], progress: bool = True) -> dict[str, dict]:
    """Every actor on every seed, chunk by chunk (`diamond.envs` in lockstep); worlds made once."""
    out = {name: {"episodes": [], "wall_s": 0.0} for name in actors}
    chunks = [list(seeds[i:i + cfg.diamond.envs]) for i in range(0, len(seeds), cfg.diamond.envs)]
    for c, chunk in enumerate(chunks):
        worlds = fresh_worlds(cfg, chunk)
        for name, actor in actors.items():
            t0 = time.perf_counter()
            out[name]["episodes"] += play_chunk(actor, worlds, chunk, cfg.diamond.steps, chunk=c)
            out[name]["wall_s"] += time.perf_counter() - t0
            if progress:
                print(f"diamond: chunk {c + 1}/{len(chunks)} {name}: {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    return out


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def summarize(episodes: list[dict], min_success: float) -> dict:
    """Per-milestone success rate (with a 95% Wilson interval) and steps-to-milestone."""
    n = len(episodes)
    table = {}
    for m in MILESTONES:
        if not m.mapped:
            table[m.name] = {"mapped": False, "note": m.note}
            continue
        hit = [e["milestones"][m.name] for e in episodes if e["milestones"][m.name] is not None]
        rate = len(hit) / n if n else 0.0
        timed = bool(hit) and rate >= min_success
        table[m.name] = {"mapped": True, "achievement": m.achievement, "success": rate, "episodes": len(hit),
                         "ci95": wilson(len(hit), n),
                         "mean_steps": statistics.fmean(hit) if timed else None,
                         "median_steps": statistics.median(hit) if timed else None,
                         "std_steps": statistics.pstdev(hit) if timed else None,
                         "timing_omitted": bool(hit) and not timed}
    lengths = [e["length"] for e in episodes]
    return {"episodes": n, "milestones": table,
            "episode_length": {"mean": statistics.fmean(lengths), "min": min(lengths), "max": max(lengths)} if n else {},
            "death_rate": sum(e["died"] for e in episodes) / n if n else None,
            "final_rung": {"mean": statistics.fmean(e["rung"] for e in episodes) if n else None}}


# --------------------------------------------------------------------------- stages (train what is missing)


STAGE_SECTIONS = {
    "tokenizer": ("tokenizer",),
    "dynamics": ("tokenizer", "dynamics", "objective"),
    "agent": ("seed", "tokenizer", "dynamics", "objective", "sampling", "loader", "optim", "train", "agent"),
    "imagine": ("seed", "tokenizer", "dynamics", "objective", "sampling", "loader", "optim", "train", "agent",
                "imagine"),
}
EVAL_SECTIONS = ("env", "contractor", "diamond")


def _sections(cfg: Config | dict, names: Sequence[str]) -> dict:
    """The named sections of a config (or of a stored result's config dict), as compared: JSON
    types, fields added since with their default value dropped (`config.canonical`)."""
    d = json.loads(json.dumps(cfg if isinstance(cfg, dict) else to_dict(cfg), default=list))
    d = canonical(d)
    return {k: d.get(k) for k in names}


def _check_current(results: Path, cfg: Config, sections: Sequence[str], what: str) -> bool:
    """True when `results` exists and was made with the same config sections; an existing result
    of another config is an error (never mix two configurations silently)."""
    if not results.is_file():
        return False
    old = _sections(json.loads(results.read_text()).get("config", {}), sections)
    ours = _sections(cfg, sections)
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


def check_unseen(cfg: Config, data_dir: Path, seeds: Sequence[int]) -> None:
    """Evaluation worlds must not be dataset worlds (by world seed, from the manifest)."""
    from dreamer4.data.episodes import Dataset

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


def ensure_latents(cfg: Config, data_dir: Path, tok_dir: Path) -> Path:
    """The dataset's latent cache (`dreamer4 encode`; it skips episodes already encoded by this tokenizer)."""
    from dreamer4.train.encode import encode_dataset

    return encode_dataset(cfg, run_dir=tok_dir, data_dir=data_dir, out=cfg.path(cfg.runs_dir) / "latents")


def ensure_dynamics(cfg: Config, data_dir: Path, latents: Path) -> Path:
    """The pretrained world model (`runs/<profile>/dynamics`, as `dreamer4 train dynamics` makes it)."""
    from dreamer4.train.dynamics import train_dynamics

    run = cfg.path(cfg.runs_dir) / "dynamics"
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["dynamics"], "dynamics"):
        train_dynamics(cfg, run_dir=run, latents_dir=latents, data_dir=data_dir)
    return run / "checkpoints" / "last.pt"


def stage_dir(cfg: Config, row: Row, phase: str) -> Path:
    return cfg.path(cfg.runs_dir) / "diamond" / row.id / phase


def checkpoint_path(cfg: Config, row: Row) -> Path | None:
    """Where a learned row's agent checkpoint lives (None for reference rows)."""
    if row.kind in ("random", "contractor"):
        return None
    return stage_dir(cfg, row, "agent" if row.kind == "agent" else "imagine") / "checkpoints" / "last.pt"


def ensure_agent(cfg: Config, row: Row, data_dir: Path, latents: Path, dyn_ckpt: Path | None) -> Path:
    from dreamer4.train.agent import train_agent

    run = stage_dir(cfg, row, "agent")
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["agent"], f"{row.name} Phase 2"):
        train_agent(cfg, run_dir=run, data_dir=data_dir, dynamics_ckpt=dyn_ckpt, latents_dir=latents)
    return run / "checkpoints" / "last.pt"


def ensure_imagine(cfg: Config, row: Row, data_dir: Path, latents: Path, agent_ckpt: Path) -> Path:
    from dreamer4.train.agent import train_imagine

    run = stage_dir(cfg, row, "imagine")
    if not _check_current(run / "results.json", cfg, STAGE_SECTIONS["imagine"], f"{row.name} Phase 3"):
        train_imagine(cfg, run_dir=run, agent_ckpt=agent_ckpt, data_dir=data_dir, latents_dir=latents)
    return run / "checkpoints" / "last.pt"


# --------------------------------------------------------------------------- the experiment


def _actor(cfg: Config, row: Row, ckpts: dict, device):
    if row.kind == "random":
        return RandomActor()
    if row.kind == "contractor":
        return ContractorActor(cfg)
    from dreamer4.agent.heads import load_agent
    from dreamer4.agent.policy import PixelPolicy
    from dreamer4.train.agent import load_tokenizer

    policy = PixelPolicy.from_config(cfg, load_tokenizer(cfg, cfg.path(cfg.runs_dir) / "tokenizer", device),
                                     load_agent(cfg, ckpts[row.id], device), seed=cfg.diamond.seed, device=device)
    return PolicyActor(policy, cfg.diamond.seed)


def _eval_sections(row: Row) -> tuple[str, ...]:
    return EVAL_SECTIONS if row.kind in ("random", "contractor") else STAGE_SECTIONS[row.kind] + EVAL_SECTIONS


def _checkpoint_sha(cfg: Config, row: Row) -> str | None:
    path = checkpoint_path(cfg, row)
    return sha256_file(path) if path is not None and path.is_file() else None


def _is_current(path: Path, spec: Spec, row: Row, cfg: Config, sha: str | None) -> bool:
    if not path.is_file() or (row.kind in ("agent", "imagine") and sha is None):
        return False
    old = json.loads(path.read_text())
    secs = _eval_sections(row)
    return (old.get("spec_version") == spec.version and old.get("checkpoint_sha256") == sha
            and _sections(old.get("config", {}), secs) == _sections(cfg, secs))


def run(profile: str = "small", spec_path: str | Path = SPEC, overrides: Sequence[str] = (),
        rows: Sequence[str] | None = None, out: str | Path | None = None, progress: bool = True,
        files: Sequence[str | Path] = ()) -> dict:
    """`dreamer4 diamond eval`: train what is missing, evaluate, write tables (module docstring).
    `rows`: row ids to (re)evaluate (default all); tables show every row with a current result.
    `files` / `overrides`: the command line's --config files and key=value overrides (applied to
    every row, after the spec's)."""
    from dreamer4.train.loop import resolve_device

    t_start = time.perf_counter()
    spec = load_spec(spec_path)
    selected = [spec.row(r) for r in rows] if rows else list(spec.rows)
    cfgs = {r.id: row_config(spec, r, profile, overrides, files) for r in spec.rows}
    base = row_config(spec, None, profile, overrides, files)
    out = Path(out) if out is not None else Path("results") / "diamond" / profile
    d = base.diamond
    seeds = [d.seed + i for i in range(d.episodes)]
    if base.train.threads is not None:  # acting too, not only the training stages
        import torch

        torch.set_num_threads(base.train.threads)
    for r in spec.rows:
        if cfgs[r.id].diamond != d or cfgs[r.id].env != base.env:
            raise ConfigError(f"row {r.id!r} overrides diamond.* or env.*: every row must play the same episodes")

    # ---- train what is missing (each stage skipped when its results are current)
    learned = [r for r in selected if r.kind in ("agent", "imagine")]
    ckpts: dict[str, Path] = {}
    data_dir = ensure_data(base)
    check_unseen(base, data_dir, seeds)
    if learned:
        ckpts["tokenizer"] = ensure_tokenizer(base, data_dir)
        latents = ensure_latents(base, data_dir, ckpts["tokenizer"])
        if any(cfgs[r.id].agent.world_model for r in learned):
            ckpts["dynamics"] = ensure_dynamics(base, data_dir, latents)
        for r in learned:
            src = spec.row(r.source) if r.kind == "imagine" else r
            c = cfgs[src.id]
            if src.id not in ckpts:
                ckpts[src.id] = ensure_agent(c, src, data_dir, latents,
                                             ckpts.get("dynamics") if c.agent.world_model else None)
            if r.kind == "imagine":
                ckpts[r.id] = ensure_imagine(cfgs[r.id], r, data_dir, latents, ckpts[src.id])

    # ---- evaluate what is not current
    device = resolve_device(base.train.device)
    todo = {}
    for r in selected:
        sha = _checkpoint_sha(cfgs[r.id], r)
        if not _is_current(out / f"{r.id}.json", spec, r, cfgs[r.id], sha):
            todo[r.id] = (_actor(cfgs[r.id], r, ckpts, device), sha)
    played = play({k: a for k, (a, _) in todo.items()}, base, seeds, progress=progress) if todo else {}
    for rid, res in played.items():
        r = spec.row(rid)
        record = run_record(cfgs[rid], experiment="diamond")
        record.update({
            "row": rid, "name": r.name, "kind": r.kind, "paper_column": r.paper, "spec": str(spec.path),
            "spec_version": spec.version, "checkpoint": str(ckpts[rid]) if rid in ckpts else None,
            "checkpoint_sha256": todo[rid][1],
            "protocol": {"episodes": len(seeds), "steps": d.steps, "seeds": [seeds[0], seeds[-1]], "envs": d.envs,
                         "domain": base.env.domain, "sample": d.sample, "min_success": d.min_success,
                         "time_unit": "env steps", "ladder": "envs.tasks.PROMPT_LADDER"},
            "wall_s": res["wall_s"], **summarize(res["episodes"], d.min_success),
            "episodes_detail": res["episodes"],
        })
        atomic_write_json(out / f"{rid}.json", record)

    # ---- tables from the result files only
    results = {r.id: json.loads((out / f"{r.id}.json").read_text()) for r in spec.rows
               if _is_current(out / f"{r.id}.json", spec, r, cfgs[r.id], _checkpoint_sha(cfgs[r.id], r))}
    report = write_tables(spec, results, base, out)
    report.update(wall_s=time.perf_counter() - t_start, evaluated=sorted(played),
                  reused=sorted(set(results) - set(played)))
    return report


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m dreamer4.experiments.diamond --profile P [--rows ID ...] [key=value ...]`."""
    import argparse

    p = argparse.ArgumentParser(description="offline diamond challenge (train what is missing, evaluate, tables)")
    p.add_argument("--profile", default="small")
    p.add_argument("--spec", default=str(SPEC))
    p.add_argument("--rows", nargs="*", default=None, help="row ids (default: all)")
    p.add_argument("--out", default=None, help="default: results/diamond/<profile>")
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="YAML overlay")
    p.add_argument("overrides", nargs="*", metavar="key=value")
    args = p.parse_args(argv)
    report = run(args.profile, args.spec, args.overrides, args.rows, args.out, files=args.config)
    for c in report["claims"]:
        print(f"{c['verdict']:>14}: {c['name']} ({c['detail']})")
    print(f"→ {report['out']} in {report['wall_s']:.0f}s (evaluated {report['evaluated']}, reused {report['reused']})")


if __name__ == "__main__":
    main()
