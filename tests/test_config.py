"""Typed config: profiles, strict merging, overrides, hashing, provenance."""

import dataclasses
import subprocess
import sys

import pytest

from dreamer4.config import PROFILES, Config
from dreamer4.config_load import load_config, merge, parse_overrides
from dreamer4.errors import ConfigError
from dreamer4.records import canonical, config_hash, provenance, run_record, to_dict


@pytest.mark.parametrize("profile", PROFILES)
def test_every_profile_resolves(profile):
    cfg = load_config(profile)
    assert cfg.profile == profile
    assert isinstance(cfg.tokenizer.encoder.width, int)


def test_profiles_differ_in_size():
    smoke, small = load_config("smoke"), load_config("small")
    assert smoke.tokenizer.encoder.width < small.tokenizer.encoder.width
    assert config_hash(smoke) != config_hash(small)


def test_dotted_overrides_apply_and_parse_types():
    cfg = load_config("smoke", overrides=["loader.batch_size=7", "optim.betas=[0.8, 0.9]",
                                          "tokenizer.encoder.softcap=null", "env.domain=nether"])
    assert cfg.loader.batch_size == 7
    assert cfg.optim.betas == (0.8, 0.9)
    assert cfg.tokenizer.encoder.softcap is None
    assert cfg.env.domain == "nether"


def test_int_widens_to_float_but_not_the_reverse():
    cfg = load_config("smoke", overrides=["optim.lr=1"])
    assert cfg.optim.lr == 1.0 and isinstance(cfg.optim.lr, float)
    with pytest.raises(ConfigError, match=r"loader\.batch_size.*integer"):
        load_config("smoke", overrides=["loader.batch_size=2.5"])


def test_unknown_key_names_key_and_closest_valid():
    with pytest.raises(ConfigError) as e:
        load_config("smoke", overrides=["loader.batch_sise=3"])
    msg = str(e.value)
    assert "loader.batch_sise" in msg and "batch_size" in msg


def test_unknown_section_names_closest():
    with pytest.raises(ConfigError, match="tokenizer"):
        load_config("smoke", overrides=["tokeniser.patch=4"])


def test_bad_choice_lists_valid_ones():
    with pytest.raises(ConfigError, match=r"env\.domain.*'overworld'.*'nether'"):
        load_config("smoke", overrides=["env.domain=end"])


def test_bool_is_not_an_int():
    with pytest.raises(ConfigError, match="integer"):
        load_config("smoke", overrides=["loader.batch_size=true"])


def test_unknown_profile_is_an_error():
    with pytest.raises(ConfigError, match="smol.*small"):
        load_config("smol")


def test_cross_field_validation():
    with pytest.raises(ConfigError, match="kv_heads"):
        load_config("smoke", overrides=["tokenizer.encoder.kv_heads=3"])
    with pytest.raises(ConfigError, match="patch"):
        load_config("smoke", overrides=["tokenizer.patch=7"])


def test_yaml_file_overlay(tmp_path):
    f = tmp_path / "x.yaml"
    f.write_text("loader:\n  seq_len: 9\n")
    assert load_config("smoke", files=[f]).loader.seq_len == 9
    bad = tmp_path / "bad.yaml"
    bad.write_text("loader:\n  seqlen: 9\n")
    with pytest.raises(ConfigError, match=r"seqlen.*seq_len"):
        load_config("smoke", files=[bad])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("smoke", files=[tmp_path / "missing.yaml"])


def test_override_syntax_error():
    with pytest.raises(ConfigError, match="key.sub=value"):
        parse_overrides(["loader.batch_size"])


def test_hash_is_stable_and_sensitive():
    a, b = load_config("smoke"), load_config("smoke")
    assert config_hash(a) == config_hash(b)
    c = merge(a, {"seed": 1})
    assert config_hash(c) != config_hash(a)


@pytest.mark.parametrize("section, field, old, new", [("agent", "reward_items", "relevant", "uniform"),
                                                      ("agent", "continuation_weight", "window", "step"),
                                                      ("agent", "extra_end_frac", 0.0, 0.5),
                                                      ("imagine", "value_warmup", 0, 500),
                                                      ("diamond", "calibration_windows", 64, 256)])
def test_world_model_hashes_are_blind_to_agent_fields_that_changed_default(section, field, old, new):
    # Agent fields whose default moved (issue 20): tokenizer, dynamics and cascade results stored at the
    # old value stay current (a world-model hash equals the one at the old value), while agent runs and
    # diamond rows still tell the two apart.
    cfg = load_config("smoke")
    before = merge(cfg, {section: {field: old}})
    assert getattr(getattr(cfg, section), field) == new
    assert config_hash(cfg) == config_hash(before)
    assert config_hash(cfg, agent=True) != config_hash(before, agent=True)
    assert config_hash(cfg) != config_hash(merge(cfg, {"agent": {"gamma": 0.9}}))  # only the pinned fields


def test_results_stored_before_added_fields_hash_as_at_their_old_value():
    cfg = load_config("smoke")
    stored = canonical(to_dict(merge(cfg, {"agent": {"continuation_weight": "window", "extra_end_frac": 0.0},
                                           "imagine": {"value_warmup": 0}})))
    assert "continuation_weight" not in stored["agent"] and "extra_end_frac" not in stored["agent"]
    assert "value_warmup" not in stored["imagine"]


def test_a_uniform_reward_head_without_uniform_items_is_a_one_line_error():
    load_config("smoke", overrides=["agent.relevant_frac=1.0", "agent.reward_items=all"])  # BC from scratch
    with pytest.raises(ConfigError, match=r"agent.reward_items='uniform'.*agent.relevant_frac=1.0 leaves none"):
        load_config("smoke", overrides=["agent.relevant_frac=1.0"])
    with pytest.raises(ConfigError, match=r"agent.reward_items='weighted'.*agent.relevant_frac=1.0 leaves none"):
        load_config("smoke", overrides=["agent.relevant_frac=1.0", "agent.reward_items=weighted"])


def test_an_agent_run_folder_refuses_another_reward_mixture(tmp_path):
    from dreamer4.train.logging import RunConfigError, RunDir

    cfg = load_config("smoke")
    run = RunDir(tmp_path, agent=True)
    run.open(cfg)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.pt").write_bytes(b"")
    run.open(cfg)  # the same config resumes
    with pytest.raises(RunConfigError, match="different config"):
        run.open(merge(cfg, {"agent": {"reward_items": "relevant"}}))


def test_hash_stable_across_processes():
    code = ("from dreamer4.config_load import load_config; from dreamer4.records import config_hash; "
            "print(config_hash(load_config('smoke')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == config_hash(load_config("smoke"))


def test_provenance_and_run_record():
    p = provenance()
    assert {"git_commit", "git_dirty", "versions", "machine"} <= set(p)
    assert p["versions"]["torch"]
    rec = run_record(load_config("smoke"), note="x")
    assert rec["config"]["profile"] == "smoke" and rec["provenance"]["note"] == "x"
    assert len(rec["config_hash"]) == 12


def test_defaults_are_a_valid_tree():
    # Every field has a default, so the bare dataclass tree is a complete config.
    cfg = Config()
    assert dataclasses.asdict(cfg)["tokenizer"]["encoder"]["width"] > 0


def test_cli_config_show_and_error(capsys):
    from dreamer4.cli import main

    assert main(["config", "show", "--profile", "smoke", "loader.seq_len=5"]) == 0
    assert "seq_len: 5" in capsys.readouterr().out
    assert main(["config", "show", "--profile", "smoke", "loader.seqlen=5"]) == 2
    assert "seq_len" in capsys.readouterr().err


def test_provenance_names_the_code_a_run_started_from(monkeypatch):
    """The commit is read once per process (the CLI reads it at start), so a run whose results are
    written after a new commit still names the code it ran."""
    from dreamer4 import records as C

    C.code_version.cache_clear()
    heads = iter(["a" * 40, "b" * 40])
    monkeypatch.setattr(C, "_git", lambda *args: "" if args[0] == "status" else next(heads))
    first = C.provenance()["git_commit"]
    assert first == "a" * 40 and C.provenance()["git_commit"] == first
    C.code_version.cache_clear()
    assert C.provenance()["git_commit"] == "b" * 40
    C.code_version.cache_clear()


def test_a_changed_result_file_leaves_the_code_clean_and_a_changed_source_file_does_not(tmp_path, monkeypatch):
    """results/ holds outputs only: a second run in a checkout whose tracked results the first rewrote
    (`make golden-seeds` after `make golden-model`) names clean code; any other change marks it dirty."""
    import subprocess

    from dreamer4 import records as C

    git = lambda *a: subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *a], cwd=tmp_path,
                                    check=True, capture_output=True)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.json").write_text("1")
    (tmp_path / "code.py").write_text("x = 1")
    git("init", "-q")
    git("add", ".")
    git("commit", "-qm", "c")
    monkeypatch.setattr(C, "REPO_ROOT", tmp_path)
    dirty = []
    for path, text in (("results/r.json", "2"), ("code.py", "x = 2")):
        (tmp_path / path).write_text(text)
        C.code_version.cache_clear()
        dirty.append(C.code_version()[1])
    C.code_version.cache_clear()
    assert dirty == [False, True]


def test_results_stored_before_a_field_existed_still_compare_equal():
    """`canonical` drops fields added later (at their default) and execution-only ones, so a stored
    config without `dynamics.spatial_layout` matches today's config; one set away from it does not."""
    from dreamer4.config_load import load_config
    from dreamer4.records import canonical, to_dict

    now = to_dict(load_config("small"))
    stored = to_dict(load_config("small"))
    del stored["dynamics"]["spatial_layout"], stored["train"]["parallel"]
    assert canonical(stored) == canonical(now)
    grid = to_dict(load_config("small", overrides=["dynamics.spatial_layout=grid"]))
    assert canonical(grid)["dynamics"] != canonical(stored)["dynamics"]
