"""The cascade runner: per-(row, seed) result files, skip-and-resume, shared stages, metric contract,
parallel seed jobs.

A fake measure stands in for training: its numbers are a function of the row's config plus a draw
from torch's RNG (so the runner's per-row seeding is what makes a resumed run equal an
uninterrupted one)."""

import json

import pytest
import torch

from dreamer4.cli import main
from dreamer4.config import REPO_ROOT
from dreamer4.experiments.cascade import (
    MeasureError,
    Placeholder,
    Stage,
    placeholder_measure,
    claim,
    run_cascade,
)
from dreamer4.experiments.results import seed_path
from dreamer4.experiments.spec import load_spec

CASCADE = REPO_ROOT / "ablations" / "cascade.yaml"
NFE = REPO_ROOT / "ablations" / "nfe.yaml"


class FakeMeasure:
    def __init__(self, fail_at=None):
        self.calls, self.fail_at = [], fail_at

    def __call__(self, row, shared, out_dir):
        if row.id == self.fail_at:
            raise KeyboardInterrupt(f"killed during {row.id}")
        self.calls.append(row.id)
        shared["progress"]("train", 0.5)
        c = row.config
        noise = torch.rand(()).item()  # depends on the runner's seeding
        steps = c.sampling.steps
        return {"train_step_s": 0.1 * c.dynamics.spatial_tokens + noise, "fps": 100.0 / (steps + 1),
                "fvd": 300.0 / (1 + row.index) + noise, "fvd_chunks": 8, "fvd_extractor": "fake-i3d",
                "kvd": 1.0 + noise, "kvd_chunks": 8, "seed": c.seed, "loader_seed": c.loader.seed,
                "shared": sorted(k for k in shared if k != "progress")}


def stage_counter(calls):
    def run(cfg, shared, work_dir):
        calls.append(cfg.profile)
        return "dataset-handle"

    return (Stage("data", run, ("collect", "tokenizer")),)


def metrics_of(root, spec, ids, seeds=(0, 1)):
    out = {}
    for rid in ids:
        for seed in seeds:
            rec = json.loads(seed_path(root, spec, "smoke", rid, seed).read_text())
            out[rid, seed] = (rec["metrics"], rec["config_hash"], rec["spec"]["version"])
    return out


def test_run_writes_one_self_describing_file_per_row(tmp_path):
    calls, log = [], []
    measure = FakeMeasure()
    records = run_cascade("smoke", CASCADE, rows=["df", "k4"], measure=measure, stages=stage_counter(calls),
                          results_root=tmp_path / "results", work_dir=tmp_path / "work", log=log.append)
    assert [(r["row"]["id"], r["seed"]) for r in records] == [("df", 0), ("df", 1), ("k4", 0), ("k4", 1)]
    assert measure.calls == ["df", "df", "k4", "k4"]
    assert calls == ["smoke"]  # the shared stage ran once
    rec = json.loads((tmp_path / "results/ablations/smoke/df/seed1.json").read_text())
    assert rec["metrics"]["shared"] == ["data"] and rec["seed"] == 1
    assert rec["metrics"]["seed"] == rec["metrics"]["loader_seed"] == 1 == rec["config"]["seed"]
    assert rec["spec"] == {"path": "ablations/cascade.yaml", "version": 2}
    assert rec["row"]["train_steps"] == rec["config"]["train"]["steps"] and rec["row"]["flops_per_step"] > 0
    assert rec["provenance"]["precision"]["resolved"] in ("fp32", "bf16")
    assert rec["config"]["sampling"]["steps"] == 64 and len(rec["config_hash"]) == 12
    assert rec["row"]["name"] == "Diffusion Forcing Transformer" and rec["row"]["parent"] is None
    assert rec["row"]["diff"]["sampling.steps"] == [2, 64]
    assert rec["paper"] == {"train_step_s": 9.8, "fps": 0.8, "fvd": 306}
    assert "git_commit" in rec["code_version"] and "machine" in rec["provenance"]
    assert not list((tmp_path / "results").rglob("*.tmp"))
    text = "\n".join(log)
    assert "row 1/4 seed 0 df (Diffusion Forcing Transformer): start" in text
    assert "train 50%" in text and "ETA" in text


def test_interrupted_run_resumes_and_matches_an_uninterrupted_one(tmp_path):
    spec = load_spec(CASCADE)
    full = FakeMeasure()
    run_cascade("smoke", CASCADE, measure=full, stages=(), results_root=tmp_path / "a", work_dir=tmp_path / "w",
                log=lambda s: None)
    assert full.calls == [rid for rid in spec.ids for _ in (0, 1)]

    killed = FakeMeasure(fail_at="alt_lengths")  # row 7 of 13
    with pytest.raises(KeyboardInterrupt):
        run_cascade("smoke", CASCADE, measure=killed, stages=(), results_root=tmp_path / "b",
                    work_dir=tmp_path / "w", log=lambda s: None)
    done = sorted(p.parent.name for p in (tmp_path / "b/ablations/smoke").glob("*/seed*.json"))
    assert done == sorted(rid for rid in spec.ids[:6] for _ in (0, 1))

    resumed = FakeMeasure()
    run_cascade("smoke", CASCADE, measure=resumed, stages=(), results_root=tmp_path / "b", work_dir=tmp_path / "w",
                log=lambda s: None)
    assert resumed.calls == [rid for rid in spec.ids[6:] for _ in (0, 1)]  # finished pairs were not re-measured
    assert metrics_of(tmp_path / "b", spec, spec.ids) == metrics_of(tmp_path / "a", spec, spec.ids)

    again, log = FakeMeasure(), []
    run_cascade("smoke", CASCADE, measure=again, stages=stage_counter(calls := []), results_root=tmp_path / "b",
                log=log.append)
    assert again.calls == [] and calls == []  # nothing to do: not even the shared stages run
    assert "nothing to do" in log[-1]


def test_config_or_version_changes_re_measure(tmp_path):
    root = tmp_path / "r"
    kw = dict(stages=(), results_root=root, work_dir=tmp_path / "w", log=lambda s: None)
    run_cascade("smoke", CASCADE, rows=["df", "k4"], measure=FakeMeasure(), **kw)
    m = FakeMeasure()
    run_cascade("smoke", CASCADE, rows=["df", "k4"], measure=m, overrides=["optim.lr=0.001"], **kw)
    assert m.calls == ["df", "df", "k4", "k4"]  # every row's config hash changed
    bumped = tmp_path / "cascade_v3.yaml"
    bumped.write_text(CASCADE.read_text().replace("version: 2", "version: 3", 1))
    m = FakeMeasure()
    run_cascade("smoke", bumped, rows=["k4"], measure=m, overrides=["optim.lr=0.001"], seeds=[1], **kw)
    assert m.calls == ["k4"]  # one seed asked for
    assert json.loads((root / "ablations/smoke/k4/seed1.json").read_text())["spec"]["version"] == 3
    with pytest.raises(Exception, match=r"seeds \[7\] are not among the spec's seeds \[0, 1\]"):
        run_cascade("smoke", CASCADE, rows=["k4"], measure=m, seeds=[7], **kw)


def test_placeholders_refuse_before_any_work(tmp_path):
    calls = []
    with pytest.raises(NotImplementedError, match="cascade measurement issue"):
        run_cascade("smoke", CASCADE, rows=["df"], measure=placeholder_measure, stages=stage_counter(calls),
                    results_root=tmp_path, log=lambda s: None)
    stages = stage_counter(calls) + (Stage("bc", Placeholder("stage bc", "issue X"), ()),)
    with pytest.raises(NotImplementedError, match="stage bc is not implemented yet: provided by issue X"):
        run_cascade("smoke", CASCADE, rows=["df"], measure=FakeMeasure(), stages=stages, results_root=tmp_path,
                    log=lambda s: None)
    assert calls == [] and not list(tmp_path.rglob("*.json"))


def test_bad_metrics_write_nothing(tmp_path):
    def no_n(row, shared, out_dir):
        return {"train_step_s": 1.0, "fps": 2.0, "fvd": 3.0, "fvd_extractor": "x", "kvd": 0.1, "kvd_chunks": 4}

    with pytest.raises(MeasureError, match="fvd_chunks"):
        run_cascade("smoke", CASCADE, rows=["df"], measure=no_n, stages=(), results_root=tmp_path,
                    work_dir=tmp_path / "w", log=lambda s: None)
    with pytest.raises(MeasureError, match="'fps' must be a finite number"):
        run_cascade("smoke", CASCADE, rows=["df"], measure=lambda *a: {**no_n(*a), "fvd_chunks": 4, "fps": float("nan")},
                    stages=(), results_root=tmp_path, work_dir=tmp_path / "w", log=lambda s: None)
    assert not list(tmp_path.rglob("*.json"))


def test_shared_stage_sections_must_agree_across_rows(tmp_path):
    stages = (Stage("data", lambda *a: None, ("sampling",)),)  # rows differ in sampling.steps
    with pytest.raises(MeasureError, match=r"shared stage 'data'.*sampling.steps"):
        run_cascade("smoke", CASCADE, rows=["df", "k4"], measure=FakeMeasure(), stages=stages,
                    results_root=tmp_path, log=lambda s: None)


def test_sweep_spec_measures_each_row_once_with_all_points(tmp_path):
    def measure(row, shared, out_dir):
        return {"sweep": [{"value": p.value, "fvd": 100.0 / p.config.sampling.steps, "fvd_chunks": 4,
                           "fvd_extractor": "fake"} for p in row.sweep]}

    records = run_cascade("smoke", NFE, measure=measure, stages=(), results_root=tmp_path, work_dir=tmp_path / "w",
                          log=lambda s: None)
    assert [r["row"]["id"] for r in records] == ["shortcut_forcing"] * 2 + ["diffusion_forcing"] * 2
    assert records[0]["sweep"] == {"key": "sampling.steps", "values": [1, 2, 4, 8, 16, 32, 64]}
    with pytest.raises(MeasureError, match="sweep values"):
        run_cascade("smoke", NFE, measure=lambda r, s, o: {"sweep": measure(r, s, o)["sweep"][:3]}, stages=(),
                    results_root=tmp_path / "x", work_dir=tmp_path / "w", log=lambda s: None)


def test_cli_cascade_run_with_a_plugged_measure_then_table(tmp_path, capsys, monkeypatch):
    import sys
    import types

    mod = types.ModuleType("fake_measure_mod")
    mod.measure = FakeMeasure()
    monkeypatch.setitem(sys.modules, "fake_measure_mod", mod)
    monkeypatch.setattr("dreamer4.experiments.cascade.DEFAULT_STAGES", ())
    results = str(tmp_path / "results")
    monkeypatch.chdir(tmp_path)  # rows' work folders go to ./runs
    assert main(["cascade", "run", "--profile", "smoke", "--rows", "df,k4", "--rows", "shortcut",
                 "--results", results, "--measure", "fake_measure_mod:measure"]) == 0
    assert mod.measure.calls == ["df", "df", "k4", "k4", "shortcut", "shortcut"]
    assert main(["cascade", "table", "--profile", "smoke", "--results", results]) == 0
    out = capsys.readouterr().out
    assert "| + Shortcut model |" in out and "| + X-Prediction | — |" in out
    for name in ("table.md", "table.csv", "table.tex", "claims.md"):
        assert (tmp_path / "results/ablations/smoke" / name).is_file()


def test_cli_cascade_run_placeholder_exits_3(tmp_path, capsys, monkeypatch):
    # A run refuses to start while any stage or the measure is still a placeholder.
    from dreamer4.experiments import cascade

    monkeypatch.setattr(cascade, "DEFAULT_MEASURE", cascade.placeholder_measure)
    with pytest.raises(SystemExit) as e:
        main(["cascade", "run", "--profile", "smoke", "--rows", "df", "--results", str(tmp_path)])
    assert e.value.code == 3
    assert "not implemented yet" in capsys.readouterr().err


def test_claimed_pairs_are_measured_by_one_process_only(tmp_path):
    """The work queue of `--jobs`: a pair another process claimed is skipped (and left out of the
    records); the claim is exclusive."""
    queue = tmp_path / "claims"
    queue.mkdir()
    assert claim(queue, "k4", 1) and not claim(queue, "k4", 1)
    measure, log = FakeMeasure(), []
    records = run_cascade("smoke", CASCADE, rows=["df", "k4"], measure=measure, stages=(), claims=queue,
                          results_root=tmp_path / "results", work_dir=tmp_path / "w", log=log.append)
    assert measure.calls == ["df", "df", "k4"]
    assert [(r["row"]["id"], r["seed"]) for r in records] == [("df", 0), ("df", 1), ("k4", 0)]
    assert "row k4 seed 1: measured by another job" in "\n".join(log)
    assert sorted(p.name for p in queue.iterdir()) == ["df@0", "df@1", "k4@0", "k4@1"]


def test_cli_jobs_measure_seeds_in_parallel_processes_equal_to_one_process(tmp_path, monkeypatch):
    """`--jobs 2`: the shared stages once, then two processes sharing the pairs; same files as one process."""
    import sys

    (tmp_path / "fake_measure_par.py").write_text(
        "import torch\n"
        "def measure(row, shared, out_dir):\n"
        "    noise = torch.rand(()).item()\n"
        "    return {'train_step_s': 1.0 + noise, 'fps': 2.0, 'fvd': 3.0 + row.index, 'fvd_chunks': 4,\n"
        "            'fvd_extractor': 'fake', 'kvd': 0.1, 'kvd_chunks': 4}\n"
        "STAGES = ()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + ":" + str(REPO_ROOT))
    monkeypatch.chdir(tmp_path)
    common = ["cascade", "run", "--profile", "smoke", "--rows", "df", "--measure", "fake_measure_par:measure",
              "--stages", "fake_measure_par:STAGES"]
    assert main([*common, "--results", str(tmp_path / "one")]) == 0
    assert main([*common, "--results", str(tmp_path / "par"), "--jobs", "2"]) == 0
    spec = load_spec(CASCADE)
    one, par = metrics_of(tmp_path / "one", spec, ["df"]), metrics_of(tmp_path / "par", spec, ["df"])
    assert one == par
    del sys.modules["fake_measure_par"]
