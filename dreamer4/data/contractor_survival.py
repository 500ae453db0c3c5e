"""The contractor's survival: fights, arrows, drink and food, and resting sealed in a pocket.

Priority 1 and 2 of the policy in `dreamer4.data.contractor`; the night routine and the shelter
script are described there.
"""

from __future__ import annotations

import numpy as np
from crafter import objects

from dreamer4.data.contractor_world import (
    _A, NOOP, DO, SLEEP, _DIRS, _MOVE, _HERE, _Snap, _neighbours,
)


class Survival:
    """Fights, arrow dodging, survival needs and sheltering for `Contractor`.

    A mixin: it reads and writes the contractor's state, set in `Contractor.reset`."""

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
