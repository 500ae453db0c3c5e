"""tools/diamond_pair.py: two diamond seed files paired over their shared evaluation worlds."""
from __future__ import annotations

import importlib.util
import json

import pytest

from dreamer4.config import REPO_ROOT
from dreamer4.envs.tasks import MILESTONES

_spec = importlib.util.spec_from_file_location("diamond_pair", REPO_ROOT / "tools" / "diamond_pair.py")
diamond_pair = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(diamond_pair)


def _episode(seed: int, length: int, wood: bool) -> dict:
    milestones = {m.name: None for m in MILESTONES}
    if wood:
        milestones["log"] = 10
    return {"seed": seed, "length": length, "died": True, "milestones": milestones,
            "achievements": {"collect_wood": 10} if wood else {}}


def _write(path, episodes):
    path.write_text(json.dumps({"row": "bc", "seed": 0, "spec_version": 5, "episodes_detail": episodes}))
    return path


def test_pairs_by_world_seed_and_differences_match_hand_computation(tmp_path):
    # A: worlds 1..4, lengths 100..400, wood in worlds 1 and 2; B: worlds 2..5 (listed out of order), wood in 2.
    a = _write(tmp_path / "a.json", [_episode(s, 100 * s, s <= 2) for s in (1, 2, 3, 4)])
    b = _write(tmp_path / "b.json", [_episode(s, 50, s == 2) for s in (5, 3, 2, 4)])
    _, ea = diamond_pair.load_episodes(a)
    _, eb = diamond_pair.load_episodes(b)
    n, table = diamond_pair.compare(ea, eb, ("collect_wood",), resamples=200)
    assert n == 3                                               # worlds 2, 3, 4
    assert table["episode length"]["a"] == pytest.approx(300.0)  # (200 + 300 + 400) / 3
    assert table["episode length"]["diff"] == pytest.approx(250.0)
    assert table["collect_wood (%)"]["a"] == pytest.approx(100 / 3)
    assert table["collect_wood (%)"]["diff"] == pytest.approx(0.0)
    # log is 1 of the 9 mapped milestones of ALL; reached in one of three worlds on both sides
    assert table["all milestones (fraction)"]["a"] == pytest.approx(1 / 9 / 3)
    lo, hi = table["episode length"]["ci95"]
    assert 150.0 <= lo <= 250.0 <= hi <= 350.0                  # every world's difference lies in 150..350


def test_identical_files_differ_by_exactly_zero(tmp_path):
    eps = [_episode(s, 100 + s, s % 2 == 0) for s in range(8)]
    a = _write(tmp_path / "a.json", eps)
    _, ea = diamond_pair.load_episodes(a)
    _, table = diamond_pair.compare(ea, dict(ea), ("collect_wood",), resamples=100)
    assert all(v["diff"] == 0.0 and v["ci95"] == [0.0, 0.0] for v in table.values())


def test_bad_input_gets_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"row": "bc"}))
    with pytest.raises(SystemExit, match="bad.json: no 'episodes_detail'"):
        diamond_pair.load_episodes(bad)
    a = _write(tmp_path / "a.json", [_episode(1, 10, False)])
    b = _write(tmp_path / "b.json", [_episode(2, 10, False)])
    with pytest.raises(SystemExit, match="share no evaluation world"):
        diamond_pair.compare(diamond_pair.load_episodes(a)[1], diamond_pair.load_episodes(b)[1], (), resamples=10)
