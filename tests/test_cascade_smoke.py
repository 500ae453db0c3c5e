"""The cascade end to end at the smoke profile with the real measure (`dreamer4.experiments.measure`):
data → tokenizer → BC policy → FVD reference → three rows (train, train-step seconds, FPS, FVD), then
the table, a rerun that skips everything, the shared stages' reuse and determinism, and a sweep.

Smoke numbers mean nothing (a 4-step tokenizer decodes nearly flat frames); what is checked is that
every code path runs and that the result files carry what the tables and claims need. One thread:
on a shared 2-core machine two threads are many times slower (docs/cascade.md "Measurement")."""

import json
import math

import numpy as np
import pytest
import torch

from dreamer4.cli import main
from dreamer4.config import REPO_ROOT
from dreamer4.experiments import bc_policy as BC
from dreamer4.experiments import measure as M
from dreamer4.experiments.cascade import run_cascade
from dreamer4.experiments.results import seed_path
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import load_spec
from dreamer4.metrics.i3d import I3D_EXTRACTOR_ID

CASCADE = REPO_ROOT / "ablations" / "cascade.yaml"
ROWS = ["df", "k4", "shortcut"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cascade")
    overrides = [f"data_dir={root}/data", f"runs_dir={root}/runs", "train.threads=1"]
    kw = dict(overrides=overrides, results_root=root / "results", work_dir=root / "work")
    log: list[str] = []
    records = run_cascade("smoke", CASCADE, rows=ROWS, log=log.append, **kw)
    return {"root": root, "overrides": overrides, "kw": kw, "records": records, "log": log}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_rows_carry_finite_metrics_with_n_extractor_and_provenance(run):
    spec = load_spec(CASCADE)
    prot = M.PROTOCOLS["smoke"]
    assert [(r["row"]["id"], r["seed"]) for r in run["records"]] == [(rid, s) for rid in ROWS for s in (0, 1)]
    for rid, seed in ((rid, s) for rid in ROWS for s in (0, 1)):
        rec = json.loads(seed_path(run["root"] / "results", spec, "smoke", rid, seed).read_text())
        m = rec["metrics"]
        for key in ("train_step_s", "fps", "fvd", "kvd", "train_step_s_spread", "fps_spread", "fvd_spread",
                    "kvd_spread"):
            assert _finite(m[key]), (rid, key, m[key])
        assert m["train_step_s"] > 0 and m["fps"] > 0
        assert m["fvd_chunks"] == m["kvd_chunks"] == prot.fvd_videos * M.video_frames(4) // 16 == 2
        assert m["fvd_extractor"] == f"{I3D_EXTRACTOR_ID}:fp32"
        assert m["fvd_detail"]["ref_chunks"] == 4  # the smoke holdout: one 65-frame episode
        assert m["fps_detail"]["steps"] == rec["config"]["sampling"]["steps"] and m["fps_detail"]["decode"]
        assert m["threads"] == 1 and m["fps_detail"]["threads"] == 1 and m["device"] == "cpu"
        assert m["train"]["steps"] == rec["config"]["train"]["steps"] == rec["row"]["train_steps"] > 2
        assert m["protocol"]["version"] == M.PROTOCOL_VERSION and m["protocol"]["fvd_videos"] == 2
        assert set(m["tokenizer"]) >= {"config_hash", "psnr", "checkpoint_sha256"}
        assert 0.0 <= m["bc_policy"]["holdout_accuracy"] <= 1.0
        assert rec["provenance"]["machine"] and rec["code_version"]["git_commit"] is not None
    df, k4 = (json.loads(seed_path(run["root"] / "results", spec, "smoke", r, 0).read_text())["metrics"]
              for r in ("df", "k4"))
    assert df["train_step_detail"]["steps_by_len"] == {"8": 3}  # long-only schedule: every batch T2
    assert df["fps_detail"]["steps"] == 64 and k4["fps_detail"]["steps"] == 4
    assert not list(run["root"].rglob("*.tmp"))


def test_table_renders_the_measured_rows(run, capsys):
    assert main(["cascade", "table", "--profile", "smoke", "--results", str(run["root"] / "results"),
                 *run["overrides"]]) == 0
    out = capsys.readouterr().out
    assert "| Diffusion Forcing Transformer |" in out and "| + Shortcut model |" in out
    assert "| + X-Prediction | — |" in out  # not measured here
    assert (run["root"] / "results/ablations/smoke/claims.md").is_file()


def test_rerun_skips_measured_rows_and_stages(run):
    files = sorted((run["root"] / "results/ablations/smoke").glob("*/seed*.json"))
    before = {p: p.stat().st_mtime_ns for p in files}
    log: list[str] = []
    records = run_cascade("smoke", CASCADE, rows=ROWS, log=log.append, **run["kw"])
    assert [r["metrics"] for r in records] == [r["metrics"] for r in run["records"]]
    assert "nothing to do" in log[-1]
    assert {p: p.stat().st_mtime_ns for p in files} == before


def test_shared_stages_reuse_their_outputs_and_the_bc_policy_is_deterministic(run):
    cfg = resolve(load_spec(CASCADE), "smoke", run["overrides"], check=False)[0].config
    work = run["root"] / "work" / "shared"
    ckpts = list(work.glob("tokenizer-*/checkpoints/last.pt"))
    assert len(ckpts) == 1
    mtime = ckpts[0].stat().st_mtime_ns
    from dreamer4.data.episodes import Dataset

    shared = {"dataset": Dataset.open(cfg.path(cfg.data_dir))}
    shared["tokenizer"] = M.tokenizer_stage(cfg, shared, work)
    assert ckpts[0].stat().st_mtime_ns == mtime  # current: not retrained
    policy = BC.bc_policy_stage(cfg, shared, work)  # loaded from its cache
    ds, A = shared["dataset"], policy.num_actions
    examples = BC._bc_examples(ds, ds.select("train"), shared["tokenizer"].latents_dir, A)
    prot = M.PROTOCOLS["smoke"]
    fresh = [BC.train_bc_policy(*examples, A, prot, cfg.seed) for _ in range(2)]
    for name, value in policy.state_dict().items():
        assert torch.equal(value, fresh[0].state_dict()[name]) and torch.equal(value, fresh[1].state_dict()[name])
    z = torch.from_numpy(examples[0][:3])
    acts = [[policy.actor(3, torch.Generator().manual_seed(5))(z, t) for t in range(2)] for _ in range(2)]
    assert all(torch.equal(a, b) for a, b in zip(*acts))  # same generator seed → same actions


def test_sweep_spec_measures_every_point(run, tmp_path):
    spec = tmp_path / "sweep.yaml"
    spec.write_text("version: 1\nexperiment: sweep_smoke\nmetrics: [fvd]\n"
                    "base: {objective.shortcut: true}\n"
                    "sweep: {key: sampling.steps, values: [1, 2]}\n"
                    "rows:\n  - {id: shortcut_forcing, name: Shortcut forcing}\n")
    (record,) = run_cascade("smoke", spec, **run["kw"], log=lambda s: None)  # no `seeds:`: seed 0 only
    points = record["metrics"]["sweep"]
    assert [p["value"] for p in points] == [1, 2]
    assert [p["fps_detail"]["steps"] for p in points] == [1, 2]
    for p in points:
        assert _finite(p["fvd"]) and p["fvd_chunks"] == 2 and p["fvd_extractor"].startswith(I3D_EXTRACTOR_ID)
        assert _finite(p["fps"]) and p["fps"] > 0
    assert _finite(record["metrics"]["train_step_s"])


def test_holdout_chunks_are_evenly_spread_whole_chunks():
    class Info:
        def __init__(self, frames):
            self.frames = frames

    class DS:
        def select(self, split):
            return [Info(40), Info(65)]  # 2 + 4 whole chunks of 16 frames

    chosen, available = M.holdout_chunks(DS(), 4)
    assert available == 6 and chosen == [(0, 0), (1, 0), (1, 16), (1, 48)]
    assert M.holdout_chunks(DS(), 100)[0] == [(0, 0), (0, 16), (1, 0), (1, 16), (1, 32), (1, 48)]
    assert [M.video_frames(c) for c in (4, 16, 32, 192)] == [16, 32, 64, 384]
    assert np.isclose(M._spread([1.0, 2.0, 3.0, 4.0, 5.0]), 2.0 / 1.349)


TIMING = ("train_step_s", "fps", "fps_spread", "train_step_s_spread", "train_step_detail", "fps_detail", "train",
          "fvd_detail", "tokenizer")


def _untimed(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k not in TIMING}


def test_a_rerun_into_fresh_folders_is_bit_identical_apart_from_timings(run, tmp_path):
    """Same config + seed + code on one machine ⇒ the same numbers: a fresh tokenizer, BC policy and
    row (seed 1), all retrained from scratch in new folders, reproduce FVD/KVD and the weights exactly."""
    fresh = dict(run["kw"], results_root=tmp_path / "results", work_dir=tmp_path / "work")
    (again,) = run_cascade("smoke", CASCADE, rows=["df"], seeds=[1], log=lambda s: None, **fresh)
    (first,) = [r for r in run["records"] if r["row"]["id"] == "df" and r["seed"] == 1]
    assert _untimed(again["metrics"]) == _untimed(first["metrics"])
    # the tokenizer was retrained from scratch: its holdout scores are bit-identical (its checkpoint file is
    # not, since it records the run's wall time)
    for key in ("psnr", "ssim", "lpips"):
        assert again["metrics"]["tokenizer"][key] == first["metrics"]["tokenizer"][key]
    assert again["metrics"]["train"]["holdout_loss"] == first["metrics"]["train"]["holdout_loss"]
    assert again["config_hash"] == first["config_hash"]
    # the suite's own reproducibility check: the fresh folder beside the first run's
    from dreamer4.report.reproduce import compare

    text, summary = compare(CASCADE, "smoke", tmp_path / "results", run["kw"]["results_root"], run["overrides"])
    assert "| df | fvd |" in text and "| df | kvd |" in text and text.count("(bit-identical)") >= 2
    assert summary["rows"] == 1 and not {"df.fvd", "df.kvd"} & set(summary["differ"])


def test_retime_replaces_the_runs_fps_and_the_table_says_so(run):
    """`cascade retime` times k4 seed 0 again from its checkpoint; the tables read that FPS (the measured
    record is not edited), other rows and metrics keep theirs; a pair with no checkpoint is a one-line error."""
    from dreamer4.experiments.cascade import MeasureError
    from dreamer4.experiments.results import fps_path, load_results
    from dreamer4.experiments.retime import retime

    spec = load_spec(CASCADE)
    path = seed_path(run["root"] / "results", spec, "smoke", "k4", 0)
    before = path.read_text()
    (out,) = retime("smoke", CASCADE, ["k4"], results_root=run["root"] / "results", seeds=[0], rounds=2,
                    overrides=run["overrides"], work_dir=run["root"] / "work", log=lambda s: None)
    assert out == fps_path(path) and path.read_text() == before
    again = json.loads(out.read_text())
    rounds = again["metrics"]["fps_detail"]["rounds"]
    assert len(rounds) == 2 and again["metrics"]["fps"] == pytest.approx(sum(rounds) / 2)  # median of two
    assert again["config_hash"] == json.loads(before)["config_hash"] and again["metrics"]["fps"] > 0
    rows = resolve(spec, "smoke", run["overrides"], check=False)
    by_seed, _ = load_results(spec, "smoke", rows, run["root"] / "results")
    k4 = by_seed["k4"][0]
    assert k4["metrics"]["fps"] == again["metrics"]["fps"] and k4["retimed"]["file"] == str(out)
    assert k4["metrics"]["fvd"] == json.loads(before)["metrics"]["fvd"]  # only the FPS moves
    assert "retimed" not in by_seed["k4"][1] and "retimed" not in by_seed["df"][0]
    from dreamer4.report.tables import build

    table, _, _ = build(spec, "smoke", run["root"] / "results", run["overrides"])
    assert any("re-timed after training" in n and "1 of 3 rows" in n for n in table.notes)
    with pytest.raises(MeasureError, match="rounds=0"):
        retime("smoke", CASCADE, ["k4"], results_root=run["root"] / "results", rounds=0, overrides=run["overrides"])
    with pytest.raises(MeasureError, match="no checkpoint for row 'k4' seed 0"):
        retime("smoke", CASCADE, ["k4"], results_root=run["root"] / "results", seeds=[0],
               overrides=run["overrides"], work_dir=run["root"] / "elsewhere", log=lambda s: None)
    fps_path(path).unlink()  # leave the module's results as the other tests expect them
