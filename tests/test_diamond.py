"""Offline diamond harness: spec vs the paper, prompt ladder in the loop, determinism, claims, and the
smoke pipeline end to end (dataset → tokenizer → world model → agents → evaluation → tables)."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from dreamer4.config import ConfigError, load_config
from dreamer4.envs.tasks import AGENT_TASKS, Rung
from dreamer4.experiments import diamond as D
from dreamer4.experiments import diamond_report as R
from dreamer4.experiments import diamond_spec as S

TEX = Path("/work/shared/paper/dreamer4.tex")


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models on shared cores: one intra-op thread avoids spin-wait contention (10-30× faster)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_spec_rows_and_paper_numbers_match_the_tex():
    spec = S.load_spec()
    assert [r.name for r in spec.rows] == ["Random", "Contractor", "BC (notask)", "BC", "WM+BC (notask)", "WM+BC",
                                           "Dreamer 4"]
    assert spec.row("dreamer4").source == "wm_bc"
    if not TEX.is_file():
        pytest.skip("paper source not available")
    tex = TEX.read_text()
    for which, label in (("success", "tab:rl_success"), ("timing", "tab:rl_timing")):
        body = tex[:tex.index(f"\\label{{{label}}}")].rsplit("\\midrule", 1)[1].split("\\bottomrule")[0]
        rows = {}
        for line in body.strip().splitlines():
            cells = [c.strip() for c in line.rstrip("\\ ").split("&")]
            rows[cells[0]] = [None if c == "---" else float(re.sub(r"[^0-9.]", "", c.replace("\\o", "")))
                              for c in cells[1:]]
        ours = {S.PAPER_NAMES[k]: v for k, v in spec.paper[which].items()}
        assert list(ours) == list(rows), f"{which}: item order differs from {label}"
        assert ours == rows, f"{which}: numbers differ from {label}"


def test_row_configs_compose_base_source_row_cli():
    spec = S.load_spec()
    c = S.row_config(spec, spec.row("bc_notask"), "smoke", ["agent.head_hidden=8"])
    assert (c.agent.world_model, c.agent.task_input, c.agent.relevant_frac, c.agent.head_hidden) == (False, "none", 1.0, 8)
    c = S.row_config(spec, spec.row("dreamer4"), "smoke")
    assert c.agent.world_model and c.agent.task_input == "onehot"
    # `profiles.small` (evaluation settings) reaches every row and the shared base; smoke has none
    small = [S.row_config(spec, r, "small") for r in (None, *spec.rows)]
    assert {c.diamond.episodes for c in small} == {64} and S.row_config(spec, None, "smoke").diamond.episodes == 2


def test_spec_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("version: 1\nrows:\n  - {id: x, name: X, kind: imagine, from: nope}\n")
    with pytest.raises(ConfigError, match="from"):
        S.load_spec(bad)
    bad.write_text("version: 1\nrowz: []\n")
    with pytest.raises(ConfigError, match="rowz"):
        S.load_spec(bad)
    bad.write_text("version: 1\nprofiles: {smal: {diamond.episodes: 4}}\nrows: []\n")
    with pytest.raises(ConfigError, match="profiles must map profile names"):
        S.load_spec(bad)


# --------------------------------------------------------------------------- the episode loop


class Recording:
    """Wraps an actor and records the task ids it was given."""

    def __init__(self, actor):
        self.actor, self.tasks = actor, []

    def reset(self, envs, seeds, chunk):
        self.actor.reset(envs, seeds, chunk)

    def act(self, envs, frames, tasks, alive):
        assert frames.shape == (len(envs), 64, 64, 3) and frames.dtype == np.uint8
        self.tasks.append(tasks.copy())
        return self.actor.act(envs, frames, tasks, alive)


def test_prompt_ladder_switches_tasks_by_inventory_in_the_harness():
    cfg = load_config("smoke")
    seeds = [1_000_000]
    worlds = D.fresh_worlds(cfg, seeds)
    ladder = (Rung("collect_wood", "wood", 2, ()), Rung("place_table", None, 1, ()), Rung("collect_stone", "stone", None, ()))
    rec = Recording(D.ContractorActor(cfg))
    ep = D.play_chunk(rec, worlds, seeds, 150, ladder=ladder)[0]
    got = [task for _, task in ep["prompts"]]
    assert got[:2] == ["collect_wood", "place_table"], ep["prompts"]
    # the switch happens on the first decision after the inventory holds 2 wood (the env step count)
    wood = [t for t, task in ep["prompts"] if task == "place_table"][0]
    tasks = np.array([t[0] for t in rec.tasks])
    assert (tasks[:wood] == AGENT_TASKS.index("collect_wood")).all()
    assert tasks[wood] == AGENT_TASKS.index("place_table")
    assert ep["achievements"]["collect_wood"] <= wood  # the first wood came at or before the switch
    if "collect_stone" in got:  # placing the table moved it on again
        assert [t for t, task in ep["prompts"] if task == "collect_stone"][0] == ep["achievements"]["place_table"]
    assert ep["milestones"]["log"] == ep["achievements"]["collect_wood"]
    assert ep["milestones"]["planks"] is None  # unmapped milestones stay None


def test_harness_is_deterministic_and_worlds_are_shared_across_rows():
    cfg = load_config("smoke", overrides=["diamond.steps=25", "diamond.envs=2"])
    seeds = [1_000_000, 1_000_001]
    a = D.play({"r": D.RandomActor(), "r2": D.RandomActor()}, cfg, seeds, progress=False)
    assert a["r"]["episodes"] == a["r2"]["episodes"]  # every row plays copies of the same worlds
    assert [e["seed"] for e in a["r"]["episodes"]] == seeds
    worlds = D.fresh_worlds(cfg, seeds)  # generated again, from the seeds alone
    assert D.play_chunk(D.RandomActor(), worlds, seeds, 25) == a["r"]["episodes"]  # same seeds → same results
    # lockstep chunking does not change a random agent's episodes (per-episode generators)
    assert D.play_chunk(D.RandomActor(), worlds[1:], seeds[1:], 25) == a["r"]["episodes"][1:]


def test_summary_and_claims_by_hand():
    def ep(log, table):
        m = {name: None for name in S.PAPER_NAMES}
        m.update(log=log, crafting_table=table)
        return {"milestones": m, "length": 100, "died": False, "rung": 0}

    good = [ep(10, 40), ep(20, None), ep(30, 50), ep(12, 60)]
    bad = [ep(None, None), ep(50, None), ep(None, None), ep(70, None)]
    s = D.summarize(good, 0.005)["milestones"]
    assert s["log"]["success"] == 1.0 and s["log"]["mean_steps"] == 18.0
    assert s["crafting_table"]["success"] == 0.75 and s["crafting_table"]["mean_steps"] == 50.0
    assert s["planks"] == {"mapped": False, "note": "no planks in Crafter"}
    lo, hi = s["crafting_table"]["ci95"]
    assert lo < 0.75 < hi
    results = {"g": {"episodes_detail": good}, "b": {"episodes_detail": bad}}
    claim = {"name": "g > b", "kind": "success", "better": "g", "worse": "b", "milestones": ["log", "crafting_table"]}
    out = R.check_claim(claim, results, 0.005)
    # per-episode fractions: good [1, .5, 1, 1] → .875; bad [0, .5, 0, .5] → .25
    assert out["better_value"] == 0.875 and out["worse_value"] == 0.25
    se = np.hypot(np.std([1, .5, 1, 1], ddof=1) / 2, np.std([0, .5, 0, .5], ddof=1) / 2)
    assert out["z"] == pytest.approx(0.625 / se) and out["verdict"] == "reproduced"
    speed = R.check_claim(dict(claim, kind="speed", milestones=["log"]), results, 0.005)
    assert speed["shared"][0]["better_steps"] == 18.0 and speed["shared"][0]["worse_steps"] == 60.0
    assert R.check_claim(dict(claim, worse="missing"), results, 0.005)["verdict"] == "not evaluated"
    # a timing below min_success is omitted, as the paper's table does
    rare = D.summarize([ep(5, None)] + [ep(None, None)] * 300, 0.005)["milestones"]["log"]
    assert rare["mean_steps"] is None and rare["timing_omitted"]


def test_evaluation_worlds_must_be_unseen(tmp_path):
    from dreamer4.data.episodes import Episode, write_dataset

    def episode(seed, n=6):
        return Episode(image=np.zeros((n, 8, 8, 3), np.uint8), action=np.zeros(n, np.int64),
                       reward=np.zeros(n, np.float32), done=np.arange(n) == n - 1, discount=np.ones(n, np.float32),
                       events=np.zeros((n, 1), bool), achievements=np.zeros((n, 1), np.int32),
                       inventory=np.zeros((n, 0), np.int32), event_names=("collect_wood",), inventory_names=(),
                       domain="overworld", seed=seed)

    root = write_dataset(tmp_path / "ds", [episode(i) for i in range(3)], ["train"] * 3,
                         identity={"synthetic": True}).root
    cfg = load_config("smoke", overrides=["diamond.seed=1", "diamond.episodes=2"])
    with pytest.raises(ConfigError, match="dataset worlds"):
        D.check_unseen(cfg, root, [1, 2])
    D.check_unseen(cfg, root, [3, 4])


# --------------------------------------------------------------------------- end to end


def test_smoke_pipeline_end_to_end(tmp_path):
    overrides = [f"data_dir={tmp_path}/data", f"runs_dir={tmp_path}/runs", "collect.episodes=3", "collect.length=40",
                 "collect.workers=0", "tokenizer.lpips_weight=0", "train.steps=2", "train.eval_every=2",
                 "diamond.episodes=2", "diamond.steps=10"]
    out = tmp_path / "results"
    report = D.run("smoke", overrides=overrides, out=out, progress=False)
    ids = [r.id for r in S.load_spec().rows]
    assert report["evaluated"] == sorted(ids) and report["rows"] == ids
    for rid in ids:
        rec = json.loads((out / f"{rid}.json").read_text())
        assert rec["config_hash"] and "git_commit" in rec["provenance"] and rec["protocol"]["episodes"] == 2
        assert len(rec["episodes_detail"]) == 2 and set(rec["milestones"]) == set(S.PAPER_NAMES)
    for which in ("success", "timing"):
        for ext in ("md", "csv", "tex"):
            assert (out / f"{which}.{ext}").is_file()
        lines = (out / f"{which}.csv").read_text().splitlines()
        assert len(lines) == 13 and lines[0].split(",")[1:8] == [f"{r}_{which}" for r in ids]
        assert len(lines[0].split(",")) == 1 + 7 + 8  # item, ours, the paper's 8 columns
    claims = json.loads((out / "claims.json").read_text())["claims"]
    assert len(claims) == 4 and all(c["verdict"] for c in claims)
    assert "## Claims" in (out / "diamond.md").read_text()
    # a second run reuses every stage and every evaluation
    again = D.run("smoke", overrides=overrides, out=out, progress=False)
    assert again["evaluated"] == [] and sorted(again["reused"]) == sorted(ids)
