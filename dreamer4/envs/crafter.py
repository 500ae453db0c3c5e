"""Deterministic Crafter with two visual domains (DESIGN.md §5).

`CrafterEnv` subclasses `crafter.Env` (1.8.3) and keeps its mechanics, action set (17 discrete
actions), reward and `info` keys; it adds `info['events']` (achievements whose count rose this
step, in Crafter's achievement order) and `info['domain']`, and exposes `world` / `player` for
the scripted contractor, which plans over internal state.

Determinism. Stock Crafter with a fixed seed is not reproducible:
  (a) `World._chunks` maps a chunk to a Python `set` of objects. Objects hash by `id()`, so the
      set's iteration order follows memory addresses; `Env._balance_object` lists a chunk's
      creatures from that set and despawns `creatures[random.randint(n)]`, so *which* cow or
      zombie disappears differs between processes (and between two envs in one process).
      Fix: `_DeterministicWorld` stores chunk members in an insertion-ordered set (dict keys).
  (b) `LocalView._noise` (night-time grain) draws from `world.random`, the simulation's RNG, so
      rendering an extra frame changes the future of the game. Fix: the grain of the frame
      shown after step t draws from its own `RandomState([world_seed, t])`; rendering is a
      pure function of (state, seed, step) and never touches the world RNG.
`World.nearby` also returns an id()-ordered set (unused for ordering by Crafter; ours returns
creation order for planners). Everything else iterates lists or insertion-ordered dicts. No
fix patches a crafter global: all live in subclasses used only by `CrafterEnv` instances.

Seeds. `world_seed(seed) = hash((seed, 1)) % (2**31 - 1)` is Crafter's own formula for the
first episode of `crafter.Env(seed=seed)` (a hash of an int tuple, which PYTHONHASHSEED does not
salt), so the overworld of `CrafterEnv(s)` is the world stock Crafter generates for seed `s`.
`reset()` always regenerates the world of the current seed (one env seed = one episode world);
`reset(seed=s)` switches to another world.

Domains. `overworld` = stock textures and world generation. `nether` = every texture recoloured
procedurally at load time (`NETHER_PALETTE`, no binary assets) and, with `worldgen_shift`, world
generation shifted toward stone, lava and tunnels (`NETHER_WORLDGEN`: more mountain area, lava
lakes, less water and grassland, denser trees so wood stays reachable, at least 3 diamonds).
Actions, recipes and creature rules are untouched. With `worldgen_shift=False` a nether env
simulates exactly the overworld of the same seed; only the pixels differ.

Speed. Rendering dominates a stock step (~65%). `_FastLocalView` draws the terrain by one
gather from a per-size texture atlas and only the objects inside the view, and `_CachedItemView`
memoizes the inventory strip; both are byte-identical to Crafter's views (tested). `step` is
stock's, line for line, with the per-object distance test in Python ints (tested against stock
`crafter.Env.step`). A step costs ~0.4-0.6x a stock one. World generation (~1 s, pure-Python
OpenSimplex) is unchanged: `generate_world` is a parameterized copy of
`crafter.worldgen.generate_world` that reproduces it exactly with `OVERWORLD_WORLDGEN` (tested).

Array layout: Crafter draws in (X, Y, C) and transposes to (H, W, C) at the end of `render`.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
import pathlib
import time
from collections import defaultdict
from dataclasses import dataclass

import crafter
import imageio.v3 as imageio
import numpy as np
import opensimplex
from crafter import constants, engine, objects

DOMAINS = ("overworld", "nether")
AREA = (64, 64)  # world size in cells (Crafter's default)
VIEW = (9, 9)  # local view 9x7 cells plus a 9x2 inventory strip (Crafter's default)
ACTION_NAMES: tuple[str, ...] = tuple(constants.actions)
ACHIEVEMENTS: tuple[str, ...] = tuple(constants.achievements)
MATERIALS: tuple[str, ...] = tuple(constants.materials)
INVENTORY_ITEMS: tuple[str, ...] = tuple(constants.items)


def world_seed(seed: int) -> int:
    """World RNG seed of env seed `seed`: Crafter's first-episode formula (see module doc)."""
    return hash((int(seed), 1)) % (2**31 - 1)


# --------------------------------------------------------------------------- determinism


class _OrderedSet(dict):
    """Insertion-ordered set of objects (dict keys); the parts of `set` that Crafter uses."""

    def add(self, item):
        self[item] = None

    def remove(self, item):
        del self[item]


class _DeterministicWorld(engine.World):
    """`engine.World` whose chunk memberships iterate in insertion order, not `id()` order."""

    def reset(self, seed=None):
        super().reset(seed)
        self._chunks = defaultdict(_OrderedSet)

    def nearby(self, pos, distance):
        # Stock returns the objects as an id()-ordered set; return them in creation order.
        (x, y), d = pos, distance
        ids = set(self._mat_map[x - d : x + d + 1, y - d : y + d + 1].flatten().tolist())
        materials = tuple(self._mat_names[i] for i in sorted(ids))
        indices = self._obj_map[x - d : x + d + 1, y - d : y + d + 1].flatten().tolist()
        objs = _OrderedSet.fromkeys(self._objects[i] for i in sorted(indices) if i > 0)
        return materials, objs


# --------------------------------------------------------------------------- world generation


@dataclass(frozen=True)
class WorldgenParams:
    """Thresholds of Crafter's world generation (`crafter/worldgen.py`), named.

    A cell is decided in this order: start clearing (grass) → mountain (cave, tunnels, coal,
    iron, diamond, lava, stone) → sand → water (or a lava lake) → grassland (tree or grass).
    `*_draw` fields are thresholds on a uniform draw (`uniform() > x`); they are stored as the
    literals Crafter uses so the overworld reproduces stock worlds bit for bit.
    """

    water_offset: float = 0.1  # added to the water noise; lower → less water and sand
    mountain: float = 0.15  # mountain zone where mountain noise exceeds this
    cave_mountain: float = 0.3  # caves only deep inside mountains
    cave_noise: float = 0.15
    tunnel_noise: float = 0.4  # horizontal/vertical tunnels (skeleton spawns)
    coal_draw: float = 0.85
    iron_noise: float = 0.4
    iron_draw: float = 0.75
    diamond_mountain: float = 0.18
    diamond_draw: float = 0.994
    lava_mountain: float = 0.3
    lava_noise: float = 0.35
    sand_low: float = 0.25
    sand_high: float = 0.35
    water: float = 0.3
    lava_lake_noise: float | None = None  # water cells become lava where noise exceeds this
    tree_draw: float = 0.8
    min_diamonds: int = 0  # top up with diamonds in random stone cells (0: stock, no draws)


OVERWORLD_WORLDGEN = WorldgenParams()
NETHER_WORLDGEN = WorldgenParams(
    water_offset=-0.05,  # fewer lakes
    mountain=0.0,  # mountains reach closer to the start clearing
    tunnel_noise=0.35,
    lava_mountain=0.15,
    lava_noise=0.2,
    sand_low=0.15,  # keep a sand ("soul sand") rim around the remaining water
    sand_high=0.25,
    water=0.2,
    diamond_mountain=0.08,  # diamonds compete with the extra coal/iron/tunnels: widen their band
    lava_lake_noise=0.3,
    tree_draw=0.6,  # less grassland, so denser trees keep wood within reach
    min_diamonds=3,  # 1 in 8 shifted worlds had none; a diamond run must stay possible
)


def generate_world(world, player, params: WorldgenParams = OVERWORLD_WORLDGEN) -> None:
    """Fill `world` around `player`; a parameterized copy of `crafter.worldgen.generate_world`.

    The order of RNG draws is Crafter's (draws happen only in the branches that need them), so
    `OVERWORLD_WORLDGEN` yields exactly the stock world for the same world RNG state.
    """
    simplex = opensimplex.OpenSimplex(seed=world.random.randint(0, 2**31 - 1))
    tunnels = np.zeros(world.area, bool)
    for x in range(world.area[0]):
        for y in range(world.area[1]):
            _set_material(world, (x, y), player, tunnels, simplex, params)
    _top_up_diamonds(world, player, params.min_diamonds)
    for x in range(world.area[0]):
        for y in range(world.area[1]):
            _set_object(world, (x, y), player, tunnels)


def _set_material(world, pos, player, tunnels, simplex, p: WorldgenParams):
    x, y = pos
    noise = functools.partial(_simplex, simplex)
    uniform = world.random.uniform
    start = 4 - np.sqrt((x - player.pos[0]) ** 2 + (y - player.pos[1]) ** 2)
    start += 2 * noise(x, y, 8, 3)
    start = 1 / (1 + np.exp(-start))
    water = noise(x, y, 3, {15: 1, 5: 0.15}, False) + p.water_offset
    water -= 2 * start
    mountain = noise(x, y, 0, {15: 1, 5: 0.3})
    mountain -= 4 * start + 0.3 * water
    if start > 0.5:
        world[x, y] = "grass"
    elif mountain > p.mountain:
        if noise(x, y, 6, 7) > p.cave_noise and mountain > p.cave_mountain:  # cave
            world[x, y] = "path"
        elif noise(2 * x, y / 5, 7, 3) > p.tunnel_noise:  # horizontal tunnel
            world[x, y] = "path"
            tunnels[x, y] = True
        elif noise(x / 5, 2 * y, 7, 3) > p.tunnel_noise:  # vertical tunnel
            world[x, y] = "path"
            tunnels[x, y] = True
        elif noise(x, y, 1, 8) > 0 and uniform() > p.coal_draw:
            world[x, y] = "coal"
        elif noise(x, y, 2, 6) > p.iron_noise and uniform() > p.iron_draw:
            world[x, y] = "iron"
        elif mountain > p.diamond_mountain and uniform() > p.diamond_draw:
            world[x, y] = "diamond"
        elif mountain > p.lava_mountain and noise(x, y, 6, 5) > p.lava_noise:
            world[x, y] = "lava"
        else:
            world[x, y] = "stone"
    elif p.sand_low < water <= p.sand_high and noise(x, y, 4, 9) > -0.2:
        world[x, y] = "sand"
    elif p.water < water:
        # z = 9 is a noise plane stock Crafter never samples.
        lava = p.lava_lake_noise is not None and noise(x, y, 9, 6) > p.lava_lake_noise
        world[x, y] = "lava" if lava else "water"
    else:  # grassland
        if noise(x, y, 5, 7) > 0 and uniform() > p.tree_draw:
            world[x, y] = "tree"
        else:
            world[x, y] = "grass"


def _top_up_diamonds(world, player, minimum):
    missing = minimum - int(world.count("diamond"))
    if missing <= 0:
        return
    cells = np.argwhere(world.mask(0, world.area[0], 0, world.area[1], "stone"))  # (x, y) order
    cells = cells[np.abs(cells - player.pos).sum(1) > 8]  # not at the spawn
    for i in world.random.choice(len(cells), min(missing, len(cells)), replace=False):
        world[cells[i]] = "diamond"


def _set_object(world, pos, player, tunnels):
    x, y = pos
    uniform = world.random.uniform
    dist = np.sqrt((x - player.pos[0]) ** 2 + (y - player.pos[1]) ** 2)
    material, _ = world[x, y]
    if material not in constants.walkable:
        pass
    elif dist > 3 and material == "grass" and uniform() > 0.985:
        world.add(objects.Cow(world, (x, y)))
    elif dist > 10 and uniform() > 0.993:
        world.add(objects.Zombie(world, (x, y), player))
    elif material == "path" and tunnels[x, y] and uniform() > 0.95:
        world.add(objects.Skeleton(world, (x, y), player))


def _simplex(simplex, x, y, z, sizes, normalize=True):
    if not isinstance(sizes, dict):
        sizes = {sizes: 1}
    value = 0
    for size, weight in sizes.items():
        value += weight * simplex.noise3(x / size, y / size, z)
    if normalize:
        value /= sum(sizes.values())
    return value


# --------------------------------------------------------------------------- textures


@dataclass(frozen=True)
class Recolour:
    """One texture's nether recolouring, applied in HSV then as a tint.

    hue: absolute target hue in degrees (None keeps the pixel's hue); sat/val scale saturation
    and value; tint blends the result toward an RGB colour by `tint_amount`; `grey_only`
    recolours only low-saturation pixels (the stone around ore speckles).
    """

    hue: float | None = None
    sat: float = 1.0
    val: float = 1.0
    tint: tuple[int, int, int] = (0, 0, 0)
    tint_amount: float = 0.0
    grey_only: bool = False


_BLACKSTONE = Recolour(val=0.45, tint=(60, 20, 50), tint_amount=0.25)
_CRIMSON_WOOD = Recolour(hue=340, sat=1.1, val=0.85)
_WARPED = Recolour(hue=175, sat=1.0, val=0.9)  # teal "warped" vegetation
_HEAT = Recolour(tint=(150, 20, 0), tint_amount=0.3)  # creatures, player, icons: red light

# Every Crafter texture name gets an entry (test-checked); tools recolour their wood/stone.
NETHER_PALETTE: dict[str, Recolour] = {
    "grass": Recolour(hue=355, sat=0.8, val=0.7),  # netherrack
    "sand": Recolour(hue=25, sat=0.6, val=0.4),  # soul sand
    "path": Recolour(hue=35, sat=0.15, val=0.95),  # ash floor, lighter than blackstone
    "stone": _BLACKSTONE,
    "coal": dataclasses.replace(_BLACKSTONE, val=0.7, grey_only=True),  # black specks show
    "iron": dataclasses.replace(_BLACKSTONE, grey_only=True),
    "diamond": dataclasses.replace(_BLACKSTONE, grey_only=True),
    "water": Recolour(hue=285, sat=0.8, val=0.8),  # violet fluid, unlike lava
    "lava": Recolour(hue=45, sat=1.0, val=1.0),  # brighter, yellower than stock
    "tree": _WARPED,
    "sapling": _WARPED,
    "plant": _WARPED,
    "plant-young": _WARPED,
    "plant-ripe": Recolour(hue=175, sat=1.0, val=0.9, tint=(255, 200, 0), tint_amount=0.15),
    "leaves": _WARPED,
    "log": _CRIMSON_WOOD,
    "wood": _CRIMSON_WOOD,
    "table": _CRIMSON_WOOD,
    "fence": _CRIMSON_WOOD,
    "furnace": Recolour(val=0.6, tint=(60, 20, 40), tint_amount=0.2),
    "wood_pickaxe": _CRIMSON_WOOD,
    "wood_sword": _CRIMSON_WOOD,
    "stone_pickaxe": Recolour(hue=340, sat=1.1, val=0.7),
    "stone_sword": Recolour(hue=340, sat=1.1, val=0.7),
    "iron_pickaxe": Recolour(tint=(255, 160, 60), tint_amount=0.3),  # gold-ish sheen
    "iron_sword": Recolour(tint=(255, 160, 60), tint_amount=0.3),
    "cow": Recolour(hue=15, sat=1.2, val=0.9),  # hoglin-brown
    "zombie": Recolour(hue=330, sat=0.9, val=1.1),  # pink, piglin-like
    "skeleton": Recolour(sat=0.0, val=0.35),  # wither skeleton
    **{f"arrow-{d}": Recolour(val=0.5) for d in ("left", "right", "up", "down")},
    **{f"player{s}": _HEAT for s in ("", "-left", "-right", "-up", "-down", "-sleep")},
    **{name: _HEAT for name in ("health", "food", "drink", "energy", "unknown")},
    **{name: _HEAT for name in ("debug", "debug-2", "debug-3")},
    **{str(i): Recolour(tint=(255, 120, 80), tint_amount=0.3) for i in range(1, 10)},
}


def _recolour(image: np.ndarray, r: Recolour) -> np.ndarray:
    """Apply `r` to an (X, Y, 3|4) uint8 texture; alpha is kept."""
    rgb = image[..., :3].astype(np.float64) / 255
    hsv = np.array([colorsys.rgb_to_hsv(*px) for px in rgb.reshape(-1, 3)]).reshape(rgb.shape)
    sel = hsv[..., 1] < 0.25 if r.grey_only else np.ones(hsv.shape[:2], bool)
    out = hsv.copy()
    if r.hue is not None:
        out[..., 0] = r.hue / 360
    out[..., 1] = np.clip(out[..., 1] * r.sat, 0, 1)
    out[..., 2] = np.clip(out[..., 2] * r.val, 0, 1)
    new = np.array([colorsys.hsv_to_rgb(*px) for px in out.reshape(-1, 3)]).reshape(rgb.shape)
    new = (1 - r.tint_amount) * new + r.tint_amount * np.array(r.tint) / 255
    rgb = np.where(sel[..., None], new, rgb)
    result = image.copy()
    result[..., :3] = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return result


@functools.lru_cache(maxsize=None)
def _originals(domain: str) -> dict[str, np.ndarray]:
    """Crafter's textures in (X, Y, C) layout, recoloured for `domain`; cached, read-only."""
    out = {}
    for path in sorted((pathlib.Path(crafter.__file__).parent / "assets").glob("*.png")):
        image = imageio.imread(path.read_bytes()).transpose(1, 0, 2)  # as engine.Textures
        if domain == "nether":
            if path.stem not in NETHER_PALETTE:
                raise KeyError(f"texture {path.stem!r} has no NETHER_PALETTE entry")
            image = _recolour(image, NETHER_PALETTE[path.stem])
        image.setflags(write=False)
        out[path.stem] = image
    return out


class _Textures(engine.Textures):
    """`engine.Textures` over pre-loaded (possibly recoloured) originals."""

    def __init__(self, originals: dict[str, np.ndarray]):
        self._originals = originals
        self._textures = {(name, image.shape[:2]): image for name, image in originals.items()}


# --------------------------------------------------------------------------- rendering


class _FastLocalView(engine.LocalView):
    """`engine.LocalView`, byte-identical, with vectorized terrain and a separate noise RNG."""

    def __init__(self, world, textures, grid):
        super().__init__(world, textures, grid)
        self.noise_seed: list[int] = [0, 0]  # set by CrafterEnv.render before each frame
        self._atlases: dict = {}

    def _atlas(self, unit) -> np.ndarray:
        # (M + 1, ux, uy, 3): one tile per material id (id 0 = None → 'unknown'), then the
        # grey (127) Crafter leaves outside the world.
        key = (tuple(unit), len(self._world._mat_names))
        if key not in self._atlases:
            names = [self._world._mat_names[i] for i in range(len(self._world._mat_names))]
            tiles = [self._textures.get(n, unit)[..., :3] for n in names]
            tiles.append(np.full(tuple(unit) + (3,), 127, np.uint8))
            self._atlases[key] = np.stack(tiles)
        return self._atlases[key]

    def __call__(self, player, unit):
        self._unit = unit = np.array(unit)
        self._center = np.array(player.pos)
        (gx, gy), (ux, uy) = self._grid, unit
        x0, y0 = self._center - self._offset
        atlas = self._atlas(unit)
        ids = np.full((gx, gy), len(atlas) - 1, np.int64)
        ax, ay = self._area
        cx0, cx1, cy0, cy1 = max(x0, 0), min(x0 + gx, ax), max(y0, 0), min(y0 + gy, ay)
        if cx0 < cx1 and cy0 < cy1:
            ids[cx0 - x0 : cx1 - x0, cy0 - y0 : cy1 - y0] = self._world._mat_map[cx0:cx1, cy0:cy1]
            indices = self._world._obj_map[cx0:cx1, cy0:cy1]
            indices = np.sort(indices[indices > 0])
        else:
            indices = []
        # (gx, gy, ux, uy, 3) → (gx·ux, gy·uy, 3)
        canvas = atlas[ids].transpose(0, 2, 1, 3, 4).reshape(gx * ux, gy * uy, 3)
        for index in indices:  # creation order, as stock's loop over world.objects
            obj = self._world._objects[index]
            pos = obj.pos - self._center + self._offset
            engine._draw_alpha(canvas, pos * unit, self._textures.get(obj.texture, unit))
        canvas = self._light(canvas, self._world.daylight)
        if player.sleeping:
            canvas = self._sleep(canvas)
        return canvas

    def _noise(self, canvas, amount, stddev):
        # Stock draws from world.random (the simulation RNG); see module doc, fix (b).
        noise = np.random.RandomState(self.noise_seed).uniform(32, 127, canvas.shape[:2])
        mask = amount * self._vignette(canvas.shape, stddev)[..., None]
        return (1 - mask) * canvas + mask * noise[..., None]


class _CachedItemView(engine.ItemView):
    """`engine.ItemView` memoized on (inventory, unit); the strip changes rarely."""

    def __init__(self, textures, grid):
        super().__init__(textures, grid)
        self._cache: dict = {}

    def __call__(self, inventory, unit):
        key = (tuple(inventory.values()), tuple(np.array(unit).tolist()))
        if key not in self._cache:
            if len(self._cache) > 4096:
                self._cache.clear()
            self._cache[key] = super().__call__(inventory, unit)
        return self._cache[key]


# --------------------------------------------------------------------------- environment


class CrafterEnv(crafter.Env):
    """Deterministic Crafter; (seed, domain, worldgen_shift, actions) → identical frames/infos."""

    def __init__(self, seed: int, domain: str = "overworld", worldgen_shift: bool = True,
                 size: int = 64, length: int = 10000):
        if domain not in DOMAINS:
            raise ValueError(f"unknown domain {domain!r}; valid domains: {', '.join(DOMAINS)}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an int, got {seed!r}")
        if isinstance(size, bool) or not isinstance(size, int) or size < VIEW[0]:
            raise ValueError(f"size must be an int ≥ {VIEW[0]} pixels, got {size!r}")
        if isinstance(length, bool) or not isinstance(length, int) or length < 1:
            raise ValueError(f"length must be a positive int, got {length!r}")
        super().__init__(area=AREA, view=VIEW, size=(size, size), reward=True,
                         length=length, seed=int(seed))
        self._domain = domain
        self._worldgen = NETHER_WORLDGEN if domain == "nether" and worldgen_shift else (
            OVERWORLD_WORLDGEN)
        # Replace stock's world, textures and views (built by super().__init__) by ours; the
        # views hold references to the world and textures, so all are rebuilt together.
        self._world = _DeterministicWorld(AREA, constants.materials, (12, 12))
        self._textures = _Textures(_originals(domain))
        item_rows = int(np.ceil(len(constants.items) / VIEW[0]))
        self._local_view = _FastLocalView(
            self._world, self._textures, [VIEW[0], VIEW[1] - item_rows])
        self._item_view = _CachedItemView(self._textures, [VIEW[0], item_rows])
        self._sem_view = engine.SemanticView(self._world, [
            objects.Player, objects.Cow, objects.Zombie,
            objects.Skeleton, objects.Arrow, objects.Plant])

    @classmethod
    def from_config(cls, env_cfg, seed: int) -> "CrafterEnv":
        """Build from `dreamer4.config.EnvConfig`."""
        return cls(seed, domain=env_cfg.domain, worldgen_shift=env_cfg.worldgen_shift,
                   size=env_cfg.size, length=env_cfg.length)

    # ----------------------------------------------------------------- public state

    @property
    def world(self) -> engine.World:
        return self._world

    @property
    def player(self) -> objects.Player:
        return self._player

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def domain(self) -> str:
        return self._domain

    @property
    def num_actions(self) -> int:
        return len(ACTION_NAMES)

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def step_count(self) -> int:
        return self._step

    # ----------------------------------------------------------------- episode

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Regenerate the world of `seed` (default: the current seed); return the first frame."""
        if seed is not None:
            self._seed = int(seed)
        center = (AREA[0] // 2, AREA[1] // 2)
        self._episode += 1
        self._step = 0
        self._world_seed = world_seed(self._seed)
        self._world.reset(seed=self._world_seed)
        self._update_time()
        self._player = objects.Player(self._world, center)
        self._last_health = self._player.health
        self._world.add(self._player)
        self._unlocked = set()
        generate_world(self._world, self._player, self._worldgen)
        return self._obs()

    def step(self, action: int):
        """Crafter's step; `info` adds `events` (achievements fired now) and `domain`."""
        if self._player is None:
            raise RuntimeError("call reset() before step()")
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise TypeError(f"action must be an int in [0, {self.num_actions - 1}], "
                            f"got {action!r}")
        if not 0 <= action < self.num_actions:
            raise ValueError(f"action {action} out of range: valid actions are 0..."
                             f"{self.num_actions - 1} ({', '.join(ACTION_NAMES)})")
        # Stock `crafter.Env.step`, line for line, except the distance test (Python ints instead
        # of a numpy reduction per object: same values, ~15% of a step saved) and the events.
        player = self._player
        before = player.achievements.copy()
        health, recover = player.health, player._recover
        self._step += 1
        self._update_time()
        player.action = constants.actions[action]
        reach = 2 * max(self._view)
        for obj in self._world.objects:
            (px, py), (ox, oy) = player.pos.tolist(), obj.pos.tolist()
            if abs(ox - px) + abs(oy - py) < reach:
                obj.update()
        if self._step % 10 == 0:
            for chunk, objs in self._world.chunks.items():
                self._balance_chunk(chunk, objs)
        obs = self._obs()
        reward = (player.health - self._last_health) / 10
        self._last_health = player.health
        unlocked = {name for name, count in player.achievements.items()
                    if count > 0 and name not in self._unlocked}
        if unlocked:
            self._unlocked |= unlocked
            reward += 1.0
        dead = player.health <= 0
        over = self._length and self._step >= self._length
        done = dead or over
        info = {
            "inventory": player.inventory.copy(),
            "achievements": player.achievements.copy(),
            "discount": 1 - float(dead),
            "semantic": self._sem_view(),
            "player_pos": player.pos.copy(),  # stock hands out the live array
            "reward": reward,
            "events": [k for k in ACHIEVEMENTS if player.achievements[k] > before[k]],
            "domain": self._domain,
            "health_lost": health_lost(player, health, recover),
        }
        return obs, reward, done, info

    def render(self, size=None) -> np.ndarray:
        """Frame of the current state, (size, size, 3) uint8; `size` defaults to the env's.

        Stock `crafter.Env.render` with two changes: `size` may be an int or a pair, and the
        night grain is seeded by (world seed, step) (fix (b)).
        """
        size = self._size if size is None else np.array(
            size if hasattr(size, "__len__") else (size, size))
        self._local_view.noise_seed = [self._world_seed, self._step]
        unit = size // self._view
        canvas = np.zeros(tuple(size) + (3,), np.uint8)
        local_view = self._local_view(self._player, unit)
        item_view = self._item_view(self._player.inventory, unit)
        view = np.concatenate([local_view, item_view], 1)
        border = (size - (size // self._view) * self._view) // 2
        (x, y), (w, h) = border, view.shape[:2]
        canvas[x : x + w, y : y + h] = view
        return canvas.transpose((1, 0, 2))


# --------------------------------------------------------------------------- measurements

HEALTH_SOURCES = ("lava", "creatures", "needs")
NEEDS = ("food", "drink", "energy")


def health_lost(player: objects.Player, health: int, recover: float) -> dict[str, int]:
    """Health points lost in the step just taken, by source, from the player's state before it
    (`health`, `recover`) and after: `lava` (stepping in sets health to 0), `needs` (food, drink or
    energy at 0: Crafter's `_degen_or_regen_health` takes 1 point when its recover counter falls below
    −15 and resets it), `creatures` (the rest: a zombie's 2, or 7 on a sleeper, or an arrow's 2)."""
    now = player.health
    if now == 0 and health > 0 and player.world[player.pos][0] == "lava":
        return {"lava": health, "creatures": 0, "needs": 0}
    inv = player.inventory
    deprived = not (inv["food"] > 0 and inv["drink"] > 0 and (inv["energy"] > 0 or player.sleeping))
    # While deprived the counter only falls, so back at 0 from below means it fired; not deprived,
    # a reset from above means +1 (unless health was already at its maximum).
    fired = player._recover == 0 and recover != 0
    needs = int(deprived and fired and recover < 0)
    regen = int(not deprived and fired and recover > 0 and health < constants.items["health"]["max"])
    creatures = max(0, health + regen - needs - now)
    return {"lava": 0, "creatures": creatures, "needs": min(needs, health)}



def material_counts(seed: int, domain: str = "overworld", worldgen_shift: bool = True) -> dict:
    """Cells per material and creatures per kind in the freshly generated world of `seed`."""
    env = CrafterEnv(seed, domain=domain, worldgen_shift=worldgen_shift)
    env.reset()
    counts = {m: int(env.world.count(m)) for m in MATERIALS}
    for obj in env.world.objects:
        counts[type(obj).__name__.lower()] = counts.get(type(obj).__name__.lower(), 0) + 1
    return counts


def steps_per_second(make_env, steps: int, seed: int = 0) -> float:
    """Env steps per second (after reset) under a fixed uniform-random action sequence."""
    env = make_env()
    env.reset()
    acts = np.random.RandomState(seed).randint(0, len(ACTION_NAMES), size=steps).tolist()
    start = time.perf_counter()
    for a in acts:
        env.step(a)
    return steps / (time.perf_counter() - start)


def main(argv=None) -> None:
    """`python -m dreamer4.envs.crafter counts|bench`: the numbers quoted in docs/tasks.md."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m dreamer4.envs.crafter")
    parser.add_argument("what", choices=("counts", "bench"))
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--reps", type=int, default=5)
    args = parser.parse_args(argv)
    if args.what == "counts":
        for domain in DOMAINS:
            rows = [material_counts(s, domain) for s in range(args.seeds)]
            keys = list(dict.fromkeys(k for r in rows for k in r))
            print(f"{domain} (seeds 0..{args.seeds - 1}): key mean min max")
            for k in keys:
                v = [r.get(k, 0) for r in rows]
                print(f"  {k:9s} {np.mean(v):7.1f} {min(v):5d} {max(v):5d}")
        return
    makers = {
        "stock crafter.Env": lambda: crafter.Env(seed=0),
        "CrafterEnv overworld": lambda: CrafterEnv(0),
        "CrafterEnv nether": lambda: CrafterEnv(0, domain="nether"),
    }
    rates = {k: [] for k in makers}
    for rep in range(args.reps):  # interleaved, so load changes hit all three alike
        for name, make in makers.items():
            rates[name].append(steps_per_second(make, args.steps, seed=rep))
    base = np.median(rates["stock crafter.Env"])
    for name, r in rates.items():
        print(f"{name:22s} median {np.median(r):7.0f} steps/s  ({np.median(r) / base:.2f}x stock)")
    start = time.perf_counter()
    for s in range(3):
        CrafterEnv(s).reset()
    print(f"reset (world generation): {(time.perf_counter() - start) / 3:.2f} s")


if __name__ == "__main__":
    main()
