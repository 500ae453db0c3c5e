"""Dataset collection: record a policy playing deterministic Crafter into a dataset folder.

`collect(cfg)` records `cfg.collect.episodes` episodes of up to `cfg.collect.length` steps for
one domain. Episode `i` plays world seed `cfg.collect.seed + i`; the policy is seeded with the
same number. Paper §5 analogue: the VPT contractor dataset (here: `dreamer4.data.contractor`).

Choices (see docs/data.md):
- **One episode per world seed, ending at death.** An episode that dies before `length` steps
  is recorded shorter (its last row has `done=True`, `discount=0`); we do not reset and
  continue, so an episode file is always one world and a seed names it.
- **Holdout split by episode, periodic.** With `holdout_frac = p/q` (exact rational), episode
  `i` is holdout iff `ceil((i+1)·p/q) > ceil(i·p/q)`: for 0.1 that is episodes 0, 10, 20, ….
  The first `n` episodes always hold exactly `ceil(n·p/q)` holdout episodes, membership never
  changes when more episodes are added, and even a 6-episode smoke dataset has a holdout.
- **Resumable, never half-visible.** Episode files and the manifest are written atomically
  (`dreamer4.io`). The manifest (with the dataset's identity) is written before any episode and
  rewritten as episodes finish (at most every few seconds, and always at the end or on error).
  A rerun skips listed episodes and adopts finished-but-unlisted files after validating them.
- **Identity.** What determines the data — `env` (minus `domain`, which is per episode),
  `contractor`, `collect.{length, seed, holdout_frac}`, the policy's name and the episode format
  — is hashed into the manifest. A rerun whose identity differs fails with the differing keys;
  `collect.episodes` and `collect.workers` are not part of it, so a dataset can be grown, and
  both domains may be collected into one folder.
- **Parallel.** `collect.workers > 1` spawns that many processes (`spawn` context, via
  `ProcessPoolExecutor`, so a worker that dies fails the run instead of hanging it); `≤ 1`
  records in the calling process. Workers never import torch.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from fractions import Fraction
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from dreamer4.config import Config
from dreamer4.records import run_record
from dreamer4.envs.crafter import ACHIEVEMENTS, INVENTORY_ITEMS, CrafterEnv
from dreamer4.data.episodes import (
    EPISODE_DIR,
    EPISODE_VERSION,
    DatasetError,
    Dataset,
    Episode,
    EpisodeError,
    EpisodeInfo,
    episode_file,
    identity_hash,
    load_manifest,
    make_manifest,
    read_episode,
    sha256_file,
    write_episode,
    write_manifest,
)

MANIFEST_EVERY_S = 5.0  # rewrite the manifest at most this often while collecting


# --------------------------------------------------------------------------- policies


class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, env: Any) -> int: ...


PolicyFactory = Callable[[Config, int], Policy]  # (cfg, seed) -> policy; must pickle (spawn)


class RandomPolicy:
    """Uniformly random actions (reference row / stand-in demonstrator)."""

    def __init__(self, seed: int, num_actions: int = 17):
        self.seed, self.num_actions = seed, num_actions
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, env: Any) -> int:
        return int(self.rng.integers(self.num_actions))


def random_policy(cfg: Config, seed: int) -> Policy:
    return RandomPolicy(seed)


def contractor_policy(cfg: Config, seed: int) -> Policy:
    from dreamer4.data.contractor import Contractor

    return Contractor(cfg.contractor, seed)


random_policy.name = "random"  # type: ignore[attr-defined]
contractor_policy.name = "contractor"  # type: ignore[attr-defined]
POLICIES: dict[str, PolicyFactory] = {"contractor": contractor_policy, "random": random_policy}


def policy_name(policy: PolicyFactory) -> str:
    """Name recorded in the dataset identity: the factory's `.name`, else its qualified name."""
    qualname = getattr(policy, "__qualname__", type(policy).__qualname__)
    return getattr(policy, "name", None) or f"{policy.__module__}.{qualname}"


# --------------------------------------------------------------------------- env


def make_env(cfg: Config, seed: int) -> CrafterEnv:
    return CrafterEnv.from_config(cfg.env, seed)


# --------------------------------------------------------------------------- one episode


def record_episode(env: CrafterEnv, policy: Policy, length: int) -> Episode:
    """Play up to `length` steps from `env.reset()`; stop at the env's `done` (death)."""
    names, inv_names = ACHIEVEMENTS, INVENTORY_ITEMS
    col = {n: j for j, n in enumerate(names)}
    obs = env.reset()
    policy.reset()
    frames, actions, rewards, dones, discounts = [obs], [0], [0.0], [False], [1.0]
    events = [np.zeros(len(names), bool)]
    achievements = [np.zeros(len(names), np.int32)]
    # Recorder writes zeros in the reset row for keys it first sees in a step's info; we record
    # the true starting inventory there (the frame shows it), and zeros for semantic/player_pos.
    start = env.player.inventory
    inventory = [np.array([start[n] for n in inv_names], np.int32)]
    semantic, player_pos = [], []
    for _ in range(length):
        action = int(policy.act(env))
        obs, reward, done, info = env.step(action)
        frames.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        dones.append(bool(done))
        discounts.append(float(info["discount"]))
        row = np.zeros(len(names), bool)
        for name in info["events"]:
            row[col[name]] = True
        events.append(row)
        achievements.append(np.array([info["achievements"][n] for n in names], np.int32))
        inventory.append(np.array([info["inventory"][n] for n in inv_names], np.int32))
        semantic.append(info["semantic"])
        player_pos.append(info["player_pos"])
        if done:
            break
    extras = {}
    if semantic:
        extras = {"semantic": np.stack([np.zeros_like(semantic[0])] + semantic).astype(np.uint8),
                  "player_pos": np.stack([np.zeros_like(player_pos[0])] + player_pos).astype(np.int64)}
    return Episode(
        image=np.stack(frames).astype(np.uint8, copy=False),
        action=np.array(actions, np.int64),
        reward=np.array(rewards, np.float32),
        done=np.array(dones, bool),
        discount=np.array(discounts, np.float32),
        events=np.stack(events),
        achievements=np.stack(achievements),
        inventory=np.stack(inventory),
        event_names=names,
        inventory_names=inv_names,
        domain=env.domain,
        seed=env.seed,
        extras=extras,
    )


def is_holdout(index: int, frac: float) -> bool:
    """Periodic split: exactly ceil(n·frac) of the first n episodes are holdout, stable in n."""
    f = Fraction(frac).limit_denominator(10**6)  # 0.1 → 1/10 exactly, no float drift
    p, q = f.numerator, f.denominator
    return -((-(index + 1) * p) // q) > -((-index * p) // q)


def _record_to_file(cfg: Config, policy: PolicyFactory, index: int, root: str) -> tuple[dict, float]:
    """Worker: record episode `index` and write it atomically; returns (manifest entry, seconds)."""
    t0 = time.perf_counter()
    seed = cfg.collect.seed + index
    env = make_env(cfg, seed)
    ep = record_episode(env, policy(cfg, seed), cfg.collect.length)
    rel = episode_file(cfg.env.domain, index)
    digest = write_episode(Path(root) / rel, ep)
    info = _entry(cfg, index, rel, ep.length, digest, (Path(root) / rel).stat().st_size)
    return info.to_json(), time.perf_counter() - t0


def _entry(cfg: Config, index: int, rel: str, length: int, digest: str, size: int) -> EpisodeInfo:
    return EpisodeInfo(file=rel, index=index, seed=cfg.collect.seed + index, domain=cfg.env.domain,
                       length=length, split="holdout" if is_holdout(index, cfg.collect.holdout_frac) else "train",
                       sha256=digest, bytes=size)


# --------------------------------------------------------------------------- dataset


def identity(cfg: Config, policy: PolicyFactory) -> dict:
    """Everything that determines the recorded data (not how many episodes, not workers)."""
    env = dataclasses.asdict(cfg.env)
    env.pop("domain")
    return {
        "env": env,
        "contractor": dataclasses.asdict(cfg.contractor),
        "collect": {k: getattr(cfg.collect, k) for k in ("length", "seed", "holdout_frac")},
        "policy": policy_name(policy),
        "episode_version": EPISODE_VERSION,
    }


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if a == b else [f"{prefix}: dataset has {a!r}, this run has {b!r}"]


def _adopt(root: Path, cfg: Config, index: int) -> EpisodeInfo | None:
    """A finished file that the manifest missed (killed between write and listing)."""
    rel = episode_file(cfg.env.domain, index)
    path = root / rel
    if not path.is_file():
        return None
    try:
        ep = read_episode(path, extras=False)
    except EpisodeError:
        return None  # cannot happen with atomic writes unless tampered; re-record it
    if ep.seed != cfg.collect.seed + index or ep.domain != cfg.env.domain or ep.length > cfg.collect.length:
        return None
    return _entry(cfg, index, rel, ep.length, sha256_file(path), path.stat().st_size)


def collect(cfg: Config, out: str | Path | None = None, domain: str | None = None, *,
            policy: PolicyFactory | None = None, progress: bool = True) -> Dataset:
    """Record `cfg.collect.episodes` episodes of `domain` into `out`; resumable. Returns the dataset."""
    from tqdm import tqdm

    if domain is not None:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, domain=domain))
    domain = cfg.env.domain
    root = Path(out) if out is not None else cfg.path(cfg.data_dir)
    policy = policy or POLICIES[cfg.collect.policy]
    ident = identity(cfg, policy)

    entries: dict[str, EpisodeInfo] = {}
    runs: list[dict] = []
    if (root / "manifest.json").exists():
        manifest = load_manifest(root)
        if manifest["identity_hash"] != identity_hash(ident):
            diff = _diff(manifest["identity"], ident)
            raise DatasetError(
                f"dataset {str(root)!r} was collected with a different config; collect into a new "
                f"folder or restore these values: {'; '.join(diff) or 'identity hash differs'}")
        runs = list(manifest.get("runs", []))
        for obj in manifest["episodes"]:
            info = EpisodeInfo.from_json(obj, str(root / "manifest.json"))
            path = root / info.file
            if path.is_file() and path.stat().st_size == info.bytes:
                entries[info.file] = info
            else:
                warnings.warn(f"{str(path)!r} is listed but missing or resized; re-recording it", stacklevel=2)
    elif list((root / EPISODE_DIR).glob("*.npz")):
        raise DatasetError(f"{str(root)!r} holds episode files but no manifest.json; refusing to "
                           f"mix them with a new collection (use an empty folder)")

    def flush():
        write_manifest(root, make_manifest(entries.values(), ident, runs))

    todo = []
    for i in range(cfg.collect.episodes):
        rel = episode_file(domain, i)
        if rel in entries:
            continue
        adopted = _adopt(root, cfg, i)
        if adopted is not None:
            entries[rel] = adopted
        else:
            todo.append(i)
    if todo or not runs:  # provenance of every run that records something
        runs.append(run_record(cfg, command="data collect", domain=domain, episodes=len(todo)))
    flush()  # establishes the identity before anything is recorded

    bar = tqdm(total=len(todo), unit="ep", desc=f"collect {domain}", disable=not progress or not todo, smoothing=0)
    steps, t_start, last_flush = 0, time.perf_counter(), time.perf_counter()

    def done_one(obj: dict):
        nonlocal steps, last_flush
        info = EpisodeInfo(**obj)
        entries[info.file] = info
        steps += info.length
        bar.update(1)
        bar.set_postfix(steps_per_s=f"{steps / (time.perf_counter() - t_start):.0f}")
        if time.perf_counter() - last_flush > MANIFEST_EVERY_S:
            flush()
            last_flush = time.perf_counter()

    try:
        if cfg.collect.workers <= 1 or len(todo) <= 1:
            for i in todo:
                done_one(_run_one(cfg, policy, i, root))
        else:
            _run_pool(cfg, policy, todo, root, done_one)
    finally:
        flush()
        bar.close()
    ds = Dataset.open(root)
    if progress:
        c = ds.manifest["counts"]
        print(f"dataset {str(root)!r}: {c['episodes']} episodes ({c['train']} train, {c['holdout']} "
              f"holdout), {c['steps']} steps; recorded {len(todo)} now")
    return ds


def _run_one(cfg, policy, index, root) -> dict:
    try:
        return _record_to_file(cfg, policy, index, str(root))[0]
    except Exception as e:
        raise RuntimeError(f"collect: episode {cfg.env.domain}-{index} (seed {cfg.collect.seed + index}) "
                           f"failed: {type(e).__name__}: {e}") from e


def _failure(cfg, futures, fut, exc: BaseException) -> RuntimeError:
    if isinstance(exc, BrokenProcessPool):  # every unfinished future fails with this
        lost = sorted(futures[f] for f in futures if not f.done() or f.exception() is not None)
        error = RuntimeError(
            f"collect: a worker process died (killed or crashed) while recording {cfg.env.domain} "
            f"episodes {lost}; finished episodes are kept, rerun to resume")
    else:
        i = futures[fut]
        error = RuntimeError(f"collect: episode {cfg.env.domain}-{i} (seed {cfg.collect.seed + i}) "
                             f"failed: {type(exc).__name__}: {exc}")
    error.__cause__ = exc
    return error


def _run_pool(cfg, policy, todo, root, done_one) -> None:
    """Record `todo` on spawned workers; on the first failure, cancel what has not started,
    keep what finishes, then raise."""
    workers = min(cfg.collect.workers, len(todo))
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    futures = {pool.submit(_record_to_file, cfg, policy, i, str(root)): i for i in todo}
    error: BaseException | None = None
    try:
        pending = set(futures)
        while pending and error is None:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                exc = fut.exception()
                if exc is None:
                    done_one(fut.result()[0])
                elif error is None:
                    error = _failure(cfg, futures, fut, exc)
        if error is not None:
            for fut in pending:
                fut.cancel()
            for fut in pending:  # episodes already running finish and are kept
                if not fut.cancelled() and fut.exception() is None:
                    done_one(fut.result()[0])
            raise error
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
