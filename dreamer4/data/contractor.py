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

import numpy as np
from crafter import constants

from dreamer4.config import ContractorConfig
from dreamer4.errors import ConfigError
from dreamer4.data.contractor_world import (
    ACHIEVEMENT, ACTIONS, NOOP, DO, _DIRS, _MOVE, _MOVE_DIR, _NOISE_ACTIONS, _HERE, MILESTONES, _COLLECT, _PLACE_MILESTONE,
    _MAKE_MILESTONE, _COOLDOWN, NIGHT, _Plan, _Snap,
)
from dreamer4.data.contractor_navigation import Navigation
from dreamer4.data.contractor_progression import Progression
from dreamer4.data.contractor_survival import Survival

__all__ = ["ACHIEVEMENT", "ACTIONS", "MILESTONES", "Contractor", "check_config"]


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


class Contractor(Survival, Progression, Navigation):
    """Planning demonstrator over Crafter's internal state; see the module docstring. The top level
    (bookkeeping, priorities, safety filter, exploration) is here; the behaviours are mixins."""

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
        self._night = light < NIGHT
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
