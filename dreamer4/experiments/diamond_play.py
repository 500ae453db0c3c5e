"""Playing the diamond challenge's episodes (`dreamer4.experiments.diamond`): the actors (random, the
scripted contractor, a learned agent from pixels) and lockstep episodes on deep copies of evaluation
worlds made once per run, each step prompted by the paper's ladder (`envs.tasks.PromptLadder`).
Per-episode records: length, death and its cause, health lost by source, first step of every milestone
and achievement, the prompts."""

from __future__ import annotations

import copy
import sys
import time
from typing import Protocol, Sequence

import numpy as np

from dreamer4.config import Config
from dreamer4.envs.crafter import ACTION_NAMES, HEALTH_SOURCES, NEEDS, CrafterEnv
from dreamer4.envs.tasks import MILESTONES, PROMPT_LADDER, PromptLadder, Rung, task_id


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
    """A learned agent acting from pixels (`PixelPolicy`), one batched call per step; its generator
    is seeded per lockstep chunk from `seed` (a sequence: the evaluation seed and the training seed)."""

    def __init__(self, policy, seed: int | Sequence[int]):
        self.policy, self.seed = policy, [int(x) for x in np.atleast_1d(seed)]

    def reset(self, envs, seeds, chunk) -> None:
        self.policy.reset(len(envs), seed=int(np.random.SeedSequence([*self.seed, chunk]).generate_state(1)[0]))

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
    lost = [dict.fromkeys(HEALTH_SOURCES, 0) for _ in range(n)]
    cause: list[str | None] = [None] * n
    needs_out: list[list[str]] = [[] for _ in range(n)]
    light: list[float | None] = [None] * n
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
            for source, points in info["health_lost"].items():
                lost[i][source] += points
            if done:
                alive[i] = False
                died[i] = info["discount"] == 0
                if died[i]:  # the final blow's source (ties: the order of HEALTH_SOURCES)
                    cause[i] = max(HEALTH_SOURCES, key=info["health_lost"].get)
                    needs_out[i] = [k for k in NEEDS if info["inventory"][k] == 0]
                    light[i] = float(envs[i].world.daylight)
        if not alive.any():
            break
    return [{"seed": int(s), "length": int(length[i]), "died": bool(died[i]),
             "milestones": {m.name: (first[i].get(m.achievement) if m.mapped else None) for m in MILESTONES},
             "achievements": dict(sorted(first[i].items())), "prompts": prompts[i],
             "rung": ladders[i].index, "ladder_finished": ladders[i].finished,
             "health_lost": lost[i], "death_cause": cause[i], "needs_at_death": needs_out[i],
             "daylight_at_death": light[i]}
            for i, s in enumerate(seeds)]


class Worlds:
    """Evaluation worlds generated once per run and reused (deep-copied) by every row and seed."""

    def __init__(self, cfg: Config):
        self.cfg, self._made = cfg, {}

    def __call__(self, seeds: Sequence[int]) -> list[CrafterEnv]:
        todo = [s for s in seeds if s not in self._made]
        for s, env in zip(todo, fresh_worlds(self.cfg, todo)):
            self._made[s] = env
        return [self._made[s] for s in seeds]


def play(actors: dict[str, Actor], cfg: Config, seeds: Sequence[int], progress: bool = True,
         worlds: Worlds | None = None) -> dict[str, dict]:
    """Every actor on every seed, chunk by chunk (`diamond.envs` in lockstep); worlds made once."""
    out = {name: {"episodes": [], "wall_s": 0.0} for name in actors}
    chunks = [list(seeds[i:i + cfg.diamond.envs]) for i in range(0, len(seeds), cfg.diamond.envs)]
    worlds = worlds or Worlds(cfg)
    for c, chunk in enumerate(chunks):
        worlds_c = worlds(chunk)
        for name, actor in actors.items():
            t0 = time.perf_counter()
            out[name]["episodes"] += play_chunk(actor, worlds_c, chunk, cfg.diamond.steps, chunk=c)
            out[name]["wall_s"] += time.perf_counter() - t0
            if progress:
                print(f"diamond: chunk {c + 1}/{len(chunks)} {name}: {time.perf_counter() - t0:.1f}s", file=sys.stderr)
    return out
