"""The contractor's navigation: cost maps, cached Dijkstra paths, facing, and free-play wandering.

Path costs and plan caching are described in `dreamer4.data.contractor`.
"""

from __future__ import annotations

import numpy as np
from crafter import objects

from dreamer4.data.contractor_world import (
    _A, NOOP, DO, _DIRS, _MOVE, INF, _HERE, _COLLECT, _PLAN_AGE, _COOLDOWN, _Plan, _Snap, _dilate4,
    _neighbours, _dijkstra,
)


class Navigation:
    """Paths, facing and wandering for `Contractor`.

    A mixin: it reads and writes the contractor's state, set in `Contractor.reset`."""

    def _free(self, s: _Snap, x: int, y: int) -> bool:
        return s.inside(x, y) and s.mat[x, y] in self._walk_ids and s.obj_at(x, y) is None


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
