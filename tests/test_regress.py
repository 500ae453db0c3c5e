"""Regression gates (`dreamer4.experiments.regress`), FPS side: the gate logic on hand-made baselines
(passes on its own baseline and within tolerance, fails on a planted drop, refuses stale or missing
baselines and unknown machine classes with the command that makes them), the FPS normalisation, the real
measurement at the smoke profile (speed not asserted), and that the committed baselines are current for
their profile's model. The quality gate is tested in tests/test_quality_gate.py."""

import json
import statistics

import pytest
import torch

from dreamer4.cli import main
from dreamer4.config_load import load_config
from dreamer4.experiments import fps as F
from dreamer4.experiments import regress as R

PROFILE = "smoke"


# --------------------------------------------------------------------------- fps


def _measured(fps_normalized=0.5, **kw):
    """A `measure_fps`-shaped result (only what the gate reads)."""
    return {"gate": "fps", "fps_normalized": fps_normalized, "fps": 40.0, "reference_s": fps_normalized / 40.0,
            "profile": PROFILE, "steps": 4, "decode": True, "threads": 1, "device": "cpu",
            "reference": dict(F.REFERENCE), "model_hash": "abc123", "machine_class": F.machine_class(), **kw}


def _write_bench_json(path, info):
    """What `write_fps_baseline` writes (provenance trimmed)."""
    path.write_text(json.dumps({"baseline_format": R.BASELINE_FORMAT, "gate": "fps", "measurement": info,
                                "created": "2026-01-01T00:00:00", "provenance": {}}))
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
    assert baseline["fps_normalized"] == 0.5 and baseline["created"] == "2026-01-01T00:00:00"
    assert R.judge_fps(_measured(0.5), baseline).status == "pass"
    tol = R.FPS_TOLERANCE
    assert R.judge_fps(_measured(0.5 * (1 - tol + 0.02)), baseline).status == "pass"  # just within the tolerance
    assert R.judge_fps(_measured(0.5 * 1.4), baseline).status == "pass"  # faster is never a regression
    for drop in (1 - tol - 0.01, 0.5):
        gate = R.judge_fps(_measured(0.5 * drop), baseline)
        assert gate.status == "fail" and gate.code == 1, gate
        assert "REGRESSION" in gate.message and "vs baseline 0.500" in gate.message
        assert f"tolerance -{100 * tol:.0f}%" in gate.message
    assert f"{100 * (0.5 - 1):+.1f}%" in R.judge_fps(_measured(0.25), baseline).message


def test_fps_gate_refuses_a_baseline_made_for_other_inputs(tmp_path):
    baseline = R.read_fps_baseline(_write_bench_json(tmp_path / "b.json", _measured(0.5)))
    for change in ({"threads": 2}, {"model_hash": "other"}, {"steps": 2}, {"machine_class": "x86_64-other"},
                   {"reference": {**F.REFERENCE, "passes": 16}}):
        gate = R.judge_fps(_measured(0.5, **change), baseline)
        assert gate.status == "missing" and gate.code == 2
        assert next(iter(change)) in gate.message and "make regress-baseline PROFILE=smoke" in gate.message


def test_fps_cli_exit_codes_and_missing_baseline_message(tmp_path, monkeypatch, capsys):
    path = _write_bench_json(tmp_path / "smoke-fps.json", _measured(0.5))
    monkeypatch.setattr(R, "measure_fps", lambda profile, threads, overrides: _measured(0.5 * 0.5))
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
    assert "not of baseline format" in R.fps_gate(PROFILE, tmp_path / "bad.json").message
    assert R.fps_gate("paper").status == "missing"


def test_an_unknown_machine_class_is_refused_with_the_command(monkeypatch, tmp_path):
    monkeypatch.setattr(R, "machine_class", lambda: "riscv64-default-unknown")
    gate = R.fps_gate("small")
    assert gate.status == "missing" and gate.code == 2
    assert "no FPS baseline for this machine class riscv64-default-unknown" in gate.message
    assert "baselines exist for: " in gate.message and "make regress-baseline PROFILE=small" in gate.message


def test_write_fps_baseline_round_trips(monkeypatch, tmp_path):
    values = iter([0.50, 0.40, 0.45])  # the baseline is the median measurement
    monkeypatch.setattr(R, "measure_fps", lambda profile, threads, overrides: _measured(next(values)))
    data = R.write_fps_baseline(PROFILE, tmp_path / "b.json", log=lambda s: None)
    assert data["measurement"]["fps_normalized"] == 0.45 and data["provenance"]
    assert data["fps_normalized_measurements"] == [0.40, 0.45, 0.50]
    assert R.judge_fps(_measured(0.45), R.read_fps_baseline(tmp_path / "b.json")).status == "pass"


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


# --------------------------------------------------------------------------- committed baselines


def test_committed_fps_baselines_are_current_for_their_profile_model():
    """A change that alters a profile's model (its config sections, K, the reference workload) must
    refresh that profile's FPS baselines in the same commit: they would be refused as stale."""
    files = sorted(R.BASELINES.glob("*-fps-*.json"))
    assert any(f.name.startswith("small-fps-") for f in files), "no FPS baseline for the small profile"
    for f in files:
        b = R.read_fps_baseline(f)
        profile = b["profile"]
        current = {"model_hash": F.model_hash(load_config(profile)), "steps": F.FPS_STEPS,
                   "reference": F.REFERENCE, "decode": True, "profile": f.name.split("-fps-")[0],
                   "machine_class": f.name.split("-fps-")[1][:-5]}
        stale = [f"{k} {b.get(k)!r} → {v!r}" for k, v in current.items() if b.get(k) != v]
        assert not stale, f"{f.name} is stale ({'; '.join(stale)}): run `{R.fps_baseline_command(profile)}`"


def test_exit_code_prefers_a_regression_over_missing_inputs():
    g = {s: R.Gate("x", s, "") for s in ("pass", "fail", "missing")}
    assert R.exit_code([g["pass"], g["pass"]]) == 0
    assert R.exit_code([g["pass"], g["missing"]]) == 2
    assert R.exit_code([g["missing"], g["fail"]]) == 1
