"""Scripted contractor: the stand-in for the paper's human VPT contractors (DESIGN.md §5).

`Contractor(cfg, seed).act(env)` returns one of Crafter's 17 action indices. It plans over the
env's internal state (`env.world`: material grid and objects; `env.player`: position, facing,
inventory), which learned agents never see; they only get the recorded pixels and actions.

Policy, in priority order every step:
  1. fight a zombie or skeleton in a 4-neighbour cell; step out of an incoming arrow's line;
  2. survival needs with hysteresis: drink (to 9), eat a cow or ripe plant, rest (sleep while
     energy is short) sealed in a pocket when energy is low, when wounded, and at night;
  3. the milestone ladder wood → table → wood pickaxe → stone → stone pickaxe → coal → iron →
     furnace → iron pickaxe → diamond, cut at `cfg.max_milestone`; resources are gathered in
     batches sized by what the rest of the ladder needs; tables/furnaces within reach are
     reused, else new ones are placed; swords are made whenever a table is at hand anyway;
  4. free play once the ladder is done: more diamonds, then wandering.
Imperfection: with probability `cfg.noise` the action is replaced by a uniform random one, and
with probability `cfg.explore_prob` per step an exploratory segment (momentum random walk with
idling, up to `cfg.explore_steps` steps) starts; danger or nightfall cuts a segment short.

Notable choices:
- Paths: Dijkstra over cells (4-neighbour), entry cost 1 on grass/sand/path, 2 through a tree or
  a minable cell (do + move; tunnelling needs the tool), 3 across water with a stone in hand
  (place stone + mine it + move), never lava; +4 next to lava, + penalties near creatures and
  along a skeleton's rows/columns. A path is cached and followed until it breaks, its goal
  changes or it is 40 steps old; a goal without a path is skipped for 20 steps. So planning
  stays a small share of a step (~15% of the time; `contractor_eval` reports it).
- Night (light < 0.5, ~40% of Crafter's 300-step day): zombies spawn only in chunks with ≥ 50
  grass cells, more the darker it is, and a fresh zombie always lands its 2-point hit before it
  can be killed. So at night every goal (even a critical drink, unless dying) plans with the
  cells within 4 steps of such chunks closed; with nothing left to do there the contractor
  rests sealed in, leaving at dawn only once the light is ≥ 0.8 or it is thirsty/hungry.
  Drink and food are topped up in the ~80 steps before and ~30 after the night.
- Facing: `do`/`place_*` act on the facing cell, and a move into a blocked cell only turns. So
  a blocked target is faced by moving into it; a free cell can only be faced by walking into
  the cell in front of it (placement uses a small (cell, facing) search for that).
- Sealing: a lone cell can never be sealed (the cell you came from is always behind you), so
  the shelter is a straight dead end Z→X→Y, dug into stone if need be: walk X, Y, step back to
  X (now facing Z), put a stone on Z. Its walls must stop arrows too, so water and lava (which
  arrows cross) do not count as walls. Zombies hit only from 4-neighbours.
- Safety filters, applied to planned, noisy and exploratory actions alike: never a move onto
  lava (walkable for the player, instant death); never an action that would fire a milestone
  above `max_milestone`. Noise never picks `sleep` (a human does not doze off by accident, and
  a sleeping player in the open takes 7 damage per zombie hit).
- Determinism: one `RandomState(seed)`, four draws per step (plus one per free-play target);
  world scans iterate arrays in index order; so (contractor seed, env seed) fixes the actions.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from crafter import constants, objects

from dreamer4.config import ConfigError, ContractorConfig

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
_NIGHT = 0.5  # daylight below which the night routine applies (tuned: 0.35 … 0.85 tried)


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


# --------------------------------------------------------------------------- the contractor


def check_config(cfg: ContractorConfig) -> None:
    """Raise `ConfigError` naming the bad field and what it accepts."""
    if not 0.0 <= cfg.noise <= 1.0:
        raise ConfigError(f"contractor.noise={cfg.noise} must lie in [0, 1]")
    if not 0.0 <= cfg.explore_prob <= 1.0:
        raise ConfigError(f"contractor.explore_prob={cfg.explore_prob} must lie in [0, 1]")
    if cfg.explore_steps < 1:
        raise ConfigError(f"contractor.explore_steps={cfg.explore_steps} must be ≥ 1")
    if cfg.max_milestone is not None and cfg.max_milestone not in MILESTONES:
        raise ConfigError(f"contractor.max_milestone={cfg.max_milestone!r} is not a milestone; "
                          f"valid choices: {', '.join(MILESTONES)} (or null for no cap)")


class Contractor:
    """Planning demonstrator over Crafter's internal state; see the module docstring."""

    def __init__(self, cfg: ContractorConfig, seed: int):
        check_config(cfg)
        self.cfg = cfg
        self.seed = int(seed)
        top = MILESTONES.index(cfg.max_milestone) if cfg.max_milestone else len(MILESTONES) - 1
        self.allowed: tuple[str, ...] = MILESTONES[: top + 1]
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode; optionally switch to a new seed."""
        if seed is not None:
            self.seed = int(seed)
        self._rng = np.random.RandomState(self.seed)
        self._t = 0
        self._world, self._ids = None, None  # material name → id of the current world
        self._plan: _Plan | None = None
        self._script: list = []  # shelter building steps
        self._need: str | None = None  # survival need being served (hysteresis)
        self._gather: tuple[str, int] | None = None  # (item, target count) batch in progress
        self._explore = 0  # steps left in an exploratory segment
        self._explore_dir = (0, 1)
        self._cooldown: dict = {}
        self._wander: tuple | None = None
        self._ach_total = 0
        self._sig, self._still = None, 0
        self._cost_key, self._cost = None, None
        self._zone_t, self._zone, self._safe = -1, None, False
        self._night, self._dawn, self._light = False, False, 1.0
        self._health, self._hurt_t, self._food = 9, -100, 9
        self.goal = "start"  # name of the goal behind the last action (for inspection)
        self.replans = 0

    # ----------------------------------------------------------------- public

    def act(self, env) -> int:
        """The action (index into Crafter's 17) for the env's current state."""
        world, player = env.world, env.player
        if self._world is not world:
            self._world = world
            self._ids = dict(world._mat_ids)
            self._walk_ids = [self._ids[n] for n in constants.walkable]
            self._open_ids = self._walk_ids + [self._ids["water"], self._ids["lava"]]
        s = _Snap(world, player)
        self._t += 1
        r = self._rng.random_sample(4)  # fixed draws per step keep the stream aligned
        self._bookkeeping(s)
        if self._explore == 0 and r[0] < self.cfg.explore_prob and not s.sleeping:
            self._explore = 1 + int(r[3] * self.cfg.explore_steps)
        if self._explore > 0 and not self._urgent(s):
            self._explore -= 1
            self.goal = "explore"
            action = self._explore_action(s, r[3])
            self._plan = None
        else:
            self._explore = 0
            action = self._decide(s)
        if r[1] < self.cfg.noise:
            action = _NOISE_ACTIONS[int(r[2] * len(_NOISE_ACTIONS))]
        return self._guard(s, action)

    # ----------------------------------------------------------------- top level

    def _bookkeeping(self, s: _Snap) -> None:
        light = s.world.daylight
        # The night routine (module docstring). A longer night, from light 0.85, starved the
        # contractor in its pocket; a shorter one (0.35) fed it to zombies.
        self._night = light < _NIGHT
        self._dawn = light < 0.8 and light > self._light  # zombies linger until ~0.83
        self._light = light
        if s.inv["health"] < self._health:
            self._hurt_t = self._t
        self._health = s.inv["health"]
        total = sum(s.player.achievements.values())
        if total != self._ach_total:  # the world changed in a way we caused: retry goals
            self._ach_total = total
            self._cooldown.clear()
        sig = (s.u, s.facing, tuple(s.inv.values()))
        self._still = self._still + 1 if sig == self._sig else 0
        self._sig = sig
        if self._still >= 25 and not s.sleeping and self._need != "rest":
            self._still = 0  # stuck: drop the plan and wander off for a bit
            if self._plan is not None:
                self._cooldown[self._plan.key] = self._t + _COOLDOWN
            self._plan = None
            self._explore = 8

    def _urgent(self, s: _Snap) -> bool:
        return (s.inv["health"] <= 5 or s.inv["drink"] <= 1 or s.inv["food"] <= 1
                or self._night or self._need == "rest" or self._t - self._hurt_t < 10
                or self._adjacent_enemy(s) is not None or self._arrow_threat(s))

    def _decide(self, s: _Snap) -> int:
        if s.sleeping:
            self.goal = "sleeping"
            return NOOP
        if self._adjacent_enemy(s) is None:
            a = self._side_craft(s)  # one step, and a sword pays for itself in the next fight
            if a is not None:
                return a
        # At night, everything but critical needs and sheltering keeps to cells away from
        # grassy chunks (where zombies spawn); with no such work left, rest sealed in.
        self._safe = self._night
        try:
            steps = [("survive", self._survive), ("progress", self._progress)]
            steps.append(("survive:rest", self._rest) if self._night else
                         ("wander", self._wander_goal))  # (wandering keeps out of the zone)
            for name, fn in steps:
                a = fn(s)
                if a is not None and a != _HERE:
                    if not self.goal.startswith(name):
                        self.goal = name
                    return a
        finally:
            self._safe = False
        self.goal = "idle"
        return NOOP

    def _guard(self, s: _Snap, a: int) -> int:
        """Veto a move onto lava and any action that fires a milestone above the cap."""
        if a in _MOVE_DIR:
            dx, dy = _MOVE_DIR[a]
            if s.inside(s.x + dx, s.y + dy) and s.mat[s.x + dx, s.y + dy] == self._ids["lava"]:
                self._plan = None
                return NOOP
            return a
        name = ACTIONS[a]
        if a == DO:
            fx, fy = s.x + s.facing[0], s.y + s.facing[1]
            if s.inside(fx, fy) and s.obj_at(fx, fy) is None:
                mat = self._world._mat_names[s.mat[fx, fy]]
                if mat in _COLLECT and _COLLECT[mat][1] not in self.allowed:
                    return NOOP
        elif name.startswith("place_") and name[6:] in _PLACE_MILESTONE:
            if _PLACE_MILESTONE[name[6:]] not in self.allowed:
                return NOOP
        elif name.startswith("make_") and name[5:] in _MAKE_MILESTONE:
            if _MAKE_MILESTONE[name[5:]] not in self.allowed:
                return NOOP
        return a

    def _explore_action(self, s: _Snap, r: float) -> int:
        """Momentum random walk with idling; never towards lava, turns away from walls."""
        if r < 0.15:
            return NOOP
        if r < 0.35:
            self._explore_dir = _DIRS[int((r - 0.15) / 0.2 * 4) % 4]
        for k in range(4):
            d = _DIRS[(_DIRS.index(self._explore_dir) + k) % 4]
            if self._free(s, s.x + d[0], s.y + d[1]) and not self._near_lava(
                    s, s.x + d[0], s.y + d[1]):
                self._explore_dir = d
                return _MOVE[d]
        return NOOP

    def _free(self, s: _Snap, x: int, y: int) -> bool:
        return s.inside(x, y) and s.mat[x, y] in self._walk_ids and s.obj_at(x, y) is None

    # ----------------------------------------------------------------- survival

    def _adjacent_enemy(self, s: _Snap):
        """Direction of a zombie/skeleton next to us, the one we face first (no turning)."""
        found = None
        for o in s.near:
            if isinstance(o, (objects.Zombie, objects.Skeleton)):
                d = (int(o.pos[0]) - s.x, int(o.pos[1]) - s.y)
                if abs(d[0]) + abs(d[1]) == 1:
                    if d == s.facing:
                        return d
                    found = found or d
        return found

    def _arrow_threat(self, s: _Snap):
        """The flight direction of an arrow that will hit us if we stay, else None."""
        for o in s.near:
            if not isinstance(o, objects.Arrow):
                continue
            (fx, fy), ax, ay = o.facing, int(o.pos[0]), int(o.pos[1])
            k = (s.x - ax) * fx + (s.y - ay) * fy  # steps along its flight
            if not (0 < k <= 5 and ax + k * fx == s.x and ay + k * fy == s.y):
                continue
            if all(s.mat[ax + i * fx, ay + i * fy] in self._open_ids
                   and s.obj_at(ax + i * fx, ay + i * fy) is None for i in range(1, k)):
                return int(fx), int(fy)
        return None

    def _dodge(self, s: _Snap):
        """Step out of an incoming arrow's line, or wall it off when facing it."""
        f = self._arrow_threat(s)
        if f is None:
            return None
        for d in ((f[1], f[0]), (-f[1], -f[0])):
            if self._free(s, s.x + d[0], s.y + d[1]) and not self._near_lava(
                    s, s.x + d[0], s.y + d[1]):
                return _MOVE[d]
        back = (-f[0], -f[1])
        if s.facing == back and s.inv["stone"] > 0 and self._free(s, s.x + back[0], s.y + back[1]):
            return _A["place_stone"]
        return None

    def _survive(self, s: _Snap):
        d = self._adjacent_enemy(s)
        if d is not None:
            self.goal = "survive:fight"
            return DO if s.facing == d else _MOVE[d]
        d = self._dodge(s)
        if d is not None:
            self.goal = "survive:dodge"
            return d
        inv, night = s.inv, self._night
        edge = not night and s.world.daylight < 0.9999  # the ~50 steps before/after the night
        # Leave a need once it is met.
        if self._need == "drink" and inv["drink"] >= 9:
            self._need = None
        if self._need == "food" and (inv["food"] >= 7 or inv["food"] > self._food + 2):
            self._need = None  # full, or just ate a cow / plant
        self._food = inv["food"]
        if self._need == "rest" and not s.sleeping and inv["health"] >= (7 if night else 6) \
                and inv["energy"] >= (9 if night else 3) and not (
                    self._dawn and min(inv["drink"], inv["food"]) > 3 and self._enclosed(s)):
            self._need = None  # (at dawn, stay sealed in a little longer unless thirsty)
        # Critical thirst/hunger interrupt anything; otherwise start a need when it is due,
        # topping up before and after the night and when passing by. Thirst or hunger at 0
        # costs 1 health per 15 steps and a zombie 2 per contact, so at night even critical
        # needs keep away from the zombie zone (`self._safe`), unless we are dying anyway.
        critical = 1 if night else 2
        if inv["health"] <= 2:
            self._safe = False
        if self._need in ("drink", "food") and inv[self._need] <= 3:
            pass  # serving one critical need: do not run off towards the other half-way
        elif inv["drink"] <= critical:
            self._need = "drink"
        elif inv["food"] <= critical:
            self._need = "food"
        elif inv["health"] <= 3:
            self._need = "rest"  # wounded: heal sealed in before anything that is not critical
        elif self._need is None and night and (inv["energy"] <= 5 or inv["health"] <= 6):
            self._need = "rest"
        elif self._need is None:
            if inv["drink"] <= 5 or (inv["drink"] <= 7 and (edge or self._close(s, "water", 3))):
                self._need = "drink"
            elif inv["food"] <= 5 or (inv["food"] <= 7 and (edge or self._close_cow(s, 5))):
                self._need = "food"
            elif inv["energy"] <= 2 or inv["health"] <= 3:
                self._need = "rest"
        if self._need is None:
            return None
        self.goal = f"survive:{self._need}"
        if self._need == "drink":
            a = self._interact(s, ("drink",), s.mat == self._ids["water"], DO)
        elif self._need == "food":
            a = self._interact(s, ("food",), self._food_mask(s), DO)
        else:
            a = self._rest(s)
        if a is None:  # unreachable for now: let progress go on, retry after the cooldown
            self._need = None
        return a

    def _close(self, s: _Snap, material: str, r: int) -> bool:
        win = s.mat[max(s.x - r, 0): s.x + r + 1, max(s.y - r, 0): s.y + r + 1]
        return bool((win == self._ids[material]).any())

    def _close_cow(self, s: _Snap, r: int) -> bool:
        return any(isinstance(o, objects.Cow) and abs(int(o.pos[0]) - s.x) <= r
                   and abs(int(o.pos[1]) - s.y) <= r for o in s.near)

    def _food_mask(self, s: _Snap) -> np.ndarray:
        m = np.zeros(s.mat.shape, bool)
        for o in s.world.objects:
            if isinstance(o, objects.Cow) or (isinstance(o, objects.Plant) and o.ripe):
                m[int(o.pos[0]), int(o.pos[1])] = True
        return m

    def _rest(self, s: _Snap):
        """Sleep (or wait, at full energy) sealed in a pocket; find or dig one first."""
        self._safe = False
        if self._script:
            a = self._run_script(s)
            if a is not None:
                return a
        if self._enclosed(s):
            return SLEEP if s.inv["energy"] < 9 else NOOP
        front = (s.x + s.facing[0], s.y + s.facing[1])
        if (s.inv["stone"] > 0 and s.inside(*front) and s.mat[front] in self._walk_ids
                and s.obj_at(*front) is None and self._enclosed(s, block=front)):
            return _A["place_stone"]  # re-seal a pocket that was opened (noise, waking up)
        goal, dirs = self._pocket_goal(s)
        a = self._navigate(s, ("shelter",), goal, limit=60)
        if a == _HERE:
            dx, dy = dirs[s.x, s.y]
            H = s.H
            z, x, y = s.u, s.u + dx * H + dy, s.u + 2 * (dx * H + dy)
            self._script = [("enter", x), ("enter", y), ("enter", x), ("place", z), ("sleep",)]
            return self._run_script(s)
        if a is None and (s.inv["energy"] == 0 or (s.inv["energy"] <= 1 and not self._grass_near(s))):
            return SLEEP  # no shelter in reach: doze where we stand rather than faint
        return a

    def _grass_near(self, s: _Snap) -> bool:
        return self._close(s, "grass", 6)

    def _run_script(self, s: _Snap):
        H = s.H
        while self._script:
            step = self._script[0]
            if step[0] == "enter" and s.u == step[1]:
                self._script.pop(0)
                continue
            if step[0] == "place" and s.mat.flat[step[1]] == self._ids["stone"]:
                self._script.pop(0)
                continue
            break
        if not self._script:
            return None
        step = self._script[0]
        a = None
        if step[0] == "enter":
            a = self._enter(s, step[1])
        elif step[0] == "place":
            z = step[1]
            if (s.x + s.facing[0]) * H + s.y + s.facing[1] == z and s.inv["stone"] > 0:
                a = _A["place_stone"]
        else:  # sleep
            self._script.clear()
            a = SLEEP if s.inv["energy"] < 9 else NOOP
        if a is None:  # something moved in the way: give up on this pocket
            self._script.clear()
            self._cooldown[("shelter",)] = self._t + 5
        return a

    def _enclosed(self, s: _Snap, block: tuple | None = None) -> bool:
        """True when the cells connected to us that a zombie can walk or an arrow can fly
        (grass, sand, path, water, lava) are at most two (a pocket), optionally as if cell
        `block` were walled up."""
        neigh = _neighbours(s.W, s.H)
        flat, walk = s.mat.reshape(-1), self._open_ids
        seen, stack = {s.u}, [s.u]
        if block is not None:
            seen.add(block[0] * s.H + block[1])
        while stack:
            for v in neigh[stack.pop()]:
                if v not in seen and flat[v] in walk:
                    seen.add(v)
                    if len(seen) > 2 + (block is not None):
                        return False
                    stack.append(v)
        return True

    def _pocket_goal(self, s: _Snap):
        """Cells Z from which a straight dead end Z→X→Y can be dug/sealed, and its direction."""
        ids, mat = self._ids, s.mat
        walk = np.isin(mat, self._walk_ids)
        free = walk.copy()
        for o in s.near:
            free[int(o.pos[0]), int(o.pos[1])] = False
        solid = ~np.isin(mat, self._open_ids)  # stops zombies and arrows alike
        enter = free | self._minable(s, mat)
        if s.inv["stone"] == 0:  # the seal needs a stone: X or Y must yield one
            gives = (mat == ids["stone"]) & self._can_collect(s, "stone")
        pad = 3
        P = lambda m, v: np.pad(m, pad, constant_values=v)  # noqa: E731
        Fr, En, So = P(free, False), P(enter, False), P(solid, True)
        Gv = P(gives, False) if s.inv["stone"] == 0 else None
        W, H = mat.shape
        goal = np.zeros_like(walk)
        dirs = np.zeros(mat.shape + (2,), np.int64)
        sl = lambda ox, oy, m: m[pad + ox: pad + ox + W, pad + oy: pad + oy + H]  # noqa: E731
        for dx, dy in _DIRS:
            ex, ey = dy, dx  # perpendicular
            ok = sl(0, 0, Fr) & sl(dx, dy, En) & sl(2 * dx, 2 * dy, En)
            for ox, oy in ((dx + ex, dy + ey), (dx - ex, dy - ey), (2 * dx + ex, 2 * dy + ey),
                           (2 * dx - ex, 2 * dy - ey), (3 * dx, 3 * dy)):
                ok &= sl(ox, oy, So)
            if Gv is not None:
                ok &= sl(dx, dy, Gv) | sl(2 * dx, 2 * dy, Gv)
            new = ok & ~goal
            dirs[new] = (dx, dy)
            goal |= ok
        return goal, dirs

    # ----------------------------------------------------------------- progression

    def _achieved(self, s: _Snap, milestone: str) -> bool:
        return s.player.achievements[ACHIEVEMENT[milestone]] > 0

    def _progress(self, s: _Snap):
        if self._gather is not None:
            item, target = self._gather
            if s.inv[item] >= target or not self._can_collect(s, _SOURCE[item]):
                self._gather = None
            else:
                self.goal = f"progress:gather_{item}"
                a = self._collect(s, _SOURCE[item])
                if a is not None:
                    return a
                self._gather = None
        for m in self.allowed:
            if not self._achieved(s, m):
                self.goal = f"progress:{m}"
                a = self._pursue(s, m)
                if a is not None and a != _HERE:
                    return a
        if "diamond" in self.allowed and self._achieved(s, "diamond") and s.inv["diamond"] < 9:
            self.goal = "progress:more_diamond"
            return self._collect(s, "diamond")
        return None

    def _pursue(self, s: _Snap, m: str):
        if m == "stone" and s.inv["wood"] < self._batch(s, "wood", 0) and self._close(
                s, "tree", 5):
            return self._obtain(s, "wood", 0)  # top up the wood before leaving the trees
        if m in ("wood", "stone", "coal", "iron", "diamond"):
            return self._obtain(s, m, 1)
        if m == "place_table":
            if s.inv["wood"] < self._uses("table", "wood"):
                return self._obtain(s, "wood", self._uses("table", "wood"))
            return self._place(s, ("place", "table"), "table")
        if m == "place_furnace":
            return self._stations(s, ("table", "furnace"), reserve={})
        return self._craft(s, m)  # pickaxes

    @staticmethod
    def _uses(name: str, item: str) -> int:
        info = constants.place.get(name) or constants.make[name]
        return info["uses"].get(item, 0)

    def _remaining_crafts(self, s: _Snap) -> list:
        out = []
        for tool in ("wood_pickaxe", "stone_pickaxe", "iron_pickaxe"):
            if tool in self.allowed and s.inv[tool] == 0:
                out.append(tool)
        for sword, tool in (("wood_sword", "wood_pickaxe"), ("stone_sword", "stone_pickaxe")):
            if tool in self.allowed and s.inv[sword] == 0:
                out.append(sword)
        return out

    def _batch(self, s: _Snap, item: str, need: int) -> int:
        """How many of `item` to gather in one go: enough for the rest of the ladder."""
        total = sum(self._uses(c, item) for c in self._remaining_crafts(s))
        if item == "wood" and not self._achieved(s, "place_table"):
            # First table, wood pickaxe and sword as soon as possible (a zombie needs 5 bare-
            # handed hits, 3 with a wood sword); the rest is topped up before leaving trees.
            total = sum(self._uses(c, "wood") for c in ("table", "wood_pickaxe", "wood_sword"))
            total += 1
        elif item == "wood":
            total += 2 * self._uses("table", "wood")  # this table and one more later
        if item == "stone" and "stone_pickaxe" in self.allowed and s.inv["stone_pickaxe"] == 0:
            pass  # just the stone pickaxe and sword first: it mines iron and fights better
        elif item == "stone":
            if "place_furnace" in self.allowed and not self._achieved(s, "place_furnace"):
                total += self._uses("furnace", "stone")
            total += 2  # shelters, water crossings
        if item in ("coal", "iron"):
            total = max(total, 1)
        return int(min(9, max(need, total)))

    def _obtain(self, s: _Snap, item: str, need: int):
        mat = _SOURCE[item]
        if not self._can_collect(s, mat):
            return None
        self._gather = (item, self._batch(s, item, need))
        return self._collect(s, mat)

    def _can_collect(self, s: _Snap, mat: str) -> bool:
        if _COLLECT[mat][1] not in self.allowed:
            return False
        return all(s.inv[k] >= v for k, v in constants.collect[mat]["require"].items())

    def _collect(self, s: _Snap, mat: str):
        if not self._can_collect(s, mat):
            return None
        return self._interact(s, ("collect", mat), s.mat == self._ids[mat], DO)

    def _craft(self, s: _Snap, item: str):
        info = constants.make[item]
        for k, v in info["uses"].items():
            if s.inv[k] < v:
                return self._obtain(s, k, v)
        return self._stations(s, tuple(info["nearby"]), reserve=info["uses"], make=item)

    def _side_craft(self, s: _Snap):
        """Swords: cheap, made only when a table is at hand and the ladder can spare it."""
        if s.inv["wood"] == 0 or not self._at(s, ("table",)):
            return None
        pickaxes = [c for c in self._remaining_crafts(s) if "pickaxe" in c]
        spare = s.inv["wood"] - (self._uses(pickaxes[0], "wood") if pickaxes else 0)
        if s.inv["wood_sword"] == 0 and s.inv["wood_pickaxe"] > 0 and spare >= 1:
            self.goal = "progress:wood_sword"
            return _A["make_wood_sword"]
        if (s.inv["stone_sword"] == 0 and s.inv["stone_pickaxe"] > 0 and spare >= 1
                and s.inv["stone"] >= 1):
            self.goal = "progress:stone_sword"
            return _A["make_stone_sword"]
        return None

    def _at(self, s: _Snap, stations: tuple) -> bool:
        win = s.mat[max(s.x - 1, 0): s.x + 2, max(s.y - 1, 0): s.y + 2]
        return all((win == self._ids[st]).any() for st in stations)

    def _stations(self, s: _Snap, stations: tuple, reserve: dict, make: str | None = None):
        """Stand where every station is within the 3x3 crafting reach, placing missing ones;
        then `make_<make>` (or `_HERE` when only standing there was asked)."""
        if self._at(s, stations):
            return _A[f"make_{make}"] if make else _HERE
        goal = np.ones(s.mat.shape, bool)
        for st in stations:
            goal &= _dilate8(s.mat == self._ids[st])
        if goal.any():
            a = self._navigate(s, ("stations", stations), goal, limit=_STATION_REACH)
            if a is not None and a != _HERE:
                return a
        # No crafting spot in reach: build one. Table first, the furnace next to it.
        table = _dilate8(s.mat == self._ids["table"])
        if not table[s.x, s.y]:
            near = self._navigate(s, ("near", "table"), table, limit=_STATION_REACH) \
                if table.any() and "furnace" in stations else None
            if near is not None and near != _HERE:
                return near
            if near is None:
                return self._build(s, "table", reserve, None)
        return self._build(s, "furnace", reserve, table)

    def _build(self, s: _Snap, name: str, reserve: dict, near: np.ndarray | None):
        """Place station `name` (gathering its cost first) with us standing in `near`."""
        milestone = _PLACE_MILESTONE[name]
        if milestone not in self.allowed:
            return None
        for item, n in constants.place[name]["uses"].items():
            if s.inv[item] < n + reserve.get(item, 0):
                return self._obtain(s, item, n + reserve.get(item, 0))
        return self._place(s, ("place", name), name, near)

    def _place(self, s: _Snap, key: tuple, name: str, near: np.ndarray | None = None):
        """`place_<name>` onto the facing cell, first turning/stepping so that it is free."""
        where = [self._ids[w] for w in constants.place[name]["where"] if w in self._ids]
        a = self._facing_search(s, where, near)
        if a == _HERE:
            return _A[f"place_{name}"]
        if a is None:
            if near is not None and not near[s.x, s.y]:
                return self._navigate(s, key + ("approach",), near, limit=_STATION_REACH)
            self._explore = 3  # boxed in: shuffle about and retry
        return a

    def _facing_search(self, s: _Snap, where: list, near: np.ndarray | None, depth: int = 8):
        """First action of the shortest turn/move sequence that leaves us (inside `near`)
        facing a free cell of a material in `where`; `_HERE` if we already do; None if no
        such sequence within `depth` actions."""
        mat, lava = s.mat, self._ids["lava"]

        def good(x, y, f):
            fx, fy = x + f[0], y + f[1]
            return ((near is None or near[x, y]) and s.inside(fx, fy) and mat[fx, fy] in where
                    and s.obj_at(fx, fy) is None and not self._near_lava(s, x, y))

        start = (s.x, s.y, s.facing)
        if good(*start):
            return _HERE
        seen = {start: None}
        frontier = [start]
        for _ in range(depth):
            nxt = []
            for state in frontier:
                x, y, _f = state
                for d in _DIRS:
                    tx, ty = x + d[0], y + d[1]
                    if s.inside(tx, ty) and mat[tx, ty] == lava:
                        continue
                    moves = (s.inside(tx, ty) and mat[tx, ty] in self._walk_ids
                             and s.obj_at(tx, ty) is None)
                    new = (tx, ty, d) if moves else (x, y, d)
                    if new in seen:
                        continue
                    seen[new] = (state, d)
                    if good(*new):
                        while seen[new][0] != start:
                            new = seen[new][0]
                        return _MOVE[seen[new][1]]
                    nxt.append(new)
            frontier = nxt
        return None

    # ----------------------------------------------------------------- navigation

    def _minable(self, s: _Snap, mat: np.ndarray) -> np.ndarray:
        m = np.zeros(mat.shape, bool)
        for name in _COLLECT:
            if self._can_collect(s, name):
                m |= mat == self._ids[name]
        return m

    def _near_lava(self, s: _Snap, x: int, y: int) -> bool:
        lava = self._ids["lava"]
        return any(s.inside(x + dx, y + dy) and s.mat[x + dx, y + dy] == lava
                   for dx, dy in ((0, 0),) + _DIRS)

    def _zombie_zone(self, s: _Snap) -> np.ndarray:
        """Cells within 4 steps of a chunk with ≥ 50 grass cells: where zombies spawn
        (`crafter.Env._balance_chunk`) and whence they chase."""
        if self._zone_t + 10 > self._t and self._zone is not None:
            return self._zone
        cs = s.world._chunk_size
        W, H = s.mat.shape
        nx, ny = -(-W // cs[0]), -(-H // cs[1])
        grass = np.zeros((nx * cs[0], ny * cs[1]), np.int32)
        grass[:W, :H] = s.mat == self._ids["grass"]
        counts = grass.reshape(nx, cs[0], ny, cs[1]).sum(axis=(1, 3))
        zone = np.repeat(np.repeat(counts >= 50, cs[0], 0), cs[1], 1)[:W, :H]
        for _ in range(4):
            zone = _dilate4(zone)
        self._zone_t, self._zone = self._t, zone
        return zone

    def _costmap(self, s: _Snap) -> list:
        """Entry cost of every cell (flat list), for this step's tools and creatures; in
        night mode (`self._safe`) the zombie zone is closed."""
        if self._cost_key == (self._t, self._safe):
            return self._cost
        ids = self._ids
        lut = np.full(256, INF)
        lut[self._walk_ids] = 1.0
        for name in _COLLECT:
            if self._can_collect(s, name):
                lut[ids[name]] = 2.0
        if s.inv["stone"] > 0 and self._can_collect(s, "stone"):
            lut[ids["water"]] = 3.0  # bridge: place a stone, mine it, step on
        cost = lut[s.mat]
        lava = s.mat == ids["lava"]
        if lava.any():
            cost[_dilate4(lava)] += 4.0
        for o in s.near:
            x, y = int(o.pos[0]), int(o.pos[1])
            if isinstance(o, objects.Plant):
                cost[x, y] = INF
            elif isinstance(o, (objects.Zombie, objects.Skeleton)):
                cost[max(x - 1, 0): x + 2, max(y - 1, 0): y + 2] += 2.0
                cost[x, y] += 4.0
                if isinstance(o, objects.Skeleton):  # its arrows fly along rows and columns
                    cost[max(x - 5, 0): x + 6, y] += 2.0
                    cost[x, max(y - 5, 0): y + 6] += 2.0
            elif isinstance(o, objects.Cow):
                cost[x, y] += 3.0
        if self._safe:
            cost[self._zombie_zone(s)] = INF
        self._cost_key, self._cost = (self._t, self._safe), cost.ravel().tolist()
        return self._cost

    def _interact(self, s: _Snap, key: tuple, target: np.ndarray, action: int):
        """Walk next to a cell of `target`, face it, and emit `action`."""
        order = [s.facing] + [d for d in _DIRS if d != s.facing]
        for d in order:
            tx, ty = s.x + d[0], s.y + d[1]
            if s.inside(tx, ty) and target[tx, ty]:
                self._plan = None
                return action if d == s.facing else self._face(s, d)
        if not target.any():
            return None
        a = self._navigate(s, key, _dilate4(target))
        return None if a == _HERE else a

    def _face(self, s: _Snap, d: tuple):
        tx, ty = s.x + d[0], s.y + d[1]
        if s.mat[tx, ty] == self._ids["lava"]:
            return None
        return _MOVE[d]  # the target cell is blocked, so this only turns

    def _navigate(self, s: _Snap, key: tuple, goal: np.ndarray, limit: float = INF):
        """Next action along a cached path to any cell of `goal`; `_HERE` if on one."""
        if goal[s.x, s.y]:
            return _HERE
        key = key + (self._safe,)
        p = self._plan
        if p is not None and p.key == key and self._t - p.born < _PLAN_AGE \
                and goal.flat[p.path[-1]]:
            a = self._advance(s, p)
            if a is not None:
                return a
        if self._cooldown.get(key, -1) > self._t:
            return None
        self.replans += 1
        path = _dijkstra(self._costmap(s), s.u, goal.ravel().tolist(),
                         _neighbours(s.W, s.H), limit)
        if path is None:
            self._cooldown[key] = self._t + _COOLDOWN
            self._plan = None
            return None
        self._plan = _Plan(key, path, 0, self._t)
        a = self._advance(s, self._plan)
        if a is None:
            self._cooldown[key] = self._t + 3
            self._plan = None
        return a

    def _advance(self, s: _Snap, p: _Plan):
        i = p.i
        if p.path[i] != s.u:
            if i + 1 < len(p.path) and p.path[i + 1] == s.u:
                i += 1
            else:
                return None
        p.i = i
        if i + 1 >= len(p.path):
            return None
        return self._enter(s, p.path[i + 1])

    def _enter(self, s: _Snap, v: int):
        """One action of entering neighbouring cell v: move, or turn + mine/attack/bridge."""
        vx, vy = divmod(v, s.H)
        d = (vx - s.x, vy - s.y)
        if abs(d[0]) + abs(d[1]) != 1:
            return None
        ids, m = self._ids, s.mat[vx, vy]
        if m == ids["lava"]:
            return None
        obj = s.obj_at(vx, vy)
        facing = s.facing == d
        if obj is not None:
            if isinstance(obj, (objects.Zombie, objects.Skeleton, objects.Cow)):
                return DO if facing else _MOVE[d]
            if isinstance(obj, objects.Arrow):
                return NOOP
            return None  # plant or unknown: impassable
        if m in self._walk_ids:
            return _MOVE[d]
        name = self._world._mat_names[m]
        if name in _COLLECT and self._can_collect(s, name):
            return DO if facing else _MOVE[d]
        if name == "water" and s.inv["stone"] > 0:
            return _A["place_stone"] if facing else _MOVE[d]
        return None

    # ----------------------------------------------------------------- free play

    def _wander_goal(self, s: _Snap):
        """Walk to random reachable cells nearby, idling a little on arrival; keeps out of
        the zombie zone (nothing calls for going there)."""
        self._safe = True
        if self._wander is None or self._wander[1] < self._t:
            r = self._rng.randint(0, 10**9)
            dx, dy = (r % 25) - 12, (r // 25 % 25) - 12
            tx, ty = min(max(s.x + dx, 0), s.W - 1), min(max(s.y + dy, 0), s.H - 1)
            self._wander = ((tx, ty), self._t + 60)
        (tx, ty), _ = self._wander
        goal = np.zeros(s.mat.shape, bool)
        goal[tx, ty] = True
        a = self._navigate(s, ("wander", tx, ty), goal, limit=60)
        if a is None or a == _HERE:
            self._wander = None
            return NOOP
        return a
