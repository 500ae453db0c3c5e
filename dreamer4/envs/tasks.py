"""The paper's Minecraft tasks, milestone items and prompt ladder, mapped to Crafter, as data.

Paper appendix "Minecraft Tasks": `tab:mc_tasks` (20 tasks), `tab:mc_items` (12 milestone
items), `tab:mc_ladder` (25-rung prompt sequence). Crafter is a 2D stand-in with the same
tech tree but fewer steps: wood is used directly (no planks, no sticks), iron is used raw
(no smelting), crafting needs a table/furnace *nearby* rather than an opened GUI, and
"crafting" a table or furnace is the same action as placing it. Every paper entry therefore
maps to a Crafter achievement, or to `None` with the reason recorded (docs/tasks.md shows it).

- `TASKS`: the 20 paper tasks plus the Crafter-only achievements as extra tasks.
  `AGENT_TASKS` = the distinct achievements that carry a task, in a fixed order; a task's
  index there is its one-hot id. Reward for a task = +1 at each step its event fires.
- `MILESTONES`: the 12 items in the paper's order; reached = the achievement's count ≥ 1.
  `milestone_steps` gives the first step each one is reached (None: not reached or unmapped).
- `PROMPT_LADDER`: the paper's ladder with Crafter counts; `PromptLadder` walks it. A rung
  with an inventory item completes when `inventory[item] >= count` (the paper's rule); a
  rung without one (placing a table/furnace) when its achievement rose by `count` since the
  rung began. Consecutive paper rungs that become the same Crafter condition are merged
  (e.g. craft + place crafting table = one `place_table` rung; placing two tables would be
  wrong). `count=None` means ∞ (the last rung, as in the paper).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    name: str  # paper task name (tab:mc_tasks), or the achievement name for Crafter-only tasks
    achievement: str | None  # Crafter achievement whose event is the task's reward; None: none
    paper_index: int | None  # 1-based index in tab:mc_tasks; None for Crafter-only tasks
    note: str = ""


TASKS: tuple[Task, ...] = (
    Task("mine_log", "collect_wood", 1, "a tree gives 1 wood and turns into grass"),
    Task("mine_cobblestone", "collect_stone", 2),
    Task("mine_iron_ore", "collect_iron", 3),
    Task("mine_coal", "collect_coal", 4),
    Task("mine_diamond", "collect_diamond", 5),
    Task("craft_planks", None, 6, "no planks: Crafter recipes use wood directly"),
    Task("craft_stick", None, 7, "no sticks: Crafter tools use wood directly"),
    Task("craft_crafting_table", "place_table", 8,
         "crafting and placing a table are one action (place_table, uses wood)"),
    Task("craft_furnace", "place_furnace", 9,
         "crafting and placing a furnace are one action (place_furnace, uses stone)"),
    Task("craft_iron_ingot", None, 10,
         "no smelting: the iron pickaxe uses raw iron (and coal) next to a furnace"),
    Task("craft_wooden_pickaxe", "make_wood_pickaxe", 11),
    Task("craft_stone_pickaxe", "make_stone_pickaxe", 12),
    Task("craft_iron_pickaxe", "make_iron_pickaxe", 13),
    Task("open_crafting_table", None, 14,
         "no crafting GUI: make_* only needs a table within one cell; nothing is opened"),
    Task("open_furnace", None, 15, "no furnace GUI; nothing is opened"),
    Task("place_crafting_table", "place_table", 16),
    Task("place_furnace", "place_furnace", 17),
    Task("use_wooden_pickaxe", "collect_stone", 18,
         "stone is the first material that requires the wood pickaxe (coal also does)"),
    Task("use_stone_pickaxe", "collect_iron", 19, "iron is the only material needing it"),
    Task("use_iron_pickaxe", "collect_diamond", 20, "diamond is the only material needing it"),
    # Crafter-only achievements: survival, combat, tools and building. Every Crafter
    # achievement thus carries a task, so every event can select "relevant" sequences.
    Task("collect_drink", "collect_drink", None, "survival"),
    Task("collect_sapling", "collect_sapling", None, "survival (farming)"),
    Task("place_plant", "place_plant", None, "survival (farming)"),
    Task("eat_plant", "eat_plant", None, "survival"),
    Task("eat_cow", "eat_cow", None, "survival"),
    Task("wake_up", "wake_up", None, "survival (sleep)"),
    Task("defeat_zombie", "defeat_zombie", None, "combat"),
    Task("defeat_skeleton", "defeat_skeleton", None, "combat"),
    Task("make_wood_sword", "make_wood_sword", None, "combat tool"),
    Task("make_stone_sword", "make_stone_sword", None, "combat tool"),
    Task("make_iron_sword", "make_iron_sword", None, "combat tool"),
    Task("place_stone", "place_stone", None, "building"),
)
PAPER_TASKS: tuple[str, ...] = tuple(t.name for t in TASKS if t.paper_index is not None)
# Distinct achievements carrying a task, first-occurrence order: index = one-hot task id.
AGENT_TASKS: tuple[str, ...] = tuple(dict.fromkeys(t.achievement for t in TASKS if t.achievement))


def task_id(task: str) -> int:
    """One-hot index of an agent task (a Crafter achievement name)."""
    try:
        return AGENT_TASKS.index(task)
    except ValueError:
        raise ValueError(f"unknown task {task!r}; agent tasks: {', '.join(AGENT_TASKS)}") from None


def task_reward(events: Iterable[str], task: str) -> float:
    """+1 at the step the task's event fires (`info['events']` of that step), else 0."""
    task_id(task)  # validates the name
    return 1.0 if task in events else 0.0


def task_rewards(events: np.ndarray, event_names: Sequence[str]) -> np.ndarray:
    """(N, E) bool events (episode file layout) → (N, K) float32 rewards, K = AGENT_TASKS."""
    events = np.asarray(events, bool)
    assert events.ndim == 2 and events.shape[1] == len(event_names), (
        f"events {events.shape} vs {len(event_names)} names")
    names = list(event_names)
    missing = [t for t in AGENT_TASKS if t not in names]
    if missing:
        raise ValueError(f"event_names lack agent tasks: {', '.join(missing)}")
    return events[:, [names.index(t) for t in AGENT_TASKS]].astype(np.float32)


# --------------------------------------------------------------------------- milestones


@dataclass(frozen=True)
class Milestone:
    name: str  # item of tab:mc_items
    achievement: str | None  # reached when this achievement's count is ≥ 1; None: unmapped
    inventory: str | None  # the Crafter inventory item it corresponds to, if there is one
    note: str = ""

    @property
    def mapped(self) -> bool:
        return self.achievement is not None


MILESTONES: tuple[Milestone, ...] = (
    Milestone("log", "collect_wood", "wood"),
    Milestone("planks", None, None, "no planks in Crafter"),
    Milestone("stick", None, None, "no sticks in Crafter"),
    Milestone("crafting_table", "place_table", None, "placed in the world, not an item"),
    Milestone("wooden_pickaxe", "make_wood_pickaxe", "wood_pickaxe"),
    Milestone("cobblestone", "collect_stone", "stone"),
    Milestone("stone_pickaxe", "make_stone_pickaxe", "stone_pickaxe"),
    Milestone("iron_ore", "collect_iron", "iron"),
    Milestone("furnace", "place_furnace", None, "placed in the world, not an item"),
    Milestone("iron_ingot", None, None, "no smelting in Crafter"),
    Milestone("iron_pickaxe", "make_iron_pickaxe", "iron_pickaxe"),
    Milestone("diamond", "collect_diamond", "diamond"),
)
MILESTONE_NAMES: tuple[str, ...] = tuple(m.name for m in MILESTONES)


def milestone_steps(
    achievements: Sequence[Mapping[str, int]] | Mapping[str, np.ndarray],
) -> dict[str, int | None]:
    """First index at which each milestone is reached, or None (not reached, or unmapped).

    `achievements`: cumulative achievement counts per step, either a sequence of dicts
    (`info['achievements']` per step) or a mapping name → (N,) array (episode-file columns
    without their `achievement_` prefix). Index = row: with the Recorder layout row 0 is the
    reset and row t follows step t, so the index is the number of env steps taken.
    Unmapped milestones (planks, stick, iron ingot) are always None: show `Milestone.mapped`
    as "n/a" in tables.
    """
    if isinstance(achievements, Mapping):
        columns = {k: np.asarray(v) for k, v in achievements.items()}
    else:
        names = achievements[0].keys() if len(achievements) else ()
        columns = {k: np.array([a[k] for a in achievements]) for k in names}
    out: dict[str, int | None] = {}
    for m in MILESTONES:
        if m.achievement is None:
            out[m.name] = None
            continue
        if m.achievement not in columns:
            if not columns:  # empty episode
                out[m.name] = None
                continue
            raise KeyError(f"achievements lack {m.achievement!r} (milestone {m.name!r})")
        hit = np.flatnonzero(columns[m.achievement] >= 1)
        out[m.name] = int(hit[0]) if hit.size else None
    return out


# --------------------------------------------------------------------------- prompt ladder


@dataclass(frozen=True)
class PaperRung:
    task: str  # tab:mc_ladder task
    count: int | None  # None = ∞


# tab:mc_ladder, verbatim.
PAPER_LADDER: tuple[PaperRung, ...] = tuple(PaperRung(t, c) for t, c in (
    ("mine_log", 10), ("craft_planks", 20), ("craft_crafting_table", 1),
    ("place_crafting_table", 1), ("craft_stick", 4), ("craft_wooden_pickaxe", 1),
    ("use_wooden_pickaxe", 1), ("mine_cobblestone", 3), ("craft_planks", 4),
    ("craft_crafting_table", 1), ("place_crafting_table", 1), ("craft_stick", 4),
    ("craft_stone_pickaxe", 1), ("use_stone_pickaxe", 1), ("mine_iron_ore", 3),
    ("mine_cobblestone", 8), ("craft_planks", 4), ("craft_crafting_table", 1),
    ("place_crafting_table", 1), ("craft_furnace", 1), ("craft_iron_ingot", 3),
    ("craft_stick", 2), ("craft_iron_pickaxe", 1), ("use_iron_pickaxe", 1),
    ("mine_diamond", None),
))


@dataclass(frozen=True)
class Rung:
    task: str  # agent task (a Crafter achievement) prompted while this rung is active
    item: str | None  # inventory item whose count completes the rung; None: achievement delta
    count: int | None  # threshold on inventory[item], or on the achievement's rise; None = ∞
    paper: tuple[int, ...]  # 0-based PAPER_LADDER rungs this one stands for (empty: added)
    note: str = ""


# Crafter costs (crafter/data.yaml): table 2 wood; furnace 4 stone; wood pickaxe 1 wood;
# stone pickaxe 1 wood + 1 stone; iron pickaxe 1 wood + 1 coal + 1 iron, table and furnace
# nearby; inventory counts cap at 9. Tests check every count against crafter.constants.
PROMPT_LADDER: tuple[Rung, ...] = (
    Rung("collect_wood", "wood", 9, (0,),
         "all wood of the ladder up front, as the paper's 10 logs: 3 tables × 2 + 3 pickaxes"),
    Rung("place_table", None, 1, (2, 3), "craft + place crafting table = one Crafter action"),
    Rung("make_wood_pickaxe", "wood_pickaxe", 1, (5,)),
    Rung("collect_stone", "stone", 1, (6, 7), "use wooden pickaxe + mine cobblestone; "
         "the stone pickaxe needs 1 stone"),
    Rung("collect_wood", "wood", 3, (8,), "the planks for the next table → wood for table + "
         "stone pickaxe; already met if the first rung's wood is still carried"),
    Rung("place_table", None, 1, (9, 10), "a table near the mountains"),
    Rung("make_stone_pickaxe", "stone_pickaxe", 1, (12,)),
    Rung("collect_iron", "iron", 1, (13, 14), "use stone pickaxe + mine iron ore; "
         "the iron pickaxe needs 1 iron"),
    Rung("collect_stone", "stone", 4, (15,), "the furnace needs 4 stone"),
    Rung("collect_coal", "coal", 1, (), "added: Crafter's iron pickaxe needs coal"),
    Rung("collect_wood", "wood", 3, (16,), "wood for the last table + iron pickaxe"),
    Rung("place_table", None, 1, (17, 18), "the iron pickaxe needs a table and a furnace nearby"),
    Rung("place_furnace", None, 1, (19,)),
    Rung("make_iron_pickaxe", "iron_pickaxe", 1, (22,)),
    Rung("collect_diamond", "diamond", None, (23, 24), "use iron pickaxe + mine diamond (∞)"),
)
# Paper rungs with no Crafter counterpart (see TASKS): craft_planks 20 (1), the sticks (4, 11,
# 21) and the iron ingots (20). The later craft_planks rungs (8, 16) become wood top-ups.
DROPPED_PAPER_RUNGS: tuple[int, ...] = tuple(
    i for i in range(len(PAPER_LADDER)) if not any(i in r.paper for r in PROMPT_LADDER))


class PromptLadder:
    """Walks a ladder of rungs: `update(inventory, achievements)` → the task to prompt now.

    Call `reset()` at the episode start (achievement counts zero) and `update` with the
    player's inventory and cumulative achievements before each action. Several rungs may
    complete in one update (e.g. a wood top-up already met). After the last finite rung
    completes, the last task stays prompted and `finished` is True.
    """

    def __init__(self, steps: Sequence[Rung] = PROMPT_LADDER):
        if not steps:
            raise ValueError("a prompt ladder needs at least one rung")
        for r in steps:
            task_id(r.task)
        self.steps = tuple(steps)
        self.reset()

    def reset(self) -> None:
        self.index = 0
        self._baseline = 0  # achievement count of the current rung's task when it began

    @property
    def finished(self) -> bool:
        return self.index >= len(self.steps)

    @property
    def task(self) -> str:
        return self.steps[min(self.index, len(self.steps) - 1)].task

    def _complete(self, rung: Rung, inventory: Mapping[str, int],
                  achievements: Mapping[str, int]) -> bool:
        if rung.count is None:
            return False
        if rung.item is not None:
            return inventory[rung.item] >= rung.count
        return achievements[rung.task] - self._baseline >= rung.count

    def update(self, inventory: Mapping[str, int], achievements: Mapping[str, int]) -> str:
        while not self.finished and self._complete(self.steps[self.index], inventory,
                                                   achievements):
            self.index += 1
            if not self.finished:
                self._baseline = achievements[self.steps[self.index].task]
        return self.task
