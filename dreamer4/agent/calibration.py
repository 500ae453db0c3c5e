"""Calibration of the reward and continuation heads: predicted vs recorded, raw head outputs (issue 20).

Imagination training optimises what the reward head predicts and discounts by what the continuation
head predicts (`eq:val`), so both must match the data's rates, or PMPO chases hallucinated reward.
Two readings over the same holdout windows of `imagine.context + imagine.horizon` frames:

- teacher-forced: one pass over the recorded frames at the acting input level τ_obs (fixed noise,
  `agent.policy.observation_signal`), every frame of the window;
- imagined (world-model agents only): from each window's first `imagine.context` frames the world
  model imagines `imagine.horizon` frames with the agent's own policy (`imagination.rollout`, fixed
  generator), as Phase 3 does; the recorded side is the data's frames after the same context.

Quantities: reward per step = the reward head's distance-0 expectation (symexp twohot) against the
window's task reward (+1 where its task event fires); termination rate = 1 − P(continue) against the
recorded deaths (`terminal`). Without a continuation head the prediction is 0 (c_t ≡ 1).

Windows tile each holdout episode backwards from its last frame (every recorded death lies in exactly
one window) and get a task drawn uniformly, as the loader's uniform items do, so the recorded reward
rate is the data's base rate for a random task — what `agent.reward_items: all` trains towards. No
offset or rescaling is applied to the heads' outputs. ratio = predicted / recorded, with the
Clopper–Pearson interval of the recorded rate (events / steps): the prediction is a fixed function of
fixed inputs, so the data's counts are the uncertainty. Verdict against the issue's goal: "within ×2"
when the interval lies inside [½, 2], "outside ×2" when it lies wholly outside, else "inconclusive".

Dimension letters: N windows, T = Tc + H frames, Tc context, H horizon, F feature width.
"""

from __future__ import annotations

import numpy as np
import torch

from dreamer4.agent.heads import AgentModel
from dreamer4.agent.imagination import rollout
from dreamer4.agent.policy import observation_signal
from dreamer4.data.terminations import clopper_pearson
from dreamer4.objectives import corrupt

GOAL = 2.0  # the "within ×2"
CHUNK = 32  # windows per forward pass / rollout batch


def tiled_windows(loader, T: int, seed: int = 0, limit: int | None = None) -> dict:
    """Non-overlapping windows of T frames tiling each episode of `loader` backwards from its last
    frame, as a batch dict (N, T, …) with a uniformly drawn task per window and its `task_reward`.
    At most `limit` windows: every episode's last one (where a death is) first, the rest evenly
    spread over the tiling."""
    from dreamer4.data.loader import to_torch

    last, rest = [], []
    for i in range(len(loader.ep_frames)):
        lo, hi = int(loader.ep_start[i]), int(loader.ep_start[i + 1])
        tiles = list(range(hi - T, lo - 1, -T))
        last += tiles[:1]
        rest += tiles[1:]
    if not last:
        raise ValueError(f"no holdout episode has {T} frames for the calibration windows")
    rest = np.array(sorted(rest), np.int64)
    if limit is not None and len(last) + len(rest) > limit:
        last = last[:limit]
        k = limit - len(last)
        rest = rest[np.linspace(0, len(rest) - 1, num=k).round().astype(np.int64)] if k > 0 and len(rest) else rest[:0]
    starts = np.array(sorted([*last, *rest.tolist()]), np.int64)
    idx = starts[:, None] + np.arange(T)  # (N, T) global frame indices
    rng = np.random.default_rng([seed, 20])
    task = rng.integers(len(loader.tasks), size=len(starts))
    cols = loader._task_cols[task]
    reward = np.take_along_axis(loader.events[idx], cols[:, None, None], axis=2)[..., 0]
    mask = loader.action_mask_frames[idx]
    return {"z": torch.from_numpy(np.ascontiguousarray(loader.image[idx])).float(),
            "action": to_torch(loader.action_value(idx, mask)), "action_mask": torch.from_numpy(mask),
            "task": torch.from_numpy(task.astype(np.int64)), "task_reward": torch.from_numpy(reward.astype(np.float32)),
            "health_change": torch.from_numpy(loader.health_change[idx].copy()),
            "terminal": torch.from_numpy(loader.terminal[idx].copy())}


def _slice(value, sl):
    return {k: v[sl] for k, v in value.items()} if isinstance(value, dict) else value[sl]


@torch.no_grad()
def teacher_forced(agent: AgentModel, cfg, batch: dict, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicted reward and termination probability (N, T) on the recorded frames at τ_obs."""
    g = torch.Generator().manual_seed(seed)
    signal = observation_signal(cfg)
    d_min = 1.0 / cfg.objective.k_max
    rewards, ends = [], []
    N = batch["z"].shape[0]
    for i in range(0, N, CHUNK):
        sl = slice(i, i + CHUNK)
        z1 = batch["z"][sl]
        B, T = z1.shape[:2]
        tau = torch.full((B, T), signal)
        z = corrupt(z1, torch.randn(z1.shape, generator=g), tau)
        _, h = agent(z, tau, torch.full((B, T), d_min), batch["task"][sl], _slice(batch["action"], sl),
                     batch["action_mask"][sl])
        rewards.append(agent.heads.reward_now(h.float()))
        ends.append(1 - agent.heads.continue_prob(h.float()))
    return torch.cat(rewards), torch.cat(ends)


@torch.no_grad()
def imagined(agent: AgentModel, cfg, batch: dict, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicted reward and termination probability (N, H) along rollouts from each window's first
    `imagine.context` frames, actions from the agent's policy."""
    g = torch.Generator().manual_seed(seed)
    Tc, H = cfg.imagine.context, cfg.imagine.horizon
    rewards, ends = [], []
    N = batch["z"].shape[0]
    for i in range(0, N, CHUNK):
        sl = slice(i, i + CHUNK)
        out = rollout(agent, cfg.objective, cfg.sampling, batch["z"][sl, :Tc], batch["task"][sl], H,
                      context_action=_slice(_slice(batch["action"], sl), (slice(None), slice(0, Tc))),
                      context_mask=batch["action_mask"][sl, :Tc], generator=g)
        h = out["features"][:, 1:].float()  # s_1 … s_H
        rewards.append(agent.heads.reward_now(h))
        ends.append(1 - agent.heads.continue_prob(h))
    return torch.cat(rewards), torch.cat(ends)


def compare(predicted: float, events: int, steps: int, level: float = 0.95) -> dict:
    """Predicted rate vs a recorded count (events in steps): the ratio with the recorded rate's
    Clopper–Pearson interval, and the ×2 verdict (module docstring). Infinite bounds are None."""
    recorded = events / steps if steps else None
    lo, hi = clopper_pearson(events, steps, level)

    def div(a, b):  # None: unbounded or undefined (a recorded rate of 0)
        return a / b if b > 0 else None

    ratio = div(predicted, recorded) if recorded is not None else None
    r_lo, r_hi = div(predicted, hi), div(predicted, lo)  # a higher true rate → a lower ratio
    if r_lo is not None and r_hi is not None and 1 / GOAL <= r_lo and r_hi <= GOAL:
        verdict = f"within ×{GOAL:g}"
    elif (r_hi is not None and r_hi < 1 / GOAL) or (r_lo is not None and r_lo > GOAL):
        verdict = f"outside ×{GOAL:g}"
    else:
        verdict = "inconclusive"
    return {"predicted": predicted, "recorded": recorded, "events": int(events), "steps": int(steps),
            "recorded_ci": [lo, hi], "ratio": ratio, "ratio_ci": [r_lo, r_hi], "verdict": verdict}


def _reading(reward: torch.Tensor, end: torch.Tensor, rec_reward: torch.Tensor, rec_terminal: torch.Tensor) -> dict:
    assert reward.shape == end.shape == rec_reward.shape == rec_terminal.shape, \
        f"predicted {tuple(reward.shape)} vs recorded {tuple(rec_reward.shape)}"
    steps = int(rec_reward.numel())
    return {"reward": compare(float(reward.mean()), int(round(float(rec_reward.sum()))), steps),
            "termination": compare(float(end.mean()), int(rec_terminal.sum()), steps)}


def calibrate(agent: AgentModel, cfg, batch: dict, seed: int = 0, imagine: bool = True,
              extra: dict | None = None) -> dict:
    """The calibration record of one agent on the windows `batch` (`tiled_windows`): teacher-forced
    and, with `imagine` (a world-model agent), imagined readings; `extra`: windows of the extra source's
    holdout, read teacher-forced (termination only means something there)."""
    agent.eval()
    Tc = cfg.imagine.context
    r, e = teacher_forced(agent, cfg, batch, seed)
    out = {"windows": int(batch["z"].shape[0]), "frames": int(batch["z"].shape[1]), "context": Tc,
           "horizon": cfg.imagine.horizon, "interval": "Clopper-Pearson 95% of the recorded rate",
           "continuation_head": agent.heads.continuation is not None,
           "teacher_forced": _reading(r, e, batch["task_reward"], batch["terminal"])}
    if imagine:
        r, e = imagined(agent, cfg, batch, seed)
        out["imagined"] = _reading(r, e, batch["task_reward"][:, Tc:], batch["terminal"][:, Tc:])
    if cfg.agent.health_reward:  # the head learns task + health reward: its mean per step, recorded
        w = cfg.agent.health_reward
        target = batch["task_reward"] + w * batch["health_change"]
        out["health_reward"] = {"weight": w, "recorded_per_step": float(target.mean()),
                                "recorded_per_step_after_context": float(target[:, Tc:].mean()),
                                "note": "the readings' `predicted` include the health term; their counts do not"}
    if extra is not None:
        r, e = teacher_forced(agent, cfg, extra, seed)
        out["extra_teacher_forced"] = _reading(r, e, extra["task_reward"], extra["terminal"])
        out["extra_windows"] = int(extra["z"].shape[0])
    return out

