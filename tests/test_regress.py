"""Regression gates (`dreamer4.experiments.regress`): the gate logic on hand-made baseline and result
files (passes on its own baseline and within tolerance, fails on a planted FPS drop or FVD rise, refuses
stale or missing baselines with the command that makes them), the FPS normalisation, the per-seed FVD
baseline's bookkeeping with a fake measure, and the real FPS measurement at the smoke profile (speed not
asserted)."""

import json
import statistics

import pytest
import torch

from dreamer4.cli import main
from dreamer4.experiments import fps as F
from dreamer4.experiments import regress as R
from dreamer4.experiments.cascade import Stage, make_record, result_path, run_cascade
from dreamer4.experiments.results import seed_path
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import load_spec
from dreamer4.io import atomic_write_json

PROFILE = "smoke"


# --------------------------------------------------------------------------- fps


def _measured(fps_normalized=0.5, **kw):
    """A `measure_fps`-shaped result (only what the gate reads)."""
    return {"gate": "fps", "fps_normalized": fps_normalized, "fps": 40.0, "reference_s": fps_normalized / 40.0,
            "profile": PROFILE, "steps": 4, "decode": True, "threads": 1, "device": "cpu",
            "reference": dict(F.REFERENCE), "model_hash": "abc123", **kw}


def _write_bench_json(path, info):
    """What `pytest --benchmark-json` writes for benchmarks/test_bench_regress.py (fields trimmed)."""
    path.write_text(json.dumps({"machine_info": {}, "commit_info": {"id": "x"}, "datetime": "2026-01-01T00:00:00",
                                "version": "5.3.1", "benchmarks": [
                                    {"name": "test_other", "extra_info": {}, "stats": {}},
                                    {"name": "test_fps_normalized", "extra_info": info, "stats": {"median": 6.0}}]}))
    return path


def test_normalized_fps_brackets_each_repeat_with_the_reference_timings_around_it():
    assert F.normalized_fps([10.0, 20.0], [0.1, 0.3, 0.1]) == pytest.approx([10 * 0.2, 20 * 0.2])
    # a machine twice as slow halves FPS and doubles the reference seconds: the number is unchanged
    fps, ref = [40.0, 44.0, 38.0], [0.010, 0.011, 0.012, 0.010]
    slow = F.normalized_fps([f / 2 for f in fps], [2 * r for r in ref])
    assert slow == pytest.approx(F.normalized_fps(fps, ref))
    with pytest.raises(ValueError, match="bracketing"):
        F.normalized_fps([1.0, 2.0], [0.1, 0.1])


def test_fps_gate_passes_on_its_baseline_and_within_tolerance_fails_on_a_planted_drop(tmp_path):
    baseline = R.read_fps_baseline(_write_bench_json(tmp_path / "b.json", _measured(0.5)))
    assert baseline["fps_normalized"] == 0.5 and baseline["datetime"] == "2026-01-01T00:00:00"
    assert R.judge_fps(_measured(0.5), baseline).status == "pass"
    assert R.judge_fps(_measured(0.5 * 0.9), baseline).status == "pass"  # −10%: within −15%
    assert R.judge_fps(_measured(0.5 * 1.4), baseline).status == "pass"  # faster is never a regression
    for drop in (0.84, 0.7):
        gate = R.judge_fps(_measured(0.5 * drop), baseline)
        assert gate.status == "fail" and gate.code == 1, gate
        assert "REGRESSION" in gate.message and "vs baseline 0.500" in gate.message and "tolerance -15%" in gate.message
    assert f"{100 * (0.7 - 1):+.1f}%" in R.judge_fps(_measured(0.35), baseline).message


def test_fps_gate_refuses_a_baseline_made_for_other_inputs(tmp_path):
    baseline = R.read_fps_baseline(_write_bench_json(tmp_path / "b.json", _measured(0.5)))
    for change in ({"threads": 2}, {"model_hash": "other"}, {"steps": 2},
                   {"reference": {**F.REFERENCE, "passes": 16}}):
        gate = R.judge_fps(_measured(0.5, **change), baseline)
        assert gate.status == "missing" and gate.code == 2
        assert next(iter(change)) in gate.message and "make regress-baseline PROFILE=smoke" in gate.message


def test_fps_cli_exit_codes_and_missing_baseline_message(tmp_path, monkeypatch, capsys):
    path = _write_bench_json(tmp_path / "smoke-fps.json", _measured(0.5))
    monkeypatch.setattr(R, "measure_fps", lambda profile, threads, overrides: _measured(0.5 * 0.7))
    with pytest.raises(SystemExit) as e:
        main(["regress", "fps", "--profile", PROFILE, "--baseline", str(path)])
    assert e.value.code == 1 and "REGRESSION" in capsys.readouterr().err
    monkeypatch.setattr(R, "measure_fps", lambda profile, threads, overrides: _measured(0.48))
    assert main(["regress", "fps", "--profile", PROFILE, "--baseline", str(path)]) == 0
    assert "pass" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(["regress", "fps", "--profile", PROFILE, "--baseline", str(tmp_path / "none.json")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no FPS baseline" in err and "make regress-baseline PROFILE=smoke" in err
    (tmp_path / "bad.json").write_text(json.dumps({"benchmarks": [{"name": "x", "extra_info": {}}]}))
    assert R.fps_gate(PROFILE, tmp_path / "bad.json").status == "missing"
    assert R.fps_gate("paper").status == "missing"


def test_measure_fps_runs_at_the_smoke_profile():
    threads = torch.get_num_threads()
    m = F.measure_fps(PROFILE, prot=F.FPSProtocol(frames=1, repeats=2, ref_runs=1))
    assert torch.get_num_threads() == threads  # restored
    assert m["fps"] > 0 and m["reference_s"] > 0 and m["steps"] == 4 and m["decode"] and m["threads"] == 1
    assert len(m["fps_repeats"]) == 2 and len(m["reference_s_repeats"]) == 3
    assert m["fps_normalized"] == pytest.approx(statistics.median(
        F.normalized_fps(m["fps_repeats"], m["reference_s_repeats"])))
    assert json.loads(json.dumps(m)) == m  # goes into pytest-benchmark's extra_info as is
    assert R.judge_fps(m, m).status == "pass"


# --------------------------------------------------------------------------- fvd


@pytest.fixture(scope="module")
def final_row():
    spec = load_spec(R.CASCADE)
    return spec, resolve(spec, PROFILE)[-1].at_seed(spec.seeds_at(PROFILE)[0])  # the gate reads the first seed


def _result(root, spec, row, fvd, chunks=2):
    metrics = {"train_step_s": 1.0, "fps": 10.0, "fvd": fvd, "fvd_chunks": chunks, "fvd_extractor": "i3d:test",
               "kvd": 0.5, "kvd_chunks": chunks}
    atomic_write_json(seed_path(root, spec, PROFILE, row.id, row.config.seed),
                      make_record(spec, PROFILE, row, metrics, 1.0, seed=row.config.seed))


def _baseline(root, spec, row, fvds, fields=None):
    data = {"baseline_format": 1, "row": row.id, "config_hash": row.config_hash, "spec": {"version": spec.version},
            "fvd_chunks": 2, "fvd_extractor": "i3d:test",
            "seeds": [{"seed": k, "fvd": f} for k, f in enumerate(fvds)]}
    data.update(fields or {})
    atomic_write_json(R.fvd_baseline_path(spec, PROFILE, root), data)


def test_fvd_threshold_is_mean_plus_max_of_two_sigma_and_five_percent():
    assert R.fvd_threshold(100.0, 4.0) == 108.0  # 2σ = 8 > 5
    assert R.fvd_threshold(100.0, 1.0) == 105.0  # the 5% floor


def test_fvd_gate_passes_within_the_seed_spread_and_fails_on_a_planted_rise(tmp_path, final_row):
    spec, row = final_row
    _baseline(tmp_path, spec, row, [96.0, 100.0, 104.0])  # mean 100, std 4 → limit 108
    for fvd, status in ((100.0, "pass"), (96.0, "pass"), (107.9, "pass"), (108.5, "fail"), (150.0, "fail")):
        _result(tmp_path, spec, row, fvd)
        gate = R.fvd_gate(PROFILE, results_root=tmp_path)
        assert gate.status == status, (fvd, gate)
    assert "REGRESSION" in gate.message and "FVD 150.00 (N=2) vs baseline 100.00 ± 4.00" in gate.message
    assert "limit 108.00" in gate.message
    _baseline(tmp_path, spec, row, [99.5, 100.0, 100.5])  # std 0.5: the 5% floor → limit 105
    _result(tmp_path, spec, row, 104.0)
    assert R.fvd_gate(PROFILE, results_root=tmp_path).status == "pass"
    _result(tmp_path, spec, row, 106.0)
    with pytest.raises(SystemExit) as e:
        main(["regress", "fvd", "--profile", PROFILE, "--results", str(tmp_path)])
    assert e.value.code == 1


def test_fvd_gate_missing_or_stale_inputs_name_the_command(tmp_path, final_row, capsys):
    spec, row = final_row
    gate = R.fvd_gate(PROFILE, results_root=tmp_path)
    assert gate.status == "missing" and f"dreamer4 cascade run --profile smoke --rows {row.id}" in gate.message
    _result(tmp_path, spec, row, 100.0)
    with pytest.raises(SystemExit) as e:
        main(["regress", "fvd", "--profile", PROFILE, "--results", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no FVD baseline" in err and R.fvd_baseline_command(PROFILE) in err
    for stale in ({"config_hash": "0123456789ab"}, {"fvd_chunks": 64}, {"spec": {"version": 99}}):
        _baseline(tmp_path, spec, row, [96.0, 100.0, 104.0], stale)
        gate = R.fvd_gate(PROFILE, results_root=tmp_path)
        assert gate.status == "missing" and "other inputs" in gate.message, stale
    _baseline(tmp_path, spec, row, [96.0, 100.0])
    assert "at least 3 needed" in R.fvd_gate(PROFILE, results_root=tmp_path).message


def test_exit_code_prefers_a_regression_over_missing_inputs():
    g = {s: R.Gate("x", s, "") for s in ("pass", "fail", "missing")}
    assert R.exit_code([g["pass"], g["pass"]]) == 0
    assert R.exit_code([g["pass"], g["missing"]]) == 2
    assert R.exit_code([g["missing"], g["fail"]]) == 1


def test_baseline_fvd_measures_each_seed_apart_and_writes_mean_and_std(tmp_path, final_row):
    spec, row = final_row
    overrides = [f"runs_dir={tmp_path}/runs", f"data_dir={tmp_path}/data"]
    calls, probes = [], []

    def measure(r, shared, out_dir):
        calls.append((r.config.seed, out_dir))
        return {"train_step_s": 1.0, "fps": 1.0, "fvd": 100.0 + 2 * r.config.seed, "fvd_chunks": 2,
                "fvd_extractor": "i3d:test", "kvd": 0.1, "kvd_chunks": 2}

    stages = [Stage("probe", lambda cfg, shared, work: probes.append((cfg.seed, work)), ("seed",))]
    kw = dict(overrides=overrides, results_root=tmp_path / "results", measure=measure, stages=stages,
              log=lambda s: None)
    base = R.baseline_fvd(PROFILE, [0, 1, 2], **kw)
    assert [s["fvd"] for s in base["seeds"]] == [100.0, 102.0, 104.0]
    assert base["mean"] == 102.0 and base["std"] == 2.0 and base["n"] == 3 and base["row"] == row.id
    assert base["gate"]["threshold"] == R.fvd_threshold(102.0, 2.0)
    # the row's main result is never written; each seed has its own results root and work folder
    main_cfg = resolve(spec, PROFILE, overrides)[-1]
    assert base["config_hash"] == main_cfg.config_hash == base["seeds"][0]["config_hash"]
    assert not result_path(tmp_path / "results", spec, PROFILE, row.id).exists()
    for k in range(3):
        seed_root = tmp_path / "results" / "ablations" / PROFILE / "seeds" / f"seed{k}"
        assert seed_path(seed_root, spec, PROFILE, row.id, k).is_file()
    assert [(s, o.parent) for s, o in calls] == [(k, tmp_path / "runs" / "regress" / f"seed{k}") for k in range(3)]
    # shared stages: the profile's seed, the main cascade's shared folder
    assert probes == [(0, tmp_path / "runs" / "shared")] * 3
    saved = json.loads(R.fvd_baseline_path(spec, PROFILE, tmp_path / "results").read_text())
    assert saved["mean"] == 102.0 and saved["provenance"]["git_commit"] is not None
    # resumable: a rerun measures nothing; the gate reads the file
    R.baseline_fvd(PROFILE, [0, 1, 2], **kw)
    assert len(calls) == 3
    run_cascade(PROFILE, R.CASCADE, [row.id], measure, stages=stages, overrides=overrides,
                results_root=tmp_path / "results", log=lambda s: None)  # the main result: seed 0 → FVD 100
    assert R.fvd_gate(PROFILE, results_root=tmp_path / "results", overrides=overrides).status == "pass"
    # reseeded shared stages run per seed in the seed's own work folder
    probes.clear()
    R.baseline_fvd(PROFILE, [3, 4, 5], **{**kw, "results_root": tmp_path / "r2"}, reseed_shared=True)
    assert probes == [(k, tmp_path / "runs" / "regress" / f"seed{k}" / "shared") for k in (3, 4, 5)]
    with pytest.raises(ValueError, match="at least 3 seeds"):
        R.baseline_fvd(PROFILE, [0, 1], **kw)


def test_baseline_fvd_cli_takes_overrides_after_the_seeds(monkeypatch):
    got = {}
    monkeypatch.setattr(R, "baseline_fvd", lambda profile, seeds, spec, row, overrides, results, reseed_shared:
                        got.update(profile=profile, seeds=seeds, overrides=overrides, reseed=reseed_shared))
    assert main(["regress", "baseline-fvd", "--profile", PROFILE, "--seeds", "0", "1", "2", "runs_dir=/x",
                 "--reseed-shared"]) == 0
    assert got == {"profile": PROFILE, "seeds": [0, 1, 2], "overrides": ["runs_dir=/x"], "reseed": True}
    with pytest.raises(SystemExit) as e:
        main(["regress", "baseline-fvd", "--profile", PROFILE, "--seeds", "0", "one"])
    assert e.value.code == 2
