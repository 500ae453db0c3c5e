"""Scripted contractor: determinism, the early ladder, noise, safety filters, config errors,
and the evaluation report (`dreamer4.data.contractor`, `dreamer4.data.contractor_eval`)."""

import dataclasses
import json

import pytest

from dreamer4.config import ContractorConfig
from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError
from dreamer4.data.contractor import ACTIONS, ACHIEVEMENT, MILESTONES, Contractor
from dreamer4.envs.crafter import CrafterEnv


def _play(seed, steps, cfg=ContractorConfig(), env=None, stop=None):
    """Actions and infos of `steps` contractor steps on world `seed`."""
    env = env or CrafterEnv(seed)
    env.reset()
    agent = Contractor(cfg, seed)
    actions, infos = [], []
    for _ in range(steps):
        actions.append(agent.act(env))
        _, _, done, info = env.step(actions[-1])
        infos.append(info)
        if done or (stop and stop(info)):
            break
    return actions, infos


def test_same_seeds_same_actions():
    a, _ = _play(3, 300)
    b, _ = _play(3, 300)
    assert a == b


def test_contractor_alone_is_deterministic_given_the_state():
    # Two contractors fed the very same states (lockstep on one env) agree action by action.
    env = CrafterEnv(5)
    env.reset()
    one, two = Contractor(ContractorConfig(), 11), Contractor(ContractorConfig(), 11)
    for _ in range(200):
        a, b = one.act(env), two.act(env)
        assert a == b
        env.step(a)


def test_noise_changes_the_action_stream():
    quiet, _ = _play(3, 200, ContractorConfig(noise=0.0, explore_prob=0.0))
    noisy, _ = _play(3, 200, ContractorConfig(noise=0.3, explore_prob=0.0))
    assert quiet != noisy
    assert all(0 <= a < len(ACTIONS) for a in quiet + noisy)


@pytest.mark.parametrize("seed", [0, 1])
def test_reaches_table_pickaxes_early(seed):
    first = {}

    def stop(info):
        for e in info["events"]:
            first.setdefault(e, len(first))
        return "make_stone_pickaxe" in info["achievements"] and \
            info["achievements"]["make_stone_pickaxe"] > 0

    _, infos = _play(seed, 800, stop=stop)
    ach = infos[-1]["achievements"]
    assert ach["place_table"] and ach["make_wood_pickaxe"], ach
    assert ach["make_stone_pickaxe"], f"no stone pickaxe within {len(infos)} steps: {ach}"
    # the ladder order: table before pickaxe, wood pickaxe before stone
    assert first["place_table"] < first["make_wood_pickaxe"] < first["make_stone_pickaxe"]


def test_max_milestone_caps_the_ladder_even_under_noise():
    cfg = ContractorConfig(noise=0.3, max_milestone="wood_pickaxe")
    _, infos = _play(2, 400, cfg)
    ach = infos[-1]["achievements"]
    assert ach["make_wood_pickaxe"] > 0
    above = MILESTONES[MILESTONES.index("wood_pickaxe") + 1:]
    assert all(ach[ACHIEVEMENT[m]] == 0 for m in above), ach


def test_bad_max_milestone_names_value_and_choices():
    with pytest.raises(ConfigError) as e:
        Contractor(ContractorConfig(max_milestone="netherite"), 0)
    msg = str(e.value)
    assert "netherite" in msg and all(m in msg for m in MILESTONES)
    with pytest.raises(ConfigError, match="noise"):
        Contractor(ContractorConfig(noise=1.5), 0)


def test_never_walks_into_lava_even_when_acting_at_random():
    env = CrafterEnv(4)
    env.reset()
    x, y = env.player.pos
    for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # lava on every side
        env.world[(x + dx, y + dy)] = "lava"
    agent = Contractor(ContractorConfig(noise=1.0), 0)  # every action is a random one
    for _ in range(300):
        _, _, done, _ = env.step(agent.act(env))
        assert env.world[env.player.pos][0] != "lava"
        if done:
            break


def test_sleeps_sealed_in_at_night():
    env = CrafterEnv(0)
    env.reset()
    agent = Contractor(ContractorConfig(noise=0.0, explore_prob=0.0), 0)
    slept = sealed = 0
    for _ in range(450):  # the first night starts at step ~150
        env.step(agent.act(env))
        if env.player.sleeping:
            slept += 1
            x, y = env.player.pos
            around = [env.world[(x + dx, y + dy)][0] for dx, dy in
                      ((-1, 0), (1, 0), (0, -1), (0, 1))]
            sealed += sum(m in ("grass", "sand", "path") for m in around) <= 1
    assert slept > 20
    assert sealed == slept  # never in the open: at most the pocket's second cell is free


def test_evaluate_writes_report(tmp_path):
    from dreamer4.data.contractor_eval import evaluate

    cfg = load_config("smoke")
    cfg = dataclasses.replace(cfg, contractor=ContractorConfig(max_milestone="stone"))
    result = evaluate(cfg, episodes=2, steps=120, out=str(tmp_path), workers=2)
    data = json.loads((tmp_path / "contractor.json").read_text())
    assert data["episodes"] == 2 and len(data["records"]) == 2
    assert set(data["milestones"]) == set(MILESTONES)
    assert data["milestones"]["wood"]["success"] == 1.0
    assert data["milestones"]["diamond"]["success"] == 0.0
    assert data["config_hash"] == result["config_hash"]
    assert {"env_steps_per_s", "steps_per_s"} <= set(data["speed"])
    md = (tmp_path / "contractor.md").read_text()
    assert "| wood |" in md and "Command:" in md
