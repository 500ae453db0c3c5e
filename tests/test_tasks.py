"""Tasks, milestones and the prompt ladder: names against Crafter, counts against its recipes,
ladder transitions against hand-written trajectories."""

from pathlib import Path

import numpy as np
import pytest
from crafter import constants

from dreamer4.envs.tasks import (
    AGENT_TASKS,
    DROPPED_PAPER_RUNGS,
    MILESTONES,
    PAPER_LADDER,
    PAPER_TASKS,
    PROMPT_LADDER,
    TASKS,
    PromptLadder,
    Rung,
    milestone_steps,
    task_id,
    task_reward,
    task_rewards,
)

ACH = set(constants.achievements)
ITEMS = set(constants.items)


def test_paper_tables_are_complete():
    assert len(PAPER_TASKS) == 20 and len(set(PAPER_TASKS)) == 20
    assert [t.paper_index for t in TASKS if t.paper_index] == list(range(1, 21))
    assert PAPER_TASKS[:3] == ("mine_log", "mine_cobblestone", "mine_iron_ore")
    assert [m.name for m in MILESTONES][:4] == ["log", "planks", "stick", "crafting_table"]
    assert len(MILESTONES) == 12 and len(PAPER_LADDER) == 25
    assert PAPER_LADDER[-1].count is None and PAPER_LADDER[0].count == 10


def test_every_mapped_name_is_real_crafter():
    for t in TASKS:
        assert t.achievement is None or t.achievement in ACH, t
        assert t.achievement is not None or t.note, f"{t.name}: unmapped without a reason"
    for m in MILESTONES:
        assert m.achievement is None or m.achievement in ACH, m
        assert m.inventory is None or m.inventory in ITEMS, m
        assert m.mapped or m.note
    for r in PROMPT_LADDER:
        assert r.task in AGENT_TASKS and (r.item is None or r.item in ITEMS), r
    unmapped = {t.name for t in TASKS if t.achievement is None}
    assert unmapped == {"craft_planks", "craft_stick", "craft_iron_ingot",
                        "open_crafting_table", "open_furnace"}
    assert {m.name for m in MILESTONES if not m.mapped} == {"planks", "stick", "iron_ingot"}


def test_agent_tasks_cover_all_achievements_in_fixed_order():
    assert set(AGENT_TASKS) == ACH and len(AGENT_TASKS) == len(ACH)
    assert AGENT_TASKS[:5] == ("collect_wood", "collect_stone", "collect_iron",
                               "collect_coal", "collect_diamond")
    assert task_id("collect_wood") == 0
    with pytest.raises(ValueError, match="'craft_planks'.*collect_wood"):
        task_id("craft_planks")


def test_rewards_are_plus_one_when_the_event_fires():
    assert task_reward(["collect_wood", "eat_cow"], "eat_cow") == 1.0
    assert task_reward([], "eat_cow") == 0.0
    names = list(constants.achievements)
    events = np.zeros((3, len(names)), bool)
    events[1, names.index("place_table")] = True
    rewards = task_rewards(events, names)
    assert rewards.shape == (3, len(AGENT_TASKS)) and rewards.sum() == 1
    assert rewards[1, task_id("place_table")] == 1


def test_milestones_follow_the_pickaxe_chain():
    # Each tool milestone is implied by the materials its recipe uses (data.yaml).
    order = [m.achievement for m in MILESTONES if m.mapped]
    assert order.index("make_wood_pickaxe") < order.index("collect_stone")
    assert order.index("make_stone_pickaxe") < order.index("collect_iron")
    assert order.index("make_iron_pickaxe") < order.index("collect_diamond")
    assert constants.collect["iron"]["require"] == {"stone_pickaxe": 1}
    assert constants.collect["diamond"]["require"] == {"iron_pickaxe": 1}


def test_milestone_steps_from_dicts_and_arrays():
    zero = {k: 0 for k in constants.achievements}
    steps = [zero, {**zero, "collect_wood": 1}, {**zero, "collect_wood": 2, "place_table": 1}]
    out = milestone_steps(steps)
    assert out["log"] == 1 and out["crafting_table"] == 2 and out["diamond"] is None
    assert out["planks"] is None and list(out) == [m.name for m in MILESTONES]
    arrays = {k: np.array([s[k] for s in steps]) for k in zero}
    assert milestone_steps(arrays) == out
    assert all(v is None for v in milestone_steps([]).values())
    with pytest.raises(KeyError, match="collect_wood"):
        milestone_steps([{"place_table": 1}])


def test_ladder_counts_fit_crafter_recipes():
    wood = constants.place["table"]["uses"]["wood"]
    pick_wood = {p: constants.make[f"{p}_pickaxe"]["uses"]["wood"]
                 for p in ("wood", "stone", "iron")}
    cap = {k: v["max"] for k, v in constants.items.items()}
    r = PROMPT_LADDER
    tables = sum(1 for x in r if x.task == "place_table")
    assert r[0].count == tables * wood + sum(pick_wood.values()) <= cap["wood"]
    top_ups = [x for x in r[1:] if x.task == "collect_wood"]
    assert [x.count for x in top_ups] == [wood + pick_wood["stone"], wood + pick_wood["iron"]]
    stone_rungs = [x.count for x in r if x.task == "collect_stone"]
    assert stone_rungs == [constants.make["stone_pickaxe"]["uses"]["stone"],
                           constants.place["furnace"]["uses"]["stone"]]
    iron_pick = constants.make["iron_pickaxe"]
    assert {x.item: x.count for x in r if x.task in ("collect_iron", "collect_coal")} == {
        k: v for k, v in iron_pick["uses"].items() if k != "wood"}
    assert all(x.count is None or x.count <= cap.get(x.item, 9) for x in r)
    assert r[-1].task == "collect_diamond" and r[-1].count is None
    # Every paper rung is used once or listed as dropped, in the paper's order.
    used = [i for x in r for i in x.paper]
    assert used == sorted(used) and sorted(used + list(DROPPED_PAPER_RUNGS)) == list(range(25))
    assert {PAPER_LADDER[i].task for i in DROPPED_PAPER_RUNGS} == {
        "craft_planks", "craft_stick", "craft_iron_ingot"}


class _Player:
    """Inventory and achievements as the env keeps them, with Crafter's recipe costs."""

    def __init__(self):
        self.inv = {k: v["initial"] for k, v in constants.items.items()}
        self.ach = {k: 0 for k in constants.achievements}

    def do(self, achievement, gain=None, cost=None):
        self.ach[achievement] += 1
        for k, v in (gain or {}).items():
            self.inv[k] += v
        for k, v in (cost or {}).items():
            self.inv[k] -= v


def test_ladder_walks_a_diamond_run():
    p, ladder = _Player(), PromptLadder()
    seen = [ladder.update(p.inv, p.ach)]

    def act(*args, **kw):
        p.do(*args, **kw)
        seen.append(ladder.update(p.inv, p.ach))

    for _ in range(9):
        act("collect_wood", {"wood": 1})
    act("place_table", cost={"wood": 2})
    act("make_wood_pickaxe", {"wood_pickaxe": 1}, {"wood": 1})
    act("collect_stone", {"stone": 1})
    # The wood top-up (3) is met by the carried 6 wood: the ladder jumps straight to the table.
    assert ladder.task == "place_table"
    act("place_table", cost={"wood": 2})
    act("make_stone_pickaxe", {"stone_pickaxe": 1}, {"wood": 1, "stone": 1})
    act("collect_iron", {"iron": 1})
    for _ in range(4):
        act("collect_stone", {"stone": 1})
    act("collect_coal", {"coal": 1})
    assert ladder.task == "place_table"  # top-up met again by the 3 carried wood
    act("place_table", cost={"wood": 2})
    act("place_furnace", cost={"stone": 4})
    act("make_iron_pickaxe", {"iron_pickaxe": 1}, {"wood": 1, "coal": 1, "iron": 1})
    act("collect_diamond", {"diamond": 1})
    act("collect_diamond", {"diamond": 1})
    assert ladder.task == "collect_diamond" and not ladder.finished
    distinct = [t for i, t in enumerate(seen) if i == 0 or seen[i - 1] != t]
    assert distinct == ["collect_wood", "place_table", "make_wood_pickaxe", "collect_stone",
                        "place_table", "make_stone_pickaxe", "collect_iron", "collect_stone",
                        "collect_coal", "place_table", "place_furnace", "make_iron_pickaxe",
                        "collect_diamond"]


def test_ladder_prompts_wood_top_up_and_counts_places_from_rung_start():
    p, ladder = _Player(), PromptLadder()
    for _ in range(4):  # short on wood: only 4 of 9
        p.do("collect_wood", {"wood": 1})
        assert ladder.update(p.inv, p.ach) == "collect_wood"
    # A table placed before its rung is not counted for it.
    p.do("place_table", cost={"wood": 2})
    for _ in range(7):
        p.do("collect_wood", {"wood": 1})
    assert p.inv["wood"] == 9 and ladder.update(p.inv, p.ach) == "place_table"
    assert ladder.update(p.inv, p.ach) == "place_table"  # idempotent without progress
    p.do("place_table", cost={"wood": 2})
    assert ladder.update(p.inv, p.ach) == "make_wood_pickaxe"
    p.do("make_wood_pickaxe", {"wood_pickaxe": 1}, {"wood": 1})
    p.do("collect_stone", {"stone": 1})
    p.inv["wood"] = 1  # lost wood: the top-up rung now asks for it
    assert ladder.update(p.inv, p.ach) == "collect_wood"
    ladder.reset()
    assert ladder.index == 0 and ladder.task == "collect_wood"


def test_finite_ladder_finishes_and_validates():
    ladder = PromptLadder([Rung("collect_wood", "wood", 1, ()), Rung("place_table", None, 1, ())])
    p = _Player()
    p.do("collect_wood", {"wood": 2})
    assert ladder.update(p.inv, p.ach) == "place_table" and not ladder.finished
    p.do("place_table", cost={"wood": 2})
    assert ladder.update(p.inv, p.ach) == "place_table" and ladder.finished
    assert ladder.update(p.inv, p.ach) == "place_table"  # stays on the last task
    with pytest.raises(ValueError, match="unknown task 'craft_planks'"):
        PromptLadder([Rung("craft_planks", None, 1, ())])
    with pytest.raises(ValueError, match="at least one rung"):
        PromptLadder([])


def test_docs_tables_match_the_data():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "tasks.md").read_text()
    for t in TASKS:
        if t.paper_index:
            cell = f"`{t.achievement}`" if t.achievement else "— (no counterpart)"
            assert f"| {t.paper_index} | `{t.name}` | {cell} |" in doc, t
    for i, a in enumerate(AGENT_TASKS):
        assert f"| {i} | `{a}` |" in doc, a
    for k, r in enumerate(PROMPT_LADDER):
        assert f"| C{k} | `{r.task}` |" in doc, r
    for m in MILESTONES:
        cell = f"`{m.achievement}` ≥ 1" if m.mapped else "n/a (unmapped)"
        assert f"| {m.name} | {cell} |" in doc, m
