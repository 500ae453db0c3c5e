"""Declarative specs: strict loading, cumulative resolution at every profile, `dreamer4 spec show`."""

import dataclasses
import textwrap

import pytest

from dreamer4.cli import main
from dreamer4.config import PROFILES, REPO_ROOT
from dreamer4.config_load import load_config, merge
from dreamer4.experiments.resolve import flatten, resolve
from dreamer4.experiments.spec import SpecError, load_spec

CASCADE = REPO_ROOT / "ablations" / "cascade.yaml"
NFE = REPO_ROOT / "ablations" / "nfe.yaml"
PAPER_NAMES = [
    "Diffusion Forcing Transformer", "+ Fewer sampling steps (K=4)", "+ Shortcut model", "+ X-Prediction",
    "+ X-Loss", "+ Ramp weight", "+ Alternating batch lengths", "+ Long context every 4 layers", "+ GQA",
    "+ Time factorized long context", "+ Register tokens", "+ More spatial tokens (N_z=128)",
    "+ More spatial tokens (N_z=256)",
]


def write(tmp_path, text, name="spec.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


TINY = """\
    version: 1
    experiment: tiny
    metrics: [fvd]
    base:
      sampling.steps: 64
    rows:
      - id: a
        name: Base
      - id: b
        name: + K=4
        overrides: {sampling.steps: 4}
    """


@pytest.fixture(scope="module")
def cascade():
    return load_spec(CASCADE)


@pytest.fixture(scope="module", params=PROFILES)
def resolved(request, cascade):
    return request.param, resolve(cascade, request.param)  # check=True: every row built on meta


# --------------------------------------------------------------------------- the cascade itself


def test_cascade_has_the_papers_rows(cascade):
    assert cascade.version == 2 and cascade.experiment == "ablations"
    assert [r.name for r in cascade.rows] == PAPER_NAMES
    assert len(set(cascade.ids)) == 13
    assert all(set(r.paper) == {"train_step_s", "fps", "fvd"} for r in cascade.rows)


def test_every_row_resolves_and_validates_at_every_profile(resolved):
    profile, rows = resolved
    cfg = load_config(profile)
    total = cfg.tokenizer.num_latents * cfg.tokenizer.bottleneck_dim
    assert [r.name for r in rows] == PAPER_NAMES
    for r in rows:
        m = r.model  # from the dynamics model built on the meta device
        assert m["spatial_tokens"] * m["channels"] == total, (profile, r.id)
        assert m["params"] > 0


def test_spatial_tokens_quarter_then_double_twice_at_every_profile(resolved):
    profile, rows = resolved
    final = load_config(profile).dynamics.spatial_tokens
    nz = {r.id: r.config.dynamics.spatial_tokens for r in rows}
    assert all(nz[r.id] == final // 4 for r in rows[:11]), nz
    assert nz["nz128"] == 2 * nz["registers"] and nz["nz256"] == 2 * nz["nz128"] == final
    if profile == "paper":
        assert (nz["df"], nz["nz128"], nz["nz256"]) == (64, 128, 256)  # the paper's own numbers


def test_the_base_row_is_the_naive_transformer(resolved):
    profile, rows = resolved
    c = rows[0].config
    heads = c.dynamics.transformer.heads
    assert (c.objective.shortcut, c.objective.prediction, c.objective.loss_space, c.objective.ramp) == (
        False, "v", "v", False)
    assert c.sampling.steps == 64 and c.loader.length_schedule == "long"
    t = c.dynamics.transformer
    assert (t.temporal_every, t.temporal_mode, t.kv_heads) == (1, "dense", heads)
    assert c.dynamics.registers == 0


def test_rows_are_cumulative_and_change_only_what_they_name(resolved, cascade):
    profile, rows = resolved
    for spec_row, r, prev in zip(cascade.rows[1:], rows[1:], rows):
        assert r.parent == prev.id
        # a row changes what it names, and (equal compute) the steps its FLOPs per step buy
        assert r.diff and set(r.diff) - {"train.steps"} <= set(spec_row.overrides), (r.id, r.diff)
        # cumulative: everything else is the previous row's value
        a, b = flatten(prev.config), flatten(r.config)
        assert {k for k in a if a[k] != b[k]} == set(r.diff)


def test_the_last_row_is_the_profiles_final_design(resolved, cascade):
    """Profiles hold the final design; the cascade walks back to it (plus its own per-profile
    overlay, and K=4 as the row's name says)."""
    profile, rows = resolved
    expect = load_config(profile)
    overlay = {k: v for k, v in cascade.profiles.get(profile, {}).items()}
    overlay["sampling.steps"] = 4
    from dreamer4.experiments.spec import _nest

    if profile in cascade.budget:  # the equal-compute budget sets the steps
        overlay["train.steps"] = rows[-1].config.train.steps
    expect = merge(expect, _nest(overlay))
    assert rows[-1].config == expect, rows[-1].diff


def test_nfe_spec_two_models_swept_over_k():
    spec = load_spec(NFE)
    assert spec.sweep.key == "sampling.steps" and spec.sweep.values == (1, 2, 4, 8, 16, 32, 64)
    for profile in ("smoke", "paper"):
        rows = resolve(spec, profile)
        assert [r.config.objective.shortcut for r in rows] == [True, False]
        for r in rows:
            o = r.config.objective
            assert (o.prediction, o.loss_space, o.ramp) == ("x", "x", True)
            assert [p.config.sampling.steps for p in r.sweep] == list(spec.sweep.values)
            assert all(dataclasses.replace(p.config, sampling=r.config.sampling) == r.config for p in r.sweep)


# --------------------------------------------------------------------------- operators


def test_operators_times_div_and_from(tmp_path):
    path = write(tmp_path, """\
        version: 1
        experiment: ops
        metrics: [fvd]
        base:
          dynamics.spatial_tokens: {from: profile, div: 4}
          dynamics.transformer.kv_heads: {from: dynamics.transformer.heads}
        rows:
          - {id: a, name: A}
          - {id: b, name: B, overrides: {dynamics.spatial_tokens: {times: 4}, optim.lr: {times: 0.5}}}
          - {id: c, name: C, overrides: {dynamics.transformer.kv_heads: {from: profile}}}
        """)
    rows = resolve(load_spec(path), "small")
    assert rows[0].config.dynamics.spatial_tokens == 8
    assert rows[0].config.dynamics.transformer.kv_heads == 4
    assert rows[1].config.dynamics.spatial_tokens == 32
    assert rows[1].config.optim.lr == pytest.approx(load_config("small").optim.lr / 2)
    assert rows[2].config.dynamics.transformer.kv_heads == 1
    assert rows[1].diff["dynamics.spatial_tokens"] == (8, 32)


def test_inexact_division_names_the_row(tmp_path):
    path = write(tmp_path, TINY.replace("overrides: {sampling.steps: 4}", "overrides: {dynamics.registers: {div: 3}}"))
    with pytest.raises(SpecError, match=r"row 'b'.*dynamics.registers.*not an integer"):
        resolve(load_spec(path), "small")


# --------------------------------------------------------------------------- strictness


@pytest.mark.parametrize("edit, match", [
    (("rows:", "rowz: []\nrows:"), r"unknown key 'rowz'.*valid keys"),
    (("  - id: b\n", "  - id: b\n    overides: {}\n"), r"rows\[1\].*unknown key 'overides'.*overrides"),
    (("id: b", "id: a"), r"duplicate row id 'a'"),
    (("version: 1\n", ""), r"missing required key 'version'"),
    (("version: 1", "version: one"), r"version must be an integer"),
    (("sampling.steps: 4}", "sampling.stepz: 4}"), r"row 'b'.*unknown config key 'sampling.stepz'.*steps"),
    (("sampling.steps: 4}", "sampling: 4}"), r"row 'b'.*'sampling' is a config section"),
    (("sampling.steps: 4}", "sampling.steps: {timez: 2}}"), r"row 'b'.*unknown key 'timez'.*times"),
    (("sampling.steps: 4}", "sampling.steps: {from: sampling.nope}}"), r"row 'b'.*unknown config key"),
    (("sampling.steps: 4}", "profile: smoke}"), r"cannot be set by a spec"),
    (("metrics: [fvd]", "metrics: [fvd, lpips]"), r"metrics must be .* from train_step_s, fps, fvd"),
])
def test_malformed_specs_are_rejected_at_load(tmp_path, edit, match):
    old, new = edit
    text = textwrap.dedent(TINY)
    assert old in text
    with pytest.raises(SpecError, match=match):
        load_spec(write(tmp_path, text.replace(old, new, 1)))


@pytest.mark.parametrize("value, match", [
    ("objective.prediction: y", r"row 'b'.*objective.prediction.*'y' is not one of 'v', 'x'"),
    ("sampling.steps: 3", r"row 'b'.*K=3 must divide objective.k_max=64"),
    ("sampling.steps: 4.5", r"row 'b'.*sampling.steps.*expected an integer"),
    ("dynamics.spatial_tokens: 3", r"row 'b'.*spatial_tokens=3 must divide"),
    ("dynamics.transformer.temporal_every: 4", r"profile 'smoke'.*row 'b'.*temporal_every=4 > (dynamics.transformer.)?depth=2"),
])
def test_bad_values_are_rejected_at_resolve_naming_row_and_profile(tmp_path, value, match):
    path = write(tmp_path, TINY.replace("sampling.steps: 4}", value + "}"))
    spec = load_spec(path)  # well-formed; the value is wrong
    with pytest.raises(SpecError, match=match):
        resolve(spec, "smoke")


def test_a_row_that_changes_nothing_is_an_error(tmp_path):
    path = write(tmp_path, TINY.replace("sampling.steps: 4}", "sampling.steps: 64}"))
    with pytest.raises(SpecError, match=r"row 'b'.*changes nothing"):
        resolve(load_spec(path), "smoke")


def test_sweep_must_be_an_evaluation_key_and_claims_must_name_points(tmp_path):
    text = textwrap.dedent(TINY) + "sweep: {key: objective.ramp, values: [true, false]}\n"
    with pytest.raises(SpecError, match=r"only sampling\.\* keys"):
        load_spec(write(tmp_path, text))
    text = textwrap.dedent(TINY) + textwrap.dedent("""\
        sweep: {key: sampling.steps, values: [1, 4]}
        claims:
          - id: c
            claim: x
            checks: [{metric: fvd, row: a@4, vs: b@2, expect: decrease}]
        """)
    with pytest.raises(SpecError, match=r"'b@2'.*value in 1, 4"):
        load_spec(write(tmp_path, text))
    with pytest.raises(SpecError, match=r"unknown row 'zz'"):
        load_spec(write(tmp_path, text.replace("row: a@4", "row: zz@4")))


# --------------------------------------------------------------------------- CLI


def test_spec_show_prints_diffs_and_exits_zero(capsys):
    assert main(["spec", "show", str(CASCADE), "--profile", "smoke"]) == 0
    out = capsys.readouterr().out
    assert "[13] nz256: + More spatial tokens (N_z=256)" in out
    assert "sampling.steps: 2 → 64" in out and "sampling.steps: 64 → 4" in out
    assert "dynamics.spatial_tokens: 2 → 4" in out


def test_spec_show_exits_nonzero_on_unknown_key_and_bad_value(tmp_path, capsys):
    bad_key = write(tmp_path, TINY.replace("sampling.steps: 4}", "sampling.stepz: 4}"), "k.yaml")
    assert main(["spec", "show", str(bad_key), "--profile", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "row 'b'" in err and "sampling.stepz" in err
    bad_value = write(tmp_path, TINY.replace("sampling.steps: 4}", "objective.ramp: maybe}"), "v.yaml")
    assert main(["spec", "show", str(bad_value), "--profile", "smoke"]) == 2
    assert "objective.ramp" in capsys.readouterr().err
    assert main(["spec", "show", str(tmp_path / "missing.yaml")]) == 2


def test_cascade_long_extends_the_cascade_with_longer_training_only():
    """`extends`: the parent's rows, claims and paper numbers; `profiles` merged per key. So every
    row of cascade_long differs from cascade's only in its compute budget (4×), warmup and seeds."""
    long, base = load_spec(REPO_ROOT / "ablations" / "cascade_long.yaml"), load_spec(CASCADE)
    assert long.experiment == "ablations_long" and [r.id for r in long.rows] == [r.id for r in base.rows]
    assert long.claims == base.claims and long.budget["small"] == 4 * base.budget["small"]
    assert long.seeds_at("small") == (0, 1, 2)
    for a, b in zip(resolve(long, "small", check=False), resolve(base, "small", check=False)):
        fa, fb = flatten(a.config), flatten(b.config)
        assert {k for k in fa if fa[k] != fb[k]} == {"train.steps", "optim.warmup_steps"}, a.id
        assert a.flops_per_step == b.flops_per_step
        assert a.config.train.steps == int(4 * base.budget["small"] // a.flops_per_step)


def test_extends_errors_name_the_file(tmp_path):
    write(tmp_path, "extends: spec.yaml\nversion: 1\n")
    with pytest.raises(SpecError, match="extends itself"):
        load_spec(tmp_path / "spec.yaml")
    write(tmp_path, "extends: nowhere.yaml\n", name="child.yaml")
    with pytest.raises(SpecError, match="nowhere.yaml' does not exist"):
        load_spec(tmp_path / "child.yaml")


def test_every_cascade_spec_shares_one_tokenizer():
    """The shared tokenizer's config holds only what the tokenizer reads: the cascade's rows and
    cascade_long's (another dynamics lr, batch and budget) all map to one tokenizer run."""
    from dreamer4.records import config_hash
    from dreamer4.experiments.measure import tokenizer_config

    hashes = {config_hash(tokenizer_config(r.config))
              for path in (CASCADE, REPO_ROOT / "ablations" / "cascade_long.yaml", NFE)
              for r in resolve(load_spec(path), "small")}
    assert len(hashes) == 1
