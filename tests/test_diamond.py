"""Offline diamond harness: spec vs the paper, prompt ladder in the loop, determinism, claims, and the
smoke pipeline end to end (dataset → tokenizer → world model → agents → evaluation → tables)."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError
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
    assert [r.name for r in spec.rows][:7] == ["Random", "Contractor", "BC (notask)", "BC", "WM+BC (notask)",
                                               "WM+BC", "Dreamer 4"]
    assert spec.row("dreamer4").source == "wm_bc" and len(spec.seeds) >= 3
    assert {r.paper for r in spec.rows if r.paper} == {"BC (notask)", "BC", "WM+BC (notask)", "WM+BC", "Dreamer 4"}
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
    # the reward head's items (uniform half) and the continuation head come from the spec's base
    c = S.row_config(spec, spec.row("wm_bc"), "small")
    assert (c.agent.reward_items, c.agent.continuation, c.agent.extra_source) == ("uniform", True, "random")
    assert S.row_config(spec, spec.row("bc"), "small").agent.reward_items == "all"
    nocont = S.row_config(spec, spec.row("dreamer4_nocont"), "small")
    assert not nocont.agent.continuation and nocont.agent.reward_items == "uniform"
    # training budgets by phase reach the learned rows only, never the shared base (the world model's)
    steps = {r.id: S.row_config(spec, r, "small").train.steps for r in spec.rows}
    assert steps["wm_bc"] == steps["bc"] != steps["dreamer4"] and S.row_config(spec, None, "small").train.steps == 3000
    assert S.seeded(c, 2).seed == 2 and S.seeded(c, 2).loader.seed == 2


def test_spec_keeps_the_v1_evaluation_protocol():
    """"Survives longer" must not come from a changed protocol: episodes, steps, world seeds, ladder."""
    spec = S.load_spec()
    base = S.row_config(spec, None, "small")
    assert (base.diamond.episodes, base.diamond.steps, base.diamond.seed, base.diamond.envs) == (64, 500, 1_000_000, 16)
    assert S.row_config(spec, None, "smoke").diamond.steps == 30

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
    bad.write_text("version: 1\nseeds: [0, 0]\nrows: []\n")
    with pytest.raises(ConfigError, match="seeds"):
        S.load_spec(bad)
    bad.write_text("version: 1\ntraining: {small: {phase3: {train.steps: 1}}}\nrows: []\n")
    with pytest.raises(ConfigError, match="training must map"):
        S.load_spec(bad)
    rows = "rows:\n  - {id: a, name: A, kind: random}\n  - {id: b, name: B, kind: random}\n"
    bad.write_text("version: 1\n" + rows + "claims:\n  - {id: c, name: C, kind: survival, better: a, worse: b}\n")
    with pytest.raises(ConfigError, match="expect"):  # the verdict rule is part of the claim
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


def _ep(log, table, length=100, achievements=()):
    m = {name: None for name in S.PAPER_NAMES}
    m.update(log=log, crafting_table=table)
    return {"milestones": m, "length": length, "died": length < 100, "rung": 0,
            "achievements": {a: 1 for a in achievements}}


def test_summary_by_hand():
    good = [_ep(10, 40), _ep(20, None), _ep(30, 50), _ep(12, 60)]
    s = D.summarize(good, 0.005)["milestones"]
    assert s["log"]["success"] == 1.0 and s["log"]["mean_steps"] == 18.0
    assert s["crafting_table"]["success"] == 0.75 and s["crafting_table"]["mean_steps"] == 50.0
    assert s["planks"] == {"mapped": False, "note": "no planks in Crafter"}
    lo, hi = s["crafting_table"]["ci95"]
    assert lo < 0.75 < hi
    # a timing below min_success is omitted, as the paper's table does
    rare = D.summarize([_ep(5, None)] + [_ep(None, None)] * 300, 0.005)["milestones"]["log"]
    assert rare["mean_steps"] is None and rare["timing_omitted"]


def test_crafter_score_by_hand():
    """exp(mean ln(1 + s_i)) − 1, s_i in percent, over the 22 achievements (Hafner 2021)."""
    import math

    from dreamer4.envs.crafter import ACHIEVEMENTS

    assert len(ACHIEVEMENTS) == 22
    assert R.crafter_score([0.0] * 22) == 0.0
    assert R.crafter_score([100.0] * 22) == pytest.approx(100.0)
    assert R.crafter_score([100.0] + [0.0] * 21) == pytest.approx(101 ** (1 / 22) - 1)  # ≈ 0.233
    assert R.crafter_score([50.0, 10.0]) == pytest.approx(math.sqrt(51 * 11) - 1)  # ≈ 22.69
    # a geometric mean: one rare achievement unlocked counts more than a common one raised as much
    assert R.crafter_score([10.0, 10.0]) > R.crafter_score([0.0, 20.0])
    # from episodes: collect_wood in 3 of 4 episodes (75%), place_table in 1 (25%), nothing else
    eps = [_ep(1, None, achievements=("collect_wood",))] * 2 + \
          [_ep(1, 2, achievements=("collect_wood", "place_table")), _ep(None, None)]
    summ = D.summarize(eps, 0.005)
    assert summ["achievements"]["collect_wood"] == 75.0 and summ["achievements"]["place_table"] == 25.0
    assert sum(v > 0 for v in summ["achievements"].values()) == 2
    assert summ["crafter_score"] == pytest.approx(math.exp((math.log(76) + math.log(26)) / 22) - 1)


def test_death_summary_by_hand():
    def ep(cause, lost, needs=()):
        return dict(_ep(1, None, length=50 if cause else 100), death_cause=cause, needs_at_death=list(needs),
                    health_lost=dict(zip(("lava", "creatures", "needs"), lost)))

    eps = [ep("creatures", (0, 9, 0)), ep("creatures", (0, 8, 1), ("drink",)), ep("lava", (4, 5, 0)),
           ep(None, (0, 2, 0))]
    d = D.summarize(eps, 0.005)["deaths"]
    assert d["deaths"] == 3 and d["by_cause"] == {"lava": 1, "creatures": 2, "needs": 0}
    assert tuple(d["share_ci95"]["creatures"]) == D.wilson(2, 3)
    assert d["health_lost_per_episode"] == {"lava": 1.0, "creatures": 6.0, "needs": 0.25}
    assert d["needs_at_death"] == {"food": 0, "drink": 1, "energy": 0}
    assert d["at_night"] == 0  # no daylight recorded
    assert D.summarize([_ep(1, None)], 0.005)["deaths"] is None  # a record from before causes were kept
    # over seeds: pooled
    agg = D.aggregate({0: _seed_record("r", 0, eps[:2]), 1: _seed_record("r", 1, eps[2:])}, 0.005)
    assert agg["deaths"]["deaths"] == 3 and agg["deaths"]["episodes"] == 4


def test_played_episodes_record_what_killed_them():
    cfg = load_config("smoke", overrides=["diamond.steps=400"])
    seeds = [1_000_000, 1_000_001]
    eps = D.play_chunk(D.RandomActor(), D.fresh_worlds(cfg, seeds), seeds, 400)
    for e in eps:
        assert set(e["health_lost"]) == {"lava", "creatures", "needs"}
        assert (e["death_cause"] is not None) == e["died"] == (e["daylight_at_death"] is not None)
        if e["died"]:
            assert sum(e["health_lost"].values()) >= 9  # at least the starting health, net of regeneration
    assert any(e["died"] for e in eps), "random play dies within 400 steps (≈ 170 on average)"


def _seed_record(row, seed, episodes, kind="agent"):
    return {"row": row, "name": row, "kind": kind, "seed": seed, "protocol": {"episodes": len(episodes)},
            "episodes_detail": episodes, **D.summarize(episodes, 0.005)}


def test_seed_aggregate_and_claims_by_hand():
    """A row over its seeds: seed means with t-intervals; claims from per-seed values by the rules of
    dreamer4.report.claims (the ratio better / worse and its interval over the seeds)."""
    from scipy import stats

    from dreamer4.report import claims as C

    # per-seed success of crafting_table: better 3/4, 2/4, 4/4; worse 1/4, 1/4, 2/4
    def eps(k, n=4):
        return [_ep(10, 40 + i) if i < k else _ep(10, None) for i in range(n)]

    better = {s: _seed_record("g", s, eps(k)) for s, k in zip((0, 1, 2), (3, 2, 4))}
    worse = {s: _seed_record("b", s, eps(k)) for s, k in zip((0, 1, 2), (1, 1, 2))}
    agg = D.aggregate(better, 0.005)
    m = agg["milestones"]["crafting_table"]
    assert m["success"] == pytest.approx(0.75) and m["success_per_seed"] == [0.75, 0.5, 1.0]
    half = stats.t.ppf(0.975, 2) * np.std([0.75, 0.5, 1.0], ddof=1) / np.sqrt(3)
    assert m["ci95"] == pytest.approx([max(0.0, 0.75 - half), min(1.0, 0.75 + half)]) and m["ci_method"] == "t over seeds"
    assert m["episodes"] == 9 and m["mean_steps"] == pytest.approx(np.mean([40, 41, 42, 40, 41, 40, 41, 42, 43]))
    assert agg["seeds"] == [0, 1, 2] and agg["episode_length"]["per_seed"] == [100.0] * 3
    single = D.aggregate({0: better[0]}, 0.005)["milestones"]["crafting_table"]
    assert single["ci_method"] == "Wilson over episodes" and tuple(single["ci95"]) == D.wilson(3, 4)

    claim = {"id": "c", "name": "g > b", "kind": "success", "better": "g", "worse": "b",
             "milestones": ["log", "crafting_table"], "expect": "increase", "tolerance": 0.0}
    seeds = {"g": better, "b": worse}
    out = R.check_claim(claim, seeds, 0.005)
    # per-seed mean fractions of (log, crafting_table): g (1 + k/4)/2, b likewise
    g = [(1 + k / 4) / 2 for k in (3, 2, 4)]
    b = [(1 + k / 4) / 2 for k in (1, 1, 2)]
    iv = C.ratio_interval(g, b)
    assert out["per_seed"]["g"] == {"0": g[0], "1": g[1], "2": g[2]}
    assert out["ratio"] == pytest.approx(iv.ratio) and out["ci95"] == pytest.approx([iv.lo, iv.hi])
    assert out["verdict"] == C.decide("increase", iv.lo, iv.hi, 0.0)
    # the reverse claim, and a missing row
    assert R.check_claim(dict(claim, better="b", worse="g"), seeds, 0.005)["verdict"] != C.REPRODUCED
    assert R.check_claim(dict(claim, worse="missing"), seeds, 0.005)["verdict"] == C.NOT_EVALUATED
    # speed: crafting_table is reached by both rows at every seed; mean steps per seed
    speed = R.check_claim(dict(claim, kind="speed", expect="decrease", milestones=["crafting_table"]), seeds, 0.005)
    assert speed["shared"] == ["crafting_table"] and speed["per_seed"]["g"]["0"] == pytest.approx(41.0)
    # survival and Crafter score kinds read episode lengths and achievements
    surv = R.check_claim(dict(claim, kind="survival", milestones=[]), seeds, 0.005)
    assert surv["per_seed"]["g"] == {"0": 100.0, "1": 100.0, "2": 100.0}
    # a seed only one row has yet (a run in progress) is left out — for speed it need not reach the
    # shared milestones (sitting 17: a fourth seed of g that never reached crafting_table crashed the report)
    ahead = {"g": {**better, 3: _seed_record("g", 3, eps(0))}, "b": worse}
    speed3 = R.check_claim(dict(claim, kind="speed", expect="decrease", milestones=["crafting_table"]), ahead, 0.005)
    assert speed3["shared"] == ["crafting_table"] and set(speed3["per_seed"]["g"]) == {"0", "1", "2"}
    assert R.check_claim(claim, ahead, 0.005)["per_seed"] == out["per_seed"]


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
    """Dataset + weaker-player source → tokenizer → latents → world model → Phase 2 / 3 at two seeds →
    evaluation, calibration → tables; a rerun reuses everything; a later sitting adds a seed; a bundled
    world model (`diamond.world_model=<bundle>`) gets its own agents, recorded in every row."""
    overrides = [f"data_dir={tmp_path}/data", f"runs_dir={tmp_path}/runs", "collect.episodes=3", "collect.length=40",
                 "collect.workers=0", "tokenizer.lpips_weight=0", "train.steps=2", "train.eval_every=2",
                 "diamond.episodes=2", "diamond.steps=10", "agent.extra_episodes=3", "agent.extra_length=300"]
    out = tmp_path / "results"
    rows = ["random", "bc", "wm_bc", "dreamer4", "dreamer4_nocont"]
    report = D.run("smoke", overrides=overrides, rows=rows, out=out, progress=False, seeds=[0, 1])
    assert report["evaluated"] == sorted(["random@0"] + [f"{r}@{s}" for r in rows[1:] for s in (0, 1)])
    assert report["rows"] == rows
    for rid in rows:
        rec = json.loads((out / f"{rid}.json").read_text())
        assert rec["seeds"] == ([0] if rid == "random" else [0, 1]) and rec["protocol"]["episodes"] == 2
        assert set(rec["milestones"]) == set(S.PAPER_NAMES) and rec["crafter_score"] is not None
        seed0 = json.loads((out / rid / "seed0.json").read_text())
        assert seed0["config_hash"] and "git_commit" in seed0["provenance"] and len(seed0["episodes_detail"]) == 2
        assert len(seed0["achievements"]) == 22
        if rid == "random":
            continue
        cal = seed0["calibration"]
        assert set(cal["teacher_forced"]) == {"reward", "termination"}
        assert ("imagined" in cal) == (rid != "bc")  # BC from scratch has no world model to imagine in
        assert cal["continuation_head"] == (rid in ("wm_bc", "dreamer4"))
        wm = seed0["world_model"]
        assert (wm is None) == (rid == "bc")
        if wm:
            assert wm["source"].startswith("runs:") and len(wm["dynamics_sha256"]) == 64
    # the continuation head's training data: the contractor's (no deaths at smoke) and the weaker player's
    agent = json.loads((tmp_path / "runs/diamond/wm_bc/seed1/agent/results.json").read_text())
    assert agent["terminations"]["extra"]["train"]["deaths"] >= 1 and agent["extra_source"].endswith("-extra-random")
    assert agent["config"]["seed"] == 1 and agent["config"]["loader"]["seed"] == 1
    for name in ("success.md", "success.csv", "success.tex", "timing.md", "crafter.md", "crafter.csv",
                 "calibration.md", "summary.md", "deaths.md", "claims.json", "diamond.md"):
        assert (out / name).is_file(), name
    header = (out / "success.csv").read_text().splitlines()[0].split(",")
    assert header[1:6] == [f"{r}_success" for r in rows]
    crafter = (out / "crafter.md").read_text()
    assert "Crafter score" in crafter and "reference only" in crafter and "DreamerV3 14.5" in crafter
    claims = {c["id"]: c for c in json.loads((out / "claims.json").read_text())["claims"]}
    assert claims["wm_bc_notask_later"]["verdict"] == "not evaluated"  # its rows were not run
    assert claims["continuation_survival"]["verdict"] in ("reproduced", "contradicted", "inconclusive")
    assert "## Calibration" in (out / "diamond.md").read_text()
    # a second run reuses every stage and every evaluation; a later sitting adds seed 2 only
    again = D.run("smoke", overrides=overrides, rows=rows, out=out, progress=False, seeds=[0, 1])
    assert again["evaluated"] == [] and len(again["reused"]) == len(report["evaluated"])
    more = D.run("smoke", overrides=overrides, rows=["wm_bc"], out=out, progress=False, seeds=[2])
    assert more["evaluated"] == ["wm_bc@2"]
    assert json.loads((out / "wm_bc.json").read_text())["seeds"] == [0, 1, 2]
    with pytest.raises(ConfigError, match="not training seeds"):
        D.run("smoke", overrides=overrides, rows=["wm_bc"], out=out, progress=False, seeds=[7])

    # a shipped world model: exported from these runs as a bundle, selected by diamond.world_model
    from dreamer4.world_model import export_world_model

    bundle = tmp_path / "bundle"
    export_world_model(tmp_path / "runs/tokenizer", tmp_path / "runs/dynamics", bundle)
    out2 = tmp_path / "results-bundle"
    rep = D.run("smoke", overrides=overrides + [f"diamond.world_model={bundle}"], rows=["wm_bc"], out=out2,
                progress=False, seeds=[0])
    rec = json.loads((out2 / "wm_bc" / "seed0.json").read_text())
    card = json.loads((bundle / "dynamics.json").read_text())
    assert rec["world_model"]["source"] == str(bundle) and rec["world_model"]["dynamics_sha256"] == card["sha256"]
    assert rep["world_model"]["dynamics_config_hash"] == card["config_hash"]
    assert "/world_models/" in rec["checkpoint"]  # its own agent runs, beside the bundle's unpacked weights
    # what the scorecard reconstructs without the runs (`row_configs` reads the bundle's card only) is the
    # config the harness ran, section for section
    _, cfgs = S.row_configs(S.load_spec(), "smoke", overrides + [f"diamond.world_model={bundle}"])
    secs = S.result_sections(S.load_spec().row("wm_bc"))
    assert S.config_sections(rec["config"], secs) == S.config_sections(S.seeded(cfgs["wm_bc"], 0), secs)
    assert S.config_sections(rec["config"], secs) != S.config_sections(S.seeded(cfgs["wm_bc"], 1), secs)
