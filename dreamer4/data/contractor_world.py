"""What the contractor knows of Crafter: action ids, its milestone ladder and tunables, the per-step
world snapshot and the grid search its plans use (`dreamer4.data.contractor`)."""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from crafter import constants

ACTIONS: tuple[str, ...] = tuple(constants.actions)
_A = {name: i for i, name in enumerate(ACTIONS)}
NOOP, DO, SLEEP = _A["noop"], _A["do"], _A["sleep"]
_DIRS = ((-1, 0), (1, 0), (0, -1), (0, 1))
_MOVE = {(-1, 0): _A["move_left"], (1, 0): _A["move_right"],
         (0, -1): _A["move_up"], (0, 1): _A["move_down"]}
_MOVE_DIR = {a: d for d, a in _MOVE.items()}
_NOISE_ACTIONS = tuple(i for i, name in enumerate(ACTIONS) if name != "sleep")
INF = float("inf")
_HERE = -1  # `_navigate` result: already standing on a goal cell

# The contractor's ladder and the achievement that marks each rung. `dreamer4.envs.tasks`
# holds the paper's 12 milestone items; Crafter's iron pickaxe also needs coal, which is no
# paper item, so the ladder here is Crafter's own (every mapped paper item is a rung of it;
# `contractor_eval` labels the rungs with their paper names).
_LADDER = {
    "wood": "collect_wood", "place_table": "place_table", "wood_pickaxe": "make_wood_pickaxe",
    "stone": "collect_stone", "stone_pickaxe": "make_stone_pickaxe", "coal": "collect_coal",
    "iron": "collect_iron", "place_furnace": "place_furnace",
    "iron_pickaxe": "make_iron_pickaxe", "diamond": "collect_diamond",
}
MILESTONES: tuple[str, ...] = tuple(_LADDER)
ACHIEVEMENT = dict(_LADDER)  # milestone → Crafter achievement

# Collectable material → (inventory item, milestone fired by collecting it).
_COLLECT = {"tree": ("wood", "wood"), "stone": ("stone", "stone"), "coal": ("coal", "coal"),
            "iron": ("iron", "iron"), "diamond": ("diamond", "diamond")}
_SOURCE = {item: mat for mat, (item, _) in _COLLECT.items()}  # item → material
_PLACE_MILESTONE = {"table": "place_table", "furnace": "place_furnace"}
_MAKE_MILESTONE = {"wood_pickaxe": "wood_pickaxe", "stone_pickaxe": "stone_pickaxe",
                   "iron_pickaxe": "iron_pickaxe"}
_STATION_REACH = 30  # path cost up to which an existing table/furnace is reused, not rebuilt
_PLAN_AGE = 40  # steps after which a cached path is recomputed
_COOLDOWN = 20  # steps a goal without a path is skipped
NIGHT = 0.5  # daylight below which the night routine applies (tuned: 0.35 … 0.85 tried)


@dataclass
class _Plan:
    key: tuple
    path: list  # flat cell indices, path[0] = start
    i: int
    born: int


class _Snap:
    """What the contractor reads from the env in one step."""

    def __init__(self, world, player, reach: int = 9):
        self.world, self.player = world, player
        self.mat = world._mat_map  # (W, H) material ids, indexed [x, y]
        self.W, self.H = self.mat.shape
        self.x, self.y = int(player.pos[0]), int(player.pos[1])
        self.u = self.x * self.H + self.y
        self.facing = (int(player.facing[0]), int(player.facing[1]))
        self.inv = player.inventory
        self.sleeping = player.sleeping
        x0, x1 = max(self.x - reach, 0), min(self.x + reach + 1, self.W)
        y0, y1 = max(self.y - reach, 0), min(self.y + reach + 1, self.H)
        ids = world._obj_map[x0:x1, y0:y1]  # creatures within `reach`, in index order
        self.near = [o for o in (world._objects[i] for i in ids[ids > 0].tolist())
                     if o is not player]

    def inside(self, x: int, y: int) -> bool:
        return 0 <= x < self.W and 0 <= y < self.H

    def obj_at(self, x: int, y: int):
        return self.world._objects[self.world._obj_map[x, y]] if self.inside(x, y) else None


# --------------------------------------------------------------------------- grid helpers


def _dilate4(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= m[:, :-1]
    out[:, :-1] |= m[:, 1:]
    return out


def _dilate8(m: np.ndarray) -> np.ndarray:
    rows = m.copy()
    rows[1:] |= m[:-1]
    rows[:-1] |= m[1:]
    out = rows.copy()
    out[:, 1:] |= rows[:, :-1]
    out[:, :-1] |= rows[:, 1:]
    return out


_NEIGH_CACHE: dict = {}


def _neighbours(W: int, H: int) -> list:
    """Flat index u = x * H + y → its in-bounds 4-neighbours, in `_DIRS` order."""
    if (W, H) not in _NEIGH_CACHE:
        table = []
        for x in range(W):
            for y in range(H):
                table.append([(x + dx) * H + (y + dy) for dx, dy in _DIRS
                              if 0 <= x + dx < W and 0 <= y + dy < H])
        _NEIGH_CACHE[W, H] = table
    return _NEIGH_CACHE[W, H]


def _dijkstra(cost: list, start: int, goal: list, neigh: list, limit: float):
    """Cheapest path start → any cell with goal[u]; cost[v] is the price of entering v."""
    dist = {start: 0.0}
    prev = {start: -1}
    heap = [(0.0, start)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if goal[u]:
            path = []
            while u != -1:
                path.append(u)
                u = prev[u]
            return path[::-1]
        if d > limit:
            return None
        for v in neigh[u]:
            nd = d + cost[v]
            if nd < dist.get(v, INF):
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    return None
