"""Deterministic Crafter: stock equivalence, determinism (in and across processes), domains.

References: stock `crafter.Env` (world generation, step logic, views) where our code is meant
to equal it; a second env / a second process where it is meant to equal itself. Worlds are
generated once per (seed, domain, shift) and deep-copied, since generation costs ~1 s.
"""

import copy
import functools
import hashlib
import os
import subprocess
import sys

import crafter
import numpy as np
import pytest
from crafter import engine, objects

from dreamer4.config import EnvConfig
from dreamer4.envs.crafter import (
    ACHIEVEMENTS,
    ACTION_NAMES,
    MATERIALS,
    NETHER_PALETTE,
    CrafterEnv,
    _DeterministicWorld,
    _originals,
    world_seed,
)

SEEDS = (0, 1, 2)
STEPS = 1000


@functools.lru_cache(maxsize=None)
def _generated(seed, domain="overworld", shift=True):
    env = CrafterEnv(seed, domain=domain, worldgen_shift=shift)
    first = env.reset()
    return env, first


def fresh(seed, domain="overworld", shift=True):
    """A just-reset env (deep copy of a cached one) and its first frame."""
    env, first = _generated(seed, domain, shift)
    return copy.deepcopy(env), first.copy()


def actions(seed, n=STEPS):
    return np.random.RandomState(1000 + seed).randint(0, 17, size=n)


def _update_digest(h, obs, reward, done, info):
    h.update(obs.tobytes())
    h.update(repr((reward, bool(done), info["discount"], sorted(info["inventory"].items()),
                   sorted(info["achievements"].items()), info["player_pos"].tolist(),
                   info["events"], info["domain"])).encode())
    h.update(info["semantic"].tobytes())


def trajectory_digest(seed, n=STEPS, domain="overworld"):
    env = CrafterEnv(seed, domain=domain)
    h = hashlib.sha256(env.reset().tobytes())
    for a in actions(seed, n):
        _update_digest(h, *env.step(int(a)))
    return h.hexdigest()


# --------------------------------------------------------------------------- errors / API


def test_unknown_domain_names_value_and_choices():
    with pytest.raises(ValueError, match=r"'end'.*overworld, nether"):
        CrafterEnv(0, domain="end")


def test_out_of_range_action_names_action_and_range():
    env, _ = fresh(0)
    for bad in (17, -1):
        with pytest.raises(ValueError, match=rf"action {bad} out of range.*0\.\.\.16"):
            env.step(bad)
    with pytest.raises(TypeError, match=r"1\.5"):
        env.step(1.5)
    env.step(np.int64(16))  # numpy ints are fine


def test_api_and_config():
    env, first = fresh(0)
    assert first.shape == (64, 64, 3) and first.dtype == np.uint8
    assert env.num_actions == 17 and env.action_names[5] == "do"
    assert env.world is env.player.world and env.player.pos.tolist() == [32, 32]
    obs, reward, done, info = env.step(0)
    assert {"inventory", "achievements", "discount", "semantic", "player_pos", "reward",
            "events", "domain"} <= set(info)
    cfg = EnvConfig(domain="nether", worldgen_shift=False, size=32, length=50)
    env = CrafterEnv.from_config(cfg, seed=3)
    assert (env.domain, env._worldgen.mountain, env.seed, env._length) == ("nether", 0.15, 3, 50)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_world_seed_is_crafters_first_episode_seed():
    # Pinned: a change here changes every world (and breaks stock equivalence).
    assert [world_seed(s) for s in (0, 1, 2)] == [1256191933, 535231920, 850681082]


# --------------------------------------------------------------------------- stock equivalence


@functools.lru_cache(maxsize=None)
def _stock(seed):
    env = crafter.Env(seed=seed)
    return env, env.reset()


def test_overworld_generation_equals_stock_crafter():
    env, first = fresh(0)
    stock, stock_first = copy.deepcopy(_stock(0))
    assert np.array_equal(stock._world._mat_map, env.world._mat_map)
    assert [(type(o).__name__, o.pos.tolist()) for o in stock._world.objects] == [
        (type(o).__name__, o.pos.tolist()) for o in env.world.objects]
    assert np.array_equal(stock_first, first)


def test_step_equals_stock_step_logic():
    # Stock `crafter.Env.step` run on a twin of our env (same world class and views): our
    # rewritten step must agree on everything, through the first night (steps ~150-270).
    env, _ = fresh(0)
    ref = copy.deepcopy(env)
    for t, a in enumerate(actions(0, 300)):
        obs, reward, done, info = env.step(int(a))
        ref_obs, ref_reward, ref_done, ref_info = crafter.Env.step(ref, int(a))
        assert np.array_equal(obs, ref_obs), t
        assert (reward, done) == (ref_reward, ref_done), t
        for key in ("inventory", "achievements", "discount", "reward"):
            assert info[key] == ref_info[key], (t, key)
        assert np.array_equal(info["semantic"], ref_info["semantic"]), t


class _NoiseWorld:
    """World proxy whose `random` is our render RNG, so stock views draw the same grain."""

    def __init__(self, world, random):
        self._w, self.random = world, random

    def __getitem__(self, pos):
        return self._w[pos]

    def __getattr__(self, name):
        return getattr(self._w, name)


@functools.lru_cache(maxsize=None)
def _stock_textures():
    return engine.Textures(crafter.constants.root / "assets")


def _stock_render(env):
    textures = _stock_textures()
    proxy = _NoiseWorld(env.world, np.random.RandomState([world_seed(env.seed), env.step_count]))
    stock = crafter.Env.__new__(crafter.Env)
    stock._size, stock._view, stock._player = env._size, env._view, env.player
    stock._local_view = engine.LocalView(proxy, textures, env._local_view._grid)
    stock._item_view = engine.ItemView(textures, env._item_view._grid)
    return crafter.Env.render(stock)


def test_fast_views_equal_crafter_views_day_and_night():
    env, _ = fresh(2)
    nights = 0
    for t, a in enumerate(actions(2, 400)):
        obs, *_ = env.step(int(a))
        if t % 5 == 0:
            nights += env.world.daylight < 0.5
            assert np.array_equal(obs, _stock_render(env)), t
    assert nights >= 10


# --------------------------------------------------------------------------- determinism


def test_deterministic_in_and_across_processes():
    # Another process, with its own hash seed and memory layout, runs the same trajectories.
    proc = subprocess.Popen(
        [sys.executable, __file__, "--digest", ",".join(map(str, SEEDS)), str(STEPS)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONHASHSEED": "4242"})
    digests = []
    for seed in SEEDS:
        # Two live envs stepped in lockstep; B renders extra frames, which must not matter.
        (a_env, a_first), (b_env, b_first) = fresh(seed), fresh(seed)
        assert np.array_equal(a_first, b_first)
        h = hashlib.sha256(a_first.tobytes())
        prev = dict(a_env.player.achievements)
        for t, act in enumerate(actions(seed)):
            ra = a_env.step(int(act))
            if t % 37 == 0:
                b_env.render()
                b_env.render(size=96)
            rb = b_env.step(int(act))
            assert np.array_equal(ra[0], rb[0]), (seed, t)
            assert ra[1:3] == rb[1:3], (seed, t)
            ia, ib = ra[3], rb[3]
            for key in ("inventory", "achievements", "events", "discount"):
                assert ia[key] == ib[key], (seed, t, key)
            assert np.array_equal(ia["semantic"], ib["semantic"]), (seed, t)
            assert np.array_equal(ia["player_pos"], ib["player_pos"]), (seed, t)
            # Events are exactly the achievements whose count rose this step.
            assert ia["events"] == [k for k in ACHIEVEMENTS if ia["achievements"][k] > prev[k]]
            prev = ia["achievements"]
            _update_digest(h, *ra)
        digests.append(h.hexdigest())
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0
    assert out.split() == digests


def test_copy_continues_identically():
    env, _ = fresh(0)
    for a in actions(0, 60):
        env.step(int(a))
    twin = copy.deepcopy(env)  # what a planner would use for look-ahead
    for a in actions(5, 200):
        o1, _, _, i1 = env.step(int(a))
        o2, _, _, i2 = twin.step(int(a))
        assert np.array_equal(o1, o2) and i1["inventory"] == i2["inventory"]
        assert np.array_equal(i1["semantic"], i2["semantic"])


def test_reset_regenerates_the_seed_world():
    env, first = fresh(0)
    for a in actions(0, 30):
        env.step(int(a))
    assert np.array_equal(env.reset(), first) and env.step_count == 0
    other, other_first = fresh(1)
    assert np.array_equal(env.reset(seed=1), other_first)
    assert np.array_equal(env.world._mat_map, other.world._mat_map)


def test_stock_crafter_is_not_deterministic():
    # (b) Stock rendering at night consumes the simulation RNG.
    stock = copy.deepcopy(_stock(0)[0])
    night = copy.deepcopy(stock)
    night._world.daylight = 0.2
    before = night._world.random.get_state()[1].copy()
    night.render()
    assert not np.array_equal(before, night._world.random.get_state()[1])
    # (a) Chunk members are id()-ordered sets; two stock envs with one seed drift apart
    # once a chunk holds several creatures of a kind and one is despawned.
    assert type(next(iter(stock._world._chunks.values()))) is set
    twin = copy.deepcopy(stock)  # same state; its objects have other ids
    for t, a in enumerate(actions(0, 300)):
        s1 = stock.step(int(a))[3]["semantic"]
        s2 = twin.step(int(a))[3]["semantic"]
        if not np.array_equal(s1, s2):
            return
    pytest.skip("stock envs happened not to diverge within 300 steps (address-dependent)")


def test_deterministic_world_keeps_chunks_in_insertion_order():
    world = _DeterministicWorld((64, 64), crafter.constants.materials, (12, 12))
    world.reset(seed=0)
    cows = [crafter.objects.Cow(world, (x, 0)) for x in (5, 3, 7, 1)]
    for cow in cows:
        world.add(cow)
    assert list(world.chunks[world.chunk_key((0, 0))]) == cows
    world.remove(cows[1])
    world.move(cows[0], (6, 1))
    assert list(world.chunks[world.chunk_key((0, 0))]) == [cows[0], cows[2], cows[3]]


# --------------------------------------------------------------------------- domains


def test_nether_without_shift_simulates_the_overworld():
    (ov, ov_first), (ne, ne_first) = fresh(0), fresh(0, "nether", shift=False)
    assert not np.array_equal(ov_first, ne_first)
    for t, a in enumerate(actions(0, 500)):
        o1, r1, d1, i1 = ov.step(int(a))
        o2, r2, d2, i2 = ne.step(int(a))
        assert (r1, d1) == (r2, d2), t
        for key in ("inventory", "achievements", "events"):
            assert i1[key] == i2[key], (t, key)
        assert np.array_equal(i1["semantic"], i2["semantic"]), t
        assert np.array_equal(i1["player_pos"], i2["player_pos"]), t
        assert not np.array_equal(o1, o2), t
        assert (i1["domain"], i2["domain"]) == ("overworld", "nether")


def _counts(env):
    return {m: int(env.world.count(m)) for m in MATERIALS}


def test_nether_world_is_shifted_and_playable():
    ov = [_counts(fresh(s)[0]) for s in SEEDS]
    ne = [_counts(fresh(s, "nether")[0]) for s in SEEDS]
    for counts in ne:  # a diamond run must stay possible in every nether world
        for material in ("tree", "water", "stone", "coal", "iron", "diamond"):
            assert counts[material] > 0, (material, counts)
    total = {m: (sum(c[m] for c in ov), sum(c[m] for c in ne)) for m in MATERIALS}
    assert total["lava"][1] > 3 * total["lava"][0]
    assert total["stone"][1] > total["stone"][0] and total["path"][1] > total["path"][0]
    assert total["grass"][1] < total["grass"][0] and total["water"][1] < total["water"][0]


def test_nether_palette_recolours_every_texture_distinctly():
    ov, ne = _originals("overworld"), _originals("nether")
    assert set(ov) == set(ne) == set(NETHER_PALETTE)
    for name in ov:
        assert ov[name].shape == ne[name].shape
        assert not np.array_equal(ov[name][..., :3], ne[name][..., :3]), name
    # Materials stay tellable apart: mean per-pixel difference of any two material tiles is
    # ≥ 20 (stock's closest pair, stone/iron, is 26).
    for i, a in enumerate(MATERIALS):
        for b in MATERIALS[i + 1:]:
            diff = np.abs(ne[a][..., :3].astype(int) - ne[b][..., :3]).mean()
            assert diff >= 20, (a, b, diff)
    means = {m: ne[m][..., :3].reshape(-1, 3).mean(0) for m in ("lava", "water")}
    # Deadly lava must not look like drinkable water.
    assert np.abs(means["lava"] - means["water"]).sum() > 150


if __name__ == "__main__" and sys.argv[1:2] == ["--digest"]:
    seeds, steps = [int(s) for s in sys.argv[2].split(",")], int(sys.argv[3])
    print("\n".join(trajectory_digest(s, steps) for s in seeds))


# --------------------------------------------------------------------------- health accounting


def _noop(env):
    return env.step(ACTION_NAMES.index("noop"))[3]["health_lost"]


def test_health_lost_names_lava():
    env, _ = fresh(0)
    target = tuple(env.player.pos + (-1, 0))
    env.world[target] = "lava"
    info = env.step(ACTION_NAMES.index("move_left"))[3]
    assert info["discount"] == 0
    assert info["health_lost"] == {"lava": 9, "creatures": 0, "needs": 0}


def test_health_lost_names_needs_only_when_the_counter_fires():
    env, _ = fresh(0)
    env.player.inventory["drink"] = 0
    env.player._recover = -10
    assert _noop(env) == {"lava": 0, "creatures": 0, "needs": 0}  # -11: not yet
    env.player._recover = -15
    assert _noop(env) == {"lava": 0, "creatures": 0, "needs": 1}
    assert env.player.health == 8


def test_health_lost_names_a_zombie_and_ignores_regeneration():
    env, _ = fresh(0)
    zombie = objects.Zombie(env.world, env.player.pos + (1, 0), env.player)
    env.world.add(zombie)
    env.player.health, env.player._recover = 5, 25  # regenerates +1 in the same step
    lost = _noop(env)
    assert env.player.health == 5 + 1 - 2, "the zombie struck (it starts without cooldown)"
    assert lost == {"lava": 0, "creatures": 2, "needs": 0}
    assert _noop(env)["creatures"] == 0  # cooldown 5


def test_health_lost_sums_to_the_health_drop_over_random_play():
    env, _ = fresh(1)
    for t, a in enumerate(actions(1, 600)):
        health = env.player.health
        _, _, done, info = env.step(int(a))
        lost = sum(info["health_lost"].values())
        assert lost >= health - env.player.health, t
        assert lost <= health, t
        if done:
            break
