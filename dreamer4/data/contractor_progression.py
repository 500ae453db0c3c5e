"""The contractor's progression: the milestone ladder, batched gathering, stations and crafts.

Priority 3 of the policy in `dreamer4.data.contractor`.
"""

from __future__ import annotations

import numpy as np
from crafter import constants

from dreamer4.data.contractor_world import (
    _A, DO, _DIRS, _MOVE, _HERE, ACHIEVEMENT, _COLLECT, _SOURCE, _PLACE_MILESTONE, _STATION_REACH, _Snap,
    _dilate8,
)


class Progression:
    """The milestone ladder: gathering, stations, crafting for `Contractor`.

    A mixin: it reads and writes the contractor's state, set in `Contractor.reset`."""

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
