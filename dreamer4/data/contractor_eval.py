"""Contractor success rates: `dreamer4 data contractor-eval` (DESIGN.md §5, "Contractor data").

`evaluate(cfg, episodes, steps, out)` plays `episodes` episodes of at most `steps` steps with
`Contractor(cfg.contractor, seed)` on `CrafterEnv(seed, **cfg.env)`, seed = cfg.seed + i for
episode i (the same seed drives the world and the contractor), in parallel worker processes
(spawn-safe: workers import this module and rebuild everything from plain arguments). It
writes, atomically:

  <out>/contractor.json  per-milestone success rate and steps-to-milestone (mean/median over the
                         episodes that reached it), episode lengths, deaths and their causes,
                         all health losses by source, how many worlds hold no diamond at all
                         (and the diamond rate in the others), act()/step() timing, per-episode
                         records, and the run record (config, hash, provenance)
  <out>/contractor.md    the same as a Markdown table, the exact command and the time taken

Damage attribution (per step, from the world state after it): a zombie whose attack cooldown
was just reset to 5 while it is next to the player hit it; a 1-point loss with food, drink or
energy at 0 is that need; a move onto lava is lava; any other loss is an arrow (skeletons are
the only other source of damage in Crafter).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shlex
import statistics
import sys
import time
from pathlib import Path

from dreamer4.config import Config
from dreamer4.records import run_record
from dreamer4.data.contractor import ACHIEVEMENT, MILESTONES, Contractor
from dreamer4.envs import tasks
from dreamer4.envs.crafter import CrafterEnv
from dreamer4.io import atomic_write_json, atomic_write_text


# Paper milestone item (tab:mc_items) of each ladder rung; coal has none.
PAPER_ITEM = {m: next((p.name for p in tasks.MILESTONES if p.achievement == a), None)
              for m, a in ACHIEVEMENT.items()}


def near_zombies(env) -> list:
    """Zombies that could hit the player in the coming step (kept by the caller, because one
    killed in that step is removed from the world but still strikes)."""
    from crafter import objects

    (x, y), world = env.player.pos, env.world
    ids = world._obj_map[max(x - 3, 0): x + 4, max(y - 3, 0): y + 4]
    return [world._objects[i] for i in ids[ids > 0].tolist()
            if isinstance(world._objects[i], objects.Zombie)]


def damage_source(env, lost: int, zombies: list | None = None) -> str:
    """Best guess at what took `lost` health from the player in the step just taken;
    `zombies` = `near_zombies(env)` from before the step."""
    player, world = env.player, env.world
    if world[player.pos][0] == "lava":
        return "lava"
    for o in zombies if zombies is not None else near_zombies(env):
        if o.cooldown == 5 and player.distance(o) <= 1:
            return "zombie"
    if lost == 1:
        for need in ("drink", "food", "energy"):
            if player.inventory[need] == 0:
                return {"drink": "thirst", "food": "hunger", "energy": "exhaustion"}[need]
    return "arrow"


def run_episode(env_kwargs: dict, contractor_cfg, seed: int, steps: int) -> dict:
    """Play one episode; return milestone steps, length, death cause and timing."""
    env = CrafterEnv(seed, **env_kwargs)
    env.reset()
    diamonds = int(env.world.count("diamond"))  # some worlds have none at all
    agent = Contractor(contractor_cfg, seed)
    first: dict[str, int] = {}
    damage: dict[str, int] = {}
    t_act = t_env = 0.0
    health = env.player.health
    death = None
    t = 0
    for t in range(1, steps + 1):
        zombies = near_zombies(env)
        t0 = time.perf_counter()
        action = agent.act(env)
        t1 = time.perf_counter()
        _, _, done, info = env.step(action)
        t_env += time.perf_counter() - t1
        t_act += t1 - t0
        for event in info["events"]:
            first.setdefault(event, t)
        now = info["inventory"]["health"]
        if now < health:
            source = damage_source(env, health - now, zombies)
            damage[source] = damage.get(source, 0) + (health - now)
            if now <= 0:
                death = source
        health = now
        if done:
            break
    return {
        "seed": seed,
        "diamonds_in_world": diamonds,
        "length": t,
        "died": death is not None,
        "death_cause": death,
        "milestones": {m: first.get(ACHIEVEMENT[m]) for m in MILESTONES},
        "achievements": {k: v for k, v in sorted(first.items())},
        "damage": damage,
        "act_s": t_act,
        "env_s": t_env,
        "replans": agent.replans,
    }


def _work(job: tuple) -> dict:
    return run_episode(*job)


def summarize(records: list[dict], steps: int) -> dict:
    """Aggregate per-episode records into the success table."""
    n = len(records)
    table = {}
    for m in MILESTONES:
        hit = sorted(r["milestones"][m] for r in records if r["milestones"][m] is not None)
        table[m] = {
            "achievement": ACHIEVEMENT[m],
            "paper_item": PAPER_ITEM[m],
            "success": len(hit) / n,
            "episodes": len(hit),
            "mean_steps": statistics.fmean(hit) if hit else None,
            "median_steps": statistics.median(hit) if hit else None,
        }
    lengths = [r["length"] for r in records]
    causes: dict[str, int] = {}
    damage: dict[str, int] = {}
    for r in records:
        if r["died"]:
            causes[r["death_cause"]] = causes.get(r["death_cause"], 0) + 1
        for k, v in r["damage"].items():
            damage[k] = damage.get(k, 0) + v
    present = [r for r in records if r["diamonds_in_world"] > 0]
    total = sum(lengths)
    act_s = sum(r["act_s"] for r in records)
    env_s = sum(r["env_s"] for r in records)
    return {
        "episodes": n,
        "max_steps": steps,
        "milestones": table,
        "episode_length": {"mean": statistics.fmean(lengths), "median": statistics.median(lengths),
                           "min": min(lengths), "max": max(lengths)},
        "deaths": {"rate": sum(r["died"] for r in records) / n, "causes": causes},
        "worlds_without_diamond": n - len(present),
        "diamond_success_where_present": (
            sum(r["milestones"]["diamond"] is not None for r in present) / len(present)
            if present else None),
        "damage_by_source": damage,
        "speed": {
            "steps": total,
            "env_steps_per_s": total / env_s if env_s else None,  # env.step alone
            "steps_per_s": total / (env_s + act_s) if env_s + act_s else None,  # env + planner
            "act_ms": 1e3 * act_s / total,
            "env_ms": 1e3 * env_s / total,
            "planner_share": act_s / (act_s + env_s) if act_s + env_s else None,
        },
    }


def markdown(summary: dict, cfg: Config, command: str, seconds: float) -> str:
    s = summary
    lines = [
        f"# Contractor success rates ({cfg.env.domain})",
        "",
        f"{s['episodes']} episodes × up to {s['max_steps']} steps, seeds {cfg.seed}…"
        f"{cfg.seed + s['episodes'] - 1}, contractor noise={cfg.contractor.noise}, "
        f"explore_prob={cfg.contractor.explore_prob}, explore_steps={cfg.contractor.explore_steps}, "
        f"max_milestone={cfg.contractor.max_milestone}. Generated by `contractor_eval.py`; "
        "do not edit by hand.",
        "",
        "| milestone | paper item | success | episodes | mean steps | median steps |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for m, row in s["milestones"].items():
        mean = f"{row['mean_steps']:.0f}" if row["mean_steps"] is not None else "–"
        med = f"{row['median_steps']:.0f}" if row["median_steps"] is not None else "–"
        lines.append(f"| {m} | {row['paper_item'] or '–'} | {100 * row['success']:.1f}% | {row['episodes']} | {mean} | {med} |")
    el, d, sp = s["episode_length"], s["deaths"], s["speed"]
    causes = ", ".join(f"{k} {v}" for k, v in sorted(d["causes"].items())) or "none"
    dmg = ", ".join(f"{k} {v}" for k, v in sorted(s["damage_by_source"].items())) or "none"
    lines += [
        "",
        f"- episode length: mean {el['mean']:.0f}, median {el['median']:.0f}, "
        f"min {el['min']}, max {el['max']}",
        f"- deaths: {100 * d['rate']:.1f}% of episodes; causes: {causes}",
        f"- worlds without any diamond: {s['worlds_without_diamond']} of {s['episodes']}"
        + (f"; diamond success in the others: {100 * s['diamond_success_where_present']:.1f}%"
           if s["diamond_success_where_present"] is not None else ""),
        f"- health lost by source (all episodes): {dmg}",
        f"- speed (one worker process): env alone {sp['env_steps_per_s']:.0f} steps/s, "
        f"env + planner {sp['steps_per_s']:.0f} steps/s (act {sp['act_ms']:.3f} ms, "
        f"step {sp['env_ms']:.3f} ms; planner {100 * sp['planner_share']:.0f}% of the time)",
        f"- wall time: {seconds / 60:.1f} min",
        "",
        "Command:",
        "",
        "```",
        command,
        "```",
        "",
    ]
    return "\n".join(lines)


def evaluate(cfg: Config, episodes: int, steps: int, out: str, workers: int | None = None) -> dict:
    """Run the contractor for `episodes` episodes of ≤ `steps` steps; write json + md to `out`."""
    from tqdm import tqdm

    if episodes < 1 or steps < 1:
        raise ValueError(f"episodes={episodes} and steps={steps} must both be ≥ 1")
    Contractor(cfg.contractor, 0)  # validate the contractor config before forking anything
    env_kwargs = {"domain": cfg.env.domain, "worldgen_shift": cfg.env.worldgen_shift,
                  "size": cfg.env.size, "length": min(cfg.env.length, steps)}
    jobs = [(env_kwargs, cfg.contractor, cfg.seed + i, steps) for i in range(episodes)]
    workers = workers or min(episodes, os.cpu_count() or 1)
    start = time.time()
    records = []
    if workers == 1:
        for job in tqdm(jobs, desc="contractor", unit="ep"):
            records.append(_work(job))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for rec in tqdm(pool.imap_unordered(_work, jobs), total=len(jobs),
                            desc="contractor", unit="ep"):
                records.append(rec)
    records.sort(key=lambda r: r["seed"])
    seconds = time.time() - start
    summary = summarize(records, steps)
    command = " ".join(shlex.quote(a) for a in ["dreamer4", *sys.argv[1:]]) \
        if Path(sys.argv[0]).name in ("dreamer4", "__main__.py", "cli.py") else \
        " ".join(shlex.quote(a) for a in sys.argv)
    result = {**run_record(cfg, command=command, wall_s=seconds, workers=workers),
              **summary, "records": records}
    out_dir = Path(out)
    atomic_write_json(out_dir / "contractor.json", result)
    atomic_write_text(out_dir / "contractor.md", markdown(summary, cfg, command, seconds))
    return result
