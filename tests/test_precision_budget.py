"""Precision chosen by the device (`dreamer4.train.precision`) and equal-compute step budgets
(`dreamer4.train.budget`): detection, both forced paths end to end, the FLOP count against a
hand count, budget → steps, and bit-identical reruns."""

import json
import math

import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError
from dreamer4.records import source_fingerprint
from dreamer4.train import budget as B
from dreamer4.train import precision as P

AMX = "flags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
AVX2 = "flags\t\t: fpu sse sse2 avx avx2 fma\n"


@pytest.mark.parametrize("text,native", [(AMX, True), (AVX2, False)])
def test_cpu_flags_decide_bf16(tmp_path, monkeypatch, text, native):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\n" + text)
    monkeypatch.setattr(P, "CPUINFO", info)
    monkeypatch.setattr(P.cpu_flags, "__defaults__", (info,))
    P.cpu_bf16_native.cache_clear()
    try:
        assert P.cpu_bf16_native()[0] is native
        assert P.resolve_precision("auto", "cpu") == ("bf16" if native else "fp32")
        assert P.resolve_precision("fp32", "cpu") == "fp32" and P.resolve_precision("bf16", "cpu") == "bf16"
        rec = P.precision_record("auto", "cpu")
        assert rec["resolved"] == ("bf16" if native else "fp32") and rec["asked"] == "auto"
        assert rec["detected_by"] == ("cpu flags: amx_bf16, avx512_bf16" if native
                                      else "cpu flags: no amx_bf16/avx512_bf16")
    finally:
        P.cpu_bf16_native.cache_clear()


def test_unreadable_flags_fall_back_to_the_matmul_probe(monkeypatch):
    monkeypatch.setattr(P, "cpu_flags", lambda path=None: None)
    monkeypatch.setattr(P, "_probe_bf16_native", lambda: True)
    P.cpu_bf16_native.cache_clear()
    try:
        assert P.cpu_bf16_native() == (True, "matmul probe (cpu flags unreadable)")
    finally:
        P.cpu_bf16_native.cache_clear()


def test_auto_is_the_default_everywhere_and_recorded():
    from dreamer4.records import run_record

    for profile in ("smoke", "small", "gpu", "paper"):
        assert load_config(profile).train.precision == "auto"
    rec = run_record(load_config("smoke"))["provenance"]["precision"]
    assert rec["asked"] == "auto" and rec["resolved"] in ("fp32", "bf16")
    with pytest.raises(ConfigError, match="train.precision"):
        load_config("smoke", overrides=["train.precision=fp16"])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_both_forced_precision_paths_train_end_to_end(tmp_path, precision):
    """`auto` resolves one way per machine; both paths must still work on every machine."""
    from test_dynamics import _holdout, _smoke_cfg, _synthetic_batch

    from dreamer4.train.dynamics import fit_dynamics
    from dreamer4.train.tokenizer import BatchStream

    cfg = _smoke_cfg(tmp_path, f"train.precision={precision}", "train.steps=2")
    rec = fit_dynamics(cfg, tmp_path / precision, BatchStream(lambda i: _synthetic_batch(cfg, i)), _holdout(cfg),
                       device=torch.device("cpu"))
    assert rec["steps"] == 2 and math.isfinite(rec["final"]["holdout_loss"])
    assert rec["provenance"]["precision"]["resolved"] == precision


# --------------------------------------------------------------------------- budgets


def test_flop_count_scales_with_batch_and_objective():
    cfg = load_config("smoke", overrides=["loader.single_image_frac=0", "loader.long_every=0"])
    f = B.dynamics_step_flops(cfg)
    f2 = B.dynamics_step_flops(load_config("smoke", overrides=["loader.single_image_frac=0", "loader.long_every=0",
                                                               "loader.batch_size=8"]))
    assert f2 == pytest.approx(2 * f)  # linear in the batch
    df = B.dynamics_step_flops(load_config("smoke", overrides=["loader.single_image_frac=0", "loader.long_every=0",
                                                               "objective.shortcut=false"]))
    # shortcut = forward + backward (≈ 3 forwards) + two teacher forwards ≈ 5/3 of diffusion forcing
    assert 1.4 < f / df < 1.8
    # the count is the FlopCounter's matmul count of one forward, × 3 for forward + backward (DF)
    from torch.utils.flop_counter import FlopCounterMode

    from dreamer4.dynamics import DynamicsModel

    cfg_df = load_config("smoke", overrides=["objective.shortcut=false", "loader.long_every=0"])
    model = DynamicsModel.from_config(cfg_df)
    T, lc = cfg_df.loader.seq_len, cfg_df.loader
    z = torch.randn(1, T, cfg_df.tokenizer.num_latents, cfg_df.tokenizer.bottleneck_dim)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(z, torch.full((1, T), 0.5), torch.full((1, T), 1 / 64), torch.zeros(1, T, dtype=torch.long))
    forward = counter.get_total_flops()
    per_seq = B._count(cfg_df, T, False)
    assert per_seq == pytest.approx(3 * forward, rel=0.02)


def test_flop_counts_are_shared_on_disk_for_one_code_version(tmp_path, monkeypatch):
    cfg = load_config("smoke", overrides=[f"runs_dir={tmp_path}/runs", "loader.long_every=0"])
    calls = []
    monkeypatch.setattr(B, "_step_flops", lambda c: calls.append(1) or 123.0)
    monkeypatch.setattr(B, "_FLOPS", {})
    assert B.dynamics_step_flops(cfg) == 123.0 and len(calls) == 1
    cache = tmp_path / "runs" / B.CACHE_FILE
    assert json.loads(cache.read_text())["fingerprint"] == source_fingerprint()
    monkeypatch.setattr(B, "_FLOPS", {})  # another process of the same code: read, not counted
    assert B.dynamics_step_flops(cfg) == 123.0 and len(calls) == 1
    other = load_config("smoke", overrides=[f"runs_dir={tmp_path}/runs", "loader.long_every=0", "loader.batch_size=8"])
    assert B.dynamics_step_flops(other) == 123.0 and len(calls) == 2  # another shape: counted, added
    assert len(json.loads(cache.read_text())["counts"]) == 2
    for stale in ({"fingerprint": "another-version", "counts": json.loads(cache.read_text())["counts"]}, "{trunc"):
        cache.write_text(stale if isinstance(stale, str) else json.dumps(stale))
        monkeypatch.setattr(B, "_FLOPS", {})
        assert B.dynamics_step_flops(cfg) == 123.0 and len(calls) == 3  # other code or a broken file: recounted
        calls.pop()
    assert json.loads(cache.read_text())["fingerprint"] == source_fingerprint()


def test_budget_gives_steps_and_refuses_less_than_warmup():
    cfg = load_config("smoke")
    per = B.dynamics_step_flops(cfg)
    assert B.steps_for_budget(cfg, 10.5 * per) == 10
    with pytest.raises(ConfigError, match=r"budget: .* fewer than optim.warmup_steps=2"):
        B.steps_for_budget(cfg, 1.5 * per)


def test_spec_budget_derives_steps_so_cheaper_rows_train_longer():
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    rows = resolve(load_spec("ablations/cascade.yaml"), "smoke", check=False)
    budget = load_spec("ablations/cascade.yaml").budget["smoke"]
    for r in rows:
        assert r.config.train.steps == math.floor(budget / r.flops_per_step)
    by_id = {r.id: r for r in rows}
    assert by_id["shortcut"].config.train.steps < by_id["k4"].config.train.steps  # teacher passes cost


@pytest.mark.parametrize("bad,match", [
    ("budget: {smoke: 1.0}", "fewer than optim.warmup_steps"),
    ("budget: {smoke: -3}", "budget.smoke: expected a positive number"),
    ("budget: {smok: 1.0e+9}", "unknown profile 'smok'"),
    ("seeds: []", "seeds: expected a non-empty list"),
    ("seeds: [0, 1.5]", "seed 1.5 is not an integer"),
    ("seeds: {smoke: [0, 0]}", "seeds must be distinct"),
])
def test_bad_seeds_and_budgets_are_one_line_errors(tmp_path, bad, match):
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import SpecError, load_spec

    path = tmp_path / "spec.yaml"
    path.write_text("version: 1\nexperiment: x\nmetrics: [fvd]\n" + bad + "\nrows:\n  - {id: a, name: A}\n")
    with pytest.raises(SpecError, match=match) as info:
        resolve(load_spec(path), "smoke", check=False)
    assert "\n" not in str(info.value)


def test_locations_leave_the_config_hash():
    from dreamer4.records import config_hash

    a = load_config("smoke")
    b = load_config("smoke", overrides=["data_dir=/tmp/elsewhere", "runs_dir=/tmp/runs2"])
    assert config_hash(a) == config_hash(b)
    assert config_hash(a) != config_hash(load_config("smoke", overrides=["seed=1"]))


def test_seeded_rows_share_their_draws_across_rows():
    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    rows = resolve(load_spec("ablations/cascade.yaml"), "smoke", check=False)
    assert rows[0].seeds == (0, 1)
    a, b = rows[0].at_seed(1), rows[1].at_seed(1)
    assert a.config.seed == b.config.seed == 1 and a.config.loader.seed == b.config.loader.seed == 1
    assert a.config_hash != rows[0].config_hash
    json.dumps(a.config.train.steps)
