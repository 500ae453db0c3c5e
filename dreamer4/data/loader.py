"""Sequence sampling for world-model and agent training (paper §3.2, §4 "Offline setting").

`SequenceLoader(dataset, cfg.loader, split)` loads the split's episodes into RAM once (uint8
frames in one contiguous array) and draws batches with vectorised numpy indexing. Batch `i` is
a pure function of `(cfg.seed, rank, i)`: `loader.batch(i)` gives random access, so a resumed
run continues the exact batch stream, and DDP ranks draw disjoint streams via `rank`.

Dimension letters: B batch items, T frames per item, H, W pixels, E event columns, K keys.

Batch dict (torch tensors; `action` is a dict of them for a multi-component action space):

    image         (B, T, H, W, 3) uint8
    action        the action that produced frame t (recorded convention), zeros where masked, in
                  the value format of the dataset's action space (`loader.action_space`,
                  `dreamer4.actions`), i.e. what `DynamicsModel(..., action, action_mask)` takes:
                  crafter         (B, T) int64
                  keyboard_mouse  {"keys": (B, T, K=23) bool, "mouse": (B, T) int64}, from the
                                  episodes' `action_keys` / `action_mouse` (VPT imports)
    action_mask   (B, T) bool      False where the label is hidden: episodes without labels, and
                                   every episode's reset frame (no action led to it)
    reward        (B, T) float32   env reward on entering frame t
    done          (B, T) bool      the episode terminated on entering frame t (death/time limit)
    terminal      (B, T) bool      frame t is terminal: the episode ended there in death (discount 0),
                                   the targets of the agent's continuation head (a time limit is not)
    events        (B, T, E) bool   columns = `loader.event_names` (all achievements)
    task          (B,) int64       index into `loader.tasks` (the agent's one-hot task ids; see
                                   "Tasks" below): relevant items → the task whose event the window
                                   contains; uniform items → a random task
    task_reward   (B, T) float32   1 where the item's task event fires (paper: sparse task reward)
    health_change (B, T) float32   health points gained (+) or lost (−) on entering frame t (0 on an
                                   episode's first row, and where the episodes record no health)
    relevant      (B,) bool        item drawn to contain a task event (BC / reward half)
    single_image  (B,) bool        treat the item's T frames as T separate images (the model masks
                                   attention across time); only uniform items are flagged
    episode       (B,) int64       index into `loader.episodes`
    start         (B,) int64       first frame of the window within its episode
    coverage      (B, T)           each frame's inclusion rate under the window sampler (`coverage`)
    mixture_weight (B,) float32    p_uniform / p_mixture of the item (`mixture_weight`): weights a loss
                                   on the relevant/uniform mixture back to the uniform sampler's rates

Choices (see docs/data.md):
- Uniform items: windows of T frames uniform over all valid windows of all episodes (a window
  never crosses episodes; episodes shorter than T frames are skipped for that T).
- End items (`end_frac`, the agent's extra source: `agent.extra_end_frac`): that share of the non-single
  uniform items holds the last T frames of an episode drawn uniformly, so rare episode ends (deaths) reach
  the continuation loss often; `coverage` is then the mixture's inclusion rate (importance weights).
- Relevant items (`relevant_frac`): a task-event occurrence (frame n, task k) is drawn uniformly
  among the split's occurrences of the tasks' events, then the window start
  uniformly among windows that contain the transition that fired it (frames n-1 and n).
- Per-batch counts use stochastic rounding: `n = floor(B·f) + Bernoulli(frac(B·f))`, so every
  batch has the nearest counts and the long-run share is exactly `f` even at B = 1. Items are
  laid out `[relevant | uniform sequences | single images]`; `single_image_frac` is the share of
  the *uniform* items (relevant items exist for temporal losses and are never flagged).
- Action labels (train split only; the holdout always keeps labels, for evaluation): episodes
  in `cfg.action_label_domains` (None = all) are eligible, and the shortest-error *prefix* of the
  eligible episodes in dataset order whose frames come nearest to `action_label_frac` of the
  eligible frames keeps labels — the paper keeps "the first hours", not a random subset.
- Lengths: batch i is long (T2 = `long_seq_len`) iff `length_schedule == "long"` or
  `long_every > 0 and (i + 1) % long_every == 0`; otherwise T1 = `seq_len`.
- Tasks (`loader.tasks`, whose positions are the task ids): `cfg.tasks` if given (event names of
  the dataset), else the task list of the dataset's kind — `envs.tasks.AGENT_TASKS` when its event
  columns are Crafter's achievements (they contain every agent task), otherwise the dataset's own
  event columns in order: for a VPT import that is the 20 tasks of `tab:mc_tasks`
  (`data.vpt.VPT_TASKS` = `envs.tasks.PAPER_TASKS`), never Crafter's ids.
- Action space: inferred from the data, not the config — episodes carrying `action_keys` and
  `action_mouse` (every one of them, or none) are `keyboard_mouse`, others are `crafter` (one
  integer `action`). Check it against `dynamics.action_space` where a model is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from dreamer4.actions import ActionSpace, get_action_space
from dreamer4.config import LoaderConfig
from dreamer4.errors import ConfigError
from dreamer4.data.episodes import ACTION_EXTRAS, DOMAINS, SPLITS, Dataset, DatasetError, EpisodeInfo
from dreamer4.envs.tasks import AGENT_TASKS

ActionArrays = np.ndarray | dict[str, np.ndarray]


def stochastic_round(x: float, rng: np.random.Generator) -> int:
    """floor(x) + Bernoulli(x - floor(x)): unbiased integer count."""
    base = int(np.floor(x))
    return base + int(rng.random() < x - base)


def to_torch(value: ActionArrays, device: torch.device | None = None):
    """A numpy array, or a dict of them (multi-component actions), → torch tensors (on `device`)."""
    if isinstance(value, dict):
        return {k: to_torch(v, device) for k, v in value.items()}
    t = torch.from_numpy(np.ascontiguousarray(value))
    return t if device is None else t.to(device, non_blocking=True)


def labeled_prefix(frames: np.ndarray, frac: float) -> int:
    """How many leading episodes (of sizes `frames`) come nearest to `frac` of all frames."""
    cum = np.concatenate([[0], np.cumsum(frames)])
    return int(np.argmin(np.abs(cum - frac * cum[-1])))  # ties → fewer episodes


def window_coverage(i: np.ndarray, n: np.ndarray, T: int) -> np.ndarray:
    """How many windows of T frames inside an episode of n ≥ T frames hold its frame i: the uniform
    window sampler's relative rate for that frame (1 for the first and last frame, T in the interior)."""
    return (np.minimum(i, n - T) - np.maximum(0, i - T + 1) + 1).astype(np.int64)


class _Windows:
    """Valid window starts for one length T (global frame indices into the loader's arrays)."""

    def __init__(self, loader: "SequenceLoader", T: int):
        starts, frames = loader.ep_start[:-1], loader.ep_frames
        counts = np.maximum(frames - T + 1, 0)
        if counts.sum() == 0:
            raise DatasetError(f"no {loader.split!r} episode has T={T} frames (longest has "
                               f"{int(frames.max())}); lower the sequence length or collect longer episodes")
        self.T, self._starts, self._frames = T, starts, frames
        self.cum = np.concatenate([[0], np.cumsum(counts)])  # (episodes + 1,)
        self.total = int(self.cum[-1])
        self._long = np.flatnonzero(counts > 0)  # episodes with a window of T frames
        self.ends_per_window = self.total / len(self._long)  # W / E: an end item's rate, in uniform windows
        # Relevant windows: occurrences (frame n, task k) with a window holding frames n-1 and n.
        n, k = loader.occ_frame, loader.occ_task
        ep = loader.occ_episode
        lo = np.maximum(starts[ep], n - T + 1)
        hi = np.minimum(n - 1, starts[ep] + frames[ep] - T)
        keep = hi >= lo
        self.rel_lo, self.rel_count, self.rel_task = lo[keep], (hi - lo + 1)[keep], k[keep]
        # Per task: the intervals [lo, lo + count) of its occurrences sorted by each end, with running
        # sums of 1 / count, so `relevant_prob` is two binary searches per item.
        self._rel_by_task = {}
        for task in np.unique(self.rel_task):
            sel = self.rel_task == task
            lo_k, hi_k, inv = self.rel_lo[sel], self.rel_lo[sel] + self.rel_count[sel], 1.0 / self.rel_count[sel]
            by_lo, by_hi = np.argsort(lo_k, kind="stable"), np.argsort(hi_k, kind="stable")
            self._rel_by_task[int(task)] = (lo_k[by_lo], np.concatenate([[0.0], np.cumsum(inv[by_lo])]),
                                            hi_k[by_hi], np.concatenate([[0.0], np.cumsum(inv[by_hi])]))

    def uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        u = rng.integers(self.total, size=n)
        e = np.searchsorted(self.cum, u, side="right") - 1
        return self._starts[e] + (u - self.cum[e])

    def ends(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Starts of windows holding the last T frames of episodes drawn uniformly (among those of ≥ T frames)."""
        e = self._long[rng.integers(len(self._long), size=n)]
        return self._starts[e] + self._frames[e] - self.T

    def relevant(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        j = rng.integers(len(self.rel_lo), size=n)
        return self.rel_lo[j] + rng.integers(self.rel_count[j]), self.rel_task[j]

    def relevant_prob(self, start: np.ndarray, task: np.ndarray) -> np.ndarray:
        """P(`relevant` draws the window at global frame `start` with `task`), per item:
        (1 / J) Σ_j [task_j = task, lo_j ≤ start < lo_j + count_j] / count_j over its J occurrences."""
        out = np.zeros(len(start))
        for task_id, (lo, cum_lo, hi, cum_hi) in self._rel_by_task.items():
            sel = task == task_id
            s = start[sel]  # Σ over intervals begun at or before s, minus those ended at or before s
            out[sel] = cum_lo[np.searchsorted(lo, s, side="right")] - cum_hi[np.searchsorted(hi, s, side="right")]
        return np.maximum(out, 0.0) / max(len(self.rel_lo), 1)  # max: float round-off of the differences


class SequenceLoader:
    """Batches of sequences from one split of a dataset; see the module docstring."""

    def __init__(self, dataset: Dataset | str | Path, cfg: LoaderConfig, split: str = "train", *,
                 domains: Iterable[str] | None = None, rank: int = 0,
                 device: torch.device | str | None = None):
        ds = dataset if isinstance(dataset, Dataset) else Dataset.open(dataset)
        if split not in SPLITS:
            raise ConfigError(f"split {split!r} is not one of {', '.join(SPLITS)}")
        if cfg.length_schedule == "alternating" and cfg.long_every and cfg.long_seq_len < cfg.seq_len:
            raise ConfigError(f"loader.long_seq_len={cfg.long_seq_len} must be ≥ loader.seq_len={cfg.seq_len}")
        self.dataset, self.cfg, self.split, self.rank = ds, cfg, split, rank
        self.device = torch.device(device) if device is not None else None
        domains = None if domains is None else tuple(domains)
        for d in domains or ():
            if d not in DOMAINS:
                raise ConfigError(f"domain {d!r} is not one of {', '.join(DOMAINS)}")
        self.episodes: list[EpisodeInfo] = ds.select(split, domains)
        if not self.episodes:
            raise DatasetError(f"dataset {str(ds.root)!r} has no {split!r} episodes"
                               + (f" in domains {list(domains)}" if domains else ""))
        self._load()
        self.tasks = self._resolve_tasks(cfg.tasks)
        self.labeled = self._label_mask()  # (episodes,) bool
        self.action_mask_frames = self.labeled[self.frame_episode] & ~self.is_first  # (N,)
        self._task_cols = np.array([self.event_names.index(t) for t in self.tasks], np.int64)
        occ_frame, occ_task = np.nonzero(self.events[:, self._task_cols])
        self.occ_frame, self.occ_task = occ_frame.astype(np.int64), occ_task.astype(np.int64)
        self.occ_episode = self.frame_episode[self.occ_frame]
        self._windows: dict[int, _Windows] = {}
        lengths = {cfg.long_seq_len} if cfg.length_schedule == "long" else {cfg.seq_len}
        if cfg.length_schedule == "alternating" and cfg.long_every:
            lengths.add(cfg.long_seq_len)
        for T in sorted(lengths):
            self.windows(T)  # fail at construction, not at batch 1000
        if cfg.relevant_frac > 0:
            for T, w in self._windows.items():
                if len(w.rel_lo) == 0:
                    raise DatasetError(
                        f"loader.relevant_frac={cfg.relevant_frac} but the {split!r} split has no "
                        f"window of T={T} frames containing an event of {list(self.tasks)}")

    # ------------------------------------------------------------------ setup

    def _load(self) -> None:
        """Read every episode once into contiguous arrays (`N` = total frames)."""
        frames = np.array([e.frames for e in self.episodes], np.int64)
        self.ep_frames = frames
        self.ep_start = np.concatenate([[0], np.cumsum(frames)])  # (episodes + 1,)
        n = int(self.ep_start[-1])
        first = self.dataset.read(self.episodes[0], extras=ACTION_EXTRAS)
        self.event_names: tuple[str, ...] = first.event_names
        multi = all(k in first.extras for k in ACTION_EXTRAS)
        self.action_space: ActionSpace = get_action_space("keyboard_mouse" if multi else "crafter")
        H, W = first.image.shape[1:3]
        self.image = np.empty((n, H, W, 3), np.uint8)
        self.action = np.empty(n, np.int64)  # keyboard_mouse: the mouse class (the episodes' `action`)
        self.reward = np.empty(n, np.float32)
        self.done = np.empty(n, bool)
        self.terminal = np.empty(n, bool)
        self.health_change = np.zeros(n, np.float32)
        self.events = np.empty((n, len(self.event_names)), bool)
        if multi:
            keys = next(c for c in self.action_space.components if c.name == "keys")
            mouse = next(c for c in self.action_space.components if c.name == "mouse")
            self.action_keys = np.empty((n, keys.size), bool)
            self.action_mouse = np.empty(n, np.int64)
        for i, info in enumerate(self.episodes):
            ep = first if i == 0 else self.dataset.read(info, extras=ACTION_EXTRAS)
            if ep.event_names != self.event_names or ep.image.shape[1:3] != (H, W):
                raise DatasetError(f"episode {info.file!r} has frames {ep.image.shape[1:3]} / events "
                                   f"{len(ep.event_names)}, unlike the first episode's {(H, W)} / "
                                   f"{len(self.event_names)}")
            if all(k in ep.extras for k in ACTION_EXTRAS) != multi:
                raise DatasetError(f"episode {info.file!r} {'lacks' if multi else 'has'} the action components "
                                   f"{list(ACTION_EXTRAS)}, unlike the first episode {self.episodes[0].file!r}: "
                                   f"one dataset holds one action space")
            sl = slice(self.ep_start[i], self.ep_start[i + 1])
            self.image[sl], self.action[sl], self.reward[sl] = ep.image, ep.action, ep.reward
            self.done[sl], self.events[sl] = ep.done, ep.events
            self.terminal[sl] = ep.done & (ep.discount == 0)  # death, not a time limit
            if "health" in ep.inventory_names:
                health = ep.inventory[:, ep.inventory_names.index("health")].astype(np.float32)
                self.health_change[sl] = np.diff(health, prepend=health[:1])
            if multi:
                k, m = ep.extras["action_keys"], ep.extras["action_mouse"]
                if k.shape[1] != keys.size or m.min() < 0 or m.max() >= mouse.size:
                    raise DatasetError(f"episode {info.file!r}: action_keys {k.shape} / action_mouse in "
                                       f"[{m.min()}, {m.max()}] are not the keyboard_mouse space's "
                                       f"(N, {keys.size}) keys / classes in [0, {mouse.size - 1}]")
                self.action_keys[sl], self.action_mouse[sl] = k, m
            del ep
        self.frame_episode = np.repeat(np.arange(len(self.episodes)), frames)  # (N,)
        self.is_first = np.zeros(n, bool)
        self.is_first[self.ep_start[:-1]] = True

    def _resolve_tasks(self, tasks: list[str] | None) -> tuple[str, ...]:
        if tasks is None:  # module docstring, "Tasks": Crafter → AGENT_TASKS; VPT → its 20 columns
            return AGENT_TASKS if set(AGENT_TASKS) <= set(self.event_names) else self.event_names
        unknown = [t for t in tasks if t not in self.event_names]
        if unknown:
            raise ConfigError(f"loader.tasks: unknown events {unknown}; valid: {', '.join(self.event_names)}")
        if not tasks and self.cfg.relevant_frac > 0:
            raise ConfigError("loader.tasks is empty but loader.relevant_frac > 0")
        return tuple(tasks)

    def _label_mask(self) -> np.ndarray:
        labeled = np.zeros(len(self.episodes), bool)
        if self.split != "train":
            labeled[:] = True  # holdout keeps labels: evaluation conditions on true actions
            return labeled
        doms = self.cfg.action_label_domains
        eligible = np.array([doms is None or e.domain in doms for e in self.episodes])
        idx = np.flatnonzero(eligible)
        k = labeled_prefix(self.ep_frames[idx], self.cfg.action_label_frac) if len(idx) else 0
        labeled[idx[:k]] = True
        return labeled

    # ------------------------------------------------------------------ sampling

    def action_value(self, idx: np.ndarray, mask: np.ndarray) -> ActionArrays:
        """Action labels at global frame indices `idx` (any shape L) in the value format of
        `self.action_space` (module docstring), zeroed where `mask` (shape L) is False."""
        if self.action_space.name == "crafter":
            return np.where(mask, self.action[idx], 0)
        return {"keys": self.action_keys[idx] & mask[..., None],
                "mouse": np.where(mask, self.action_mouse[idx], 0)}

    def windows(self, T: int) -> _Windows:
        if T not in self._windows:
            self._windows[T] = _Windows(self, T)
        return self._windows[T]

    def seq_len(self, index: int) -> int:
        """T for batch `index` under the length schedule."""
        c = self.cfg
        if c.length_schedule == "long" or (c.long_every and (index + 1) % c.long_every == 0):
            return c.long_seq_len
        return c.seq_len

    def sample_indices(self, index: int) -> dict[str, np.ndarray]:
        """The numpy layout of batch `index`: global window starts, flags, tasks."""
        c = self.cfg
        rng = np.random.default_rng([c.seed, self.rank, index])
        T, B = self.seq_len(index), c.batch_size
        w = self.windows(T)
        n_rel = stochastic_round(B * c.relevant_frac, rng) if c.relevant_frac > 0 else 0
        n_uni = B - n_rel
        n_single = stochastic_round(n_uni * c.single_image_frac, rng)
        rel_start, rel_task = w.relevant(rng, n_rel) if n_rel else (np.zeros(0, np.int64),) * 2
        uni_start = w.uniform(rng, n_uni)
        if c.end_frac > 0:  # the first n_end uniform items (never single images) end their episode
            n_end = stochastic_round((n_uni - n_single) * c.end_frac, rng)
            uni_start[:n_end] = w.ends(rng, n_end)
        uni_task = rng.integers(len(self.tasks), size=n_uni) if self.tasks else np.zeros(n_uni, np.int64)
        start = np.concatenate([rel_start, uni_start]).astype(np.int64)
        relevant = np.arange(B) < n_rel
        single = np.arange(B) >= B - n_single
        return {"start": start, "task": np.concatenate([rel_task, uni_task]).astype(np.int64),
                "relevant": relevant, "single_image": single, "T": np.int64(T)}

    def batch(self, index: int) -> dict[str, torch.Tensor]:
        """Batch number `index` (deterministic in `cfg.seed`, `rank`, `index`)."""
        s = self.sample_indices(index)
        T = int(s["T"])
        idx = s["start"][:, None] + np.arange(T)  # (B, T) global frame indices
        episode = self.frame_episode[s["start"]]
        events = self.events[idx]  # (B, T, E)
        if self.tasks:
            cols = self._task_cols[s["task"]]
            task_reward = np.take_along_axis(events, cols[:, None, None], axis=2)[..., 0]
        else:
            task_reward = np.zeros(idx.shape, bool)
        mask = self.action_mask_frames[idx]
        out = {
            "image": self.image[idx],
            "action": self.action_value(idx, mask),
            "action_mask": mask,
            "reward": self.reward[idx],
            "done": self.done[idx],
            "terminal": self.terminal[idx],
            "events": events,
            "task": s["task"],
            "task_reward": task_reward.astype(np.float32),
            "health_change": self.health_change[idx],
            "relevant": s["relevant"],
            "single_image": s["single_image"],
            "episode": episode.astype(np.int64),
            "start": s["start"] - self.ep_start[episode],
            "coverage": self.coverage(s["start"], T),
            "mixture_weight": self.mixture_weight(s["start"], s["task"], T).astype(np.float32),
        }
        return {k: to_torch(v, self.device) for k, v in out.items()}

    def coverage(self, start: np.ndarray, T: int) -> np.ndarray:
        """(B, T) `window_coverage` of the frames of the windows that begin at the global frames `start`:
        a frame's inclusion rate in an item, in units of one of the W uniform windows. With `end_frac` = ρ
        the rate is that of the mixture, (1 − ρ)·coverage + ρ·(W / E)·[frame among its episode's last T]
        for E episodes of ≥ T frames — exact over the non-single uniform items, the ones the continuation
        head reads — so T / coverage stays each frame's importance weight there."""
        episode = self.frame_episode[start]
        n = self.ep_frames[episode][:, None]
        i = (start - self.ep_start[episode])[:, None] + np.arange(T)  # frame index within its episode
        cov = window_coverage(i, n, T)
        rho = self.cfg.end_frac
        if rho == 0:
            return cov
        return (1 - rho) * cov + rho * self.windows(T).ends_per_window * (i >= n - T)

    def mixture_weight(self, start: np.ndarray, task: np.ndarray, T: int) -> np.ndarray:
        """(B,) importance weight p_uniform / p_mixture of each (window, task) item: the sampler draws the
        temporal items (all but single images) from a mixture of the relevant sampler (share f′) and uniform
        windows with a uniform task, so a loss weighted by this has the uniform sampler's expectation —
        the data's event rate — while seeing every relevant item (`agent.reward_items: weighted`). With
        f = `relevant_frac` and σ = `single_image_frac`, f′ = f / (f + (1 − f)(1 − σ)). 1 without
        relevant items or tasks."""
        c = self.cfg
        if c.relevant_frac <= 0 or not self.tasks:
            return np.ones(len(start))
        w = self.windows(T)
        f = c.relevant_frac / (c.relevant_frac + (1 - c.relevant_frac) * (1 - c.single_image_frac))
        p_uniform = 1.0 / (w.total * len(self.tasks))
        p_mixture = f * w.relevant_prob(start, task) + (1 - f) * p_uniform
        # 0 where the mixture never draws the item (single images when f′ = 1): no loss reads them
        return np.divide(p_uniform, p_mixture, out=np.zeros(len(start)), where=p_mixture > 0)

    def iterate(self, start: int = 0, stop: int | None = None) -> Iterator[dict[str, torch.Tensor]]:
        """Batches `start, start+1, …` (resume a run at its step: `iterate(step)`)."""
        i = start
        while stop is None or i < stop:
            yield self.batch(i)
            i += 1

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return self.iterate()

    @property
    def frames(self) -> int:
        return int(self.ep_start[-1])

    def __repr__(self) -> str:
        return (f"SequenceLoader({str(self.dataset.root)!r}, split={self.split!r}, "
                f"episodes={len(self.episodes)}, frames={self.frames}, labeled={int(self.labeled.sum())}, "
                f"action_space={self.action_space.name}, "
                f"tasks={len(self.tasks)}, B={self.cfg.batch_size}, T={self.cfg.seq_len}/{self.cfg.long_seq_len})")
