"""Termination statistics of a dataset folder, with count-based intervals (issue 20; docs/agent.md
"Continuation head").

A Crafter episode is *terminal* when it ends in death: its last row has `done` and `discount == 0`
(docs/data.md; a time limit has `done` with discount 1, and a recording we truncated has no `done`).
The agent's continuation head learns these frames, so how many the training data holds decides what
it can learn: this module counts them per split, from the episode files' `done` / `discount` arrays
only (an `.npz` member is decompressed on access, so no frame is read; checksums are verified by the
loaders that read the frames).

Intervals are exact for counts: Clopper–Pearson (beta quantiles, scipy) for the share of episodes
that end in death and for the per-step termination rate (deaths / recorded steps, the quantity the
head's predicted rate is compared with). Counts this small (16 deaths in 57 episodes) are where a
normal approximation misleads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dreamer4.data.episodes import SPLITS, Dataset


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided interval of a binomial proportion k / n (n = 0: the whole [0, 1])."""
    from scipy import stats

    if n <= 0:
        return (0.0, 1.0)
    a = (1 - level) / 2
    lo = 0.0 if k <= 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k >= n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return (lo, hi)


def episode_ends(root: str | Path, domain: str | None = None) -> list[dict]:
    """Per episode of the dataset (optionally one domain): file, split, recorded steps, and the step
    of its death (None when it did not die)."""
    ds = Dataset.open(root)
    out = []
    for info in ds.episodes:
        if domain is not None and info.domain != domain:
            continue
        with np.load(ds.root / info.file, allow_pickle=False) as z:
            done, discount = z["done"], z["discount"]
        died = bool(len(done) and done[-1] and discount[-1] == 0)
        out.append({"file": info.file, "split": info.split, "steps": int(len(done) - 1),
                    "death_step": int(len(done) - 1) if died else None})
    return out


def termination_stats(root: str | Path, domain: str | None = None, level: float = 0.95) -> dict:
    """{split: counts and intervals} plus `all` (see the module docstring)."""
    ends = episode_ends(root, domain)
    out = {}
    for split in (*SPLITS, "all"):
        eps = [e for e in ends if split == "all" or e["split"] == split]
        k = sum(e["death_step"] is not None for e in eps)
        steps = sum(e["steps"] for e in eps)
        deaths = [e["death_step"] for e in eps if e["death_step"] is not None]
        out[split] = {"episodes": len(eps), "deaths": k, "steps": steps,
                      "death_share": k / len(eps) if eps else None, "death_share_ci": clopper_pearson(k, len(eps), level),
                      "rate_per_step": k / steps if steps else None, "rate_ci": clopper_pearson(k, steps, level),
                      "mean_death_step": float(np.mean(deaths)) if deaths else None}
    out["root"], out["level"], out["interval"] = str(root), level, "Clopper-Pearson"
    return out


def describe(stats: dict, split: str = "train") -> str:
    """One line: 'train: 16 of 57 episodes end in death (28%, 95% CP 17–42%); 3.1e-4 per step [...]'."""
    s = stats[split]
    if not s["episodes"]:
        return f"{split}: no episodes"
    lo, hi = s["death_share_ci"]
    rlo, rhi = s["rate_ci"]
    rate = s["rate_per_step"] or 0.0
    return (f"{split}: {s['deaths']} of {s['episodes']} episodes end in death ({100 * s['death_share']:.0f}%, "
            f"{100 * stats['level']:.0f}% CP {100 * lo:.0f}–{100 * hi:.0f}%); {rate:.2e} per step "
            f"[{rlo:.1e}, {rhi:.1e}] over {s['steps']} steps")


# --------------------------------------------------------------------------- the extra source

# World seeds of the extra source start here (+ collect.seed): apart from the contractor's data
# (collect.seed + i, i < 10^4 at every profile) and below the evaluation worlds (diamond.seed = 10^6).
EXTRA_SEED_OFFSET = 100_000


def extra_data_dir(cfg) -> Path:
    """Where the labelled extra source of `cfg.agent.extra_source` lives: `<data_dir>-extra-<source>`."""
    return Path(f"{cfg.path(cfg.data_dir)}-extra-{cfg.agent.extra_source}")


def extra_collect_config(cfg):
    """The collect config that records the extra source: its policy, `agent.extra_episodes` episodes
    of up to `agent.extra_length` steps on world seeds collect.seed + EXTRA_SEED_OFFSET + i, everything
    else as the main data's."""
    import dataclasses

    c, a = cfg.collect, cfg.agent
    return dataclasses.replace(cfg, collect=dataclasses.replace(
        c, policy=a.extra_source, episodes=a.extra_episodes, length=a.extra_length, seed=c.seed + EXTRA_SEED_OFFSET))


def extra_collect_command(cfg) -> str:
    c = extra_collect_config(cfg).collect
    return (f"dreamer4 data collect --profile {cfg.profile} collect.policy={c.policy} collect.seed={c.seed} "
            f"collect.episodes={c.episodes} collect.length={c.length} data_dir={extra_data_dir(cfg)}")
