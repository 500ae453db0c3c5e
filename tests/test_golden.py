"""The golden-model pipeline (`dreamer4.experiments.golden`) end to end at the smoke profile: both
domains' data, one tokenizer, diffusion-forcing pretraining then shortcut finetuning, per-domain scores,
the exported bundle and its cards; a rerun skips every stage; bad recipes get one-line errors."""

import json

import pytest
import yaml

from dreamer4.errors import ConfigError
from dreamer4.experiments import golden as G
from dreamer4.world_model import load_world_model


def _recipe(tmp_path, **changes) -> str:
    raw = {
        "version": 1, "profile": "smoke",
        "base": [f"data_dir={tmp_path}/data", f"runs_dir={tmp_path}/runs", "dynamics.context_skip=true",
                 "train.threads=1"],
        "domains": ["overworld", "nether"],
        "tokenizer": ["train.steps=4"],
        "pretrain": ["objective.shortcut=false", "train.steps=4"],
        "finetune": ["objective.shortcut=true", "train.steps=2"],
        "eval": {"sampled": ["sampling.steps=2"],
                 "mean": ["sampling.mean=true", "sampling.steps=1", "sampling.context_signal=0.984375"]},
        "protocol": {"windows": 2, "context": 2, "horizon": 3, "long_windows": 1, "long_frames": 6},
        "seeds": [0, 1],
        "departures": ["context_skip", "df_recipe_vs_copy"],
        "controls": {"no_actions": ["loader.action_label_frac=0.0"]},
    }
    raw.update(changes)
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(raw))
    return str(path)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("golden")
    recipe = _recipe(root)
    scores = G.run(recipe, export_to=root / "bundle", results=root / "results")
    return root, recipe, scores


def test_every_domain_and_mode_is_scored_against_copy(trained):
    root, _, scores = trained
    assert sorted(scores[0]) == ["nether-mean", "nether-sampled", "overworld-mean", "overworld-sampled"]
    for key, s in scores[0].items():
        assert s["windows"] == 2 and s["horizon"] == 3
        lo, hi = s["psnr_gain_ci95"]
        assert lo <= s["psnr_gain_db"] <= hi
        assert s["sampler"]["mean"] == key.endswith("mean")
        rollouts = json.loads((root / "results/dynamics/smoke/golden/seed0" / key / "rollouts.json").read_text())
        assert rollouts["config"]["env"]["domain"] == key.split("-")[0]


def test_bundle_loads_with_cards_naming_recipe_stages_scores_and_departures(trained):
    root, _, scores = trained
    wm = load_world_model(root / "bundle")
    card = wm.cards["dynamics"]
    assert wm.cfg.objective.shortcut and wm.cfg.dynamics.context_skip  # the finetuned model is shipped
    assert card["stages"]["pretrain"]["steps"] == 4 and card["steps"] == 2
    assert card["scores"] == json.loads(json.dumps(scores[0]))
    assert [d["id"] for d in card["recipe"]["departures"]] == ["context_skip", "df_recipe_vs_copy"]
    assert card["domains"] == ["overworld", "nether"] and len(card["data_checksum"]) == 64
    assert wm.cards["tokenizer"]["data_checksum"] == card["data_checksum"]


def test_rerun_skips_every_stage(trained, capsys):
    root, recipe, scores = trained
    capsys.readouterr()
    again = G.run(recipe, results=root / "results")
    out = capsys.readouterr().out
    assert again == scores
    assert "tokenizer →" not in out and "pretrain →" not in out and "eval " not in out


def test_a_fresh_checkout_reuses_the_bundles_tokenizer_and_reproduces_the_seed(trained, tmp_path, capsys):
    """`--tokenizer-from BUNDLE` on empty runs: no tokenizer training, the same latents, and seed 0 trained on
    them scores exactly as the bundle's own seed; another tokenizer stage is not reused, and says why."""
    import numpy as np

    root, _, scores = trained
    capsys.readouterr()
    again = G.run(_recipe(tmp_path), results=tmp_path / "results", tokenizer_from=root / "bundle")
    out = capsys.readouterr().out
    assert "tokenizer ←" in out and "tokenizer →" not in out
    assert again[0] == scores[0]
    record = json.loads((tmp_path / "runs/tokenizer/results.json").read_text())
    assert record["unpacked_from"]["sha256"] == load_world_model(root / "bundle").cards["tokenizer"]["sha256"]
    latents = sorted((tmp_path / "runs/latents").rglob("*.npy"))
    assert latents and all(np.array_equal(np.load(f), np.load(root / "runs/latents" / f.relative_to(
        tmp_path / "runs/latents"))) for f in latents)
    other = tmp_path / "other"
    other.mkdir()
    G.shared_stages(G.load_recipe(_recipe(other, tokenizer=["train.steps=5"])), tokenizer_from=root / "bundle")
    out = capsys.readouterr().out
    assert "not reused: config hash" in out and "tokenizer →" in out


def test_a_control_trains_beside_the_seed_hides_every_action_and_is_never_exported(trained):
    root, recipe, scores = trained
    control = G.run(recipe, seeds=[0], results=root / "results", control="no_actions")
    assert sorted(control[0]) == sorted(scores[0])
    runs = root / "runs" / "seed0-no_actions"
    for stage in ("pretrain", "finetune"):
        cfg = yaml.safe_load((runs / stage / "config.yaml").read_text())
        assert cfg["loader"]["action_label_frac"] == 0.0 and cfg["seed"] == 0
    record = json.loads((root / "results/dynamics/smoke/golden/seed0-no_actions/overworld-mean/rollouts.json").read_text())
    assert record["continuation"]["actions"] is False  # its action embeddings never trained: scored unlabeled
    assert json.loads((root / "results/dynamics/smoke/golden/seed0/overworld-mean/rollouts.json").read_text()
                      )["continuation"]["actions"] is True
    assert yaml.safe_load((root / "runs/seed0/pretrain/config.yaml").read_text())["loader"]["action_label_frac"] == 1.0
    with pytest.raises(ConfigError, match="has no control 'no_such'"):
        G.run(recipe, control="no_such")
    with pytest.raises(ConfigError, match="never exported"):
        G.run(recipe, control="no_actions", export_to=root / "elsewhere")


@pytest.mark.parametrize("change, message", [
    ({"controls": {"no_actions": []}}, "controls must map names to non-empty lists"),
    ({"controls": {"no_actions": ["loader.action_label_fracc=0"]}}, "loader.action_label_fracc"),
    ({"seeds": []}, "seeds must be a non-empty list"),
    ({"seeds": [0, "a"]}, "seeds must be a non-empty list"),
    ({"stages": 1}, "unknown keys ['stages']"),
    ({"pretrain": ["objective.shortcutt=false"]}, "objective.shortcutt"),
    ({"protocol": {"windows": 0}}, "protocol takes positive integers"),
    ({"departures": ["no_such_departure"]}, "no_such_departure"),
])
def test_bad_recipes_are_one_line_errors(tmp_path, change, message):
    with pytest.raises(ConfigError) as e:
        G.load_recipe(_recipe(tmp_path, **change))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_the_shipped_recipe_resolves():
    recipe = G.load_recipe()
    assert recipe.domains == ["overworld", "nether"] and len(recipe.seeds) >= 3
    assert recipe.config("pretrain", control="no_actions").loader.action_label_frac == 0.0
    assert not recipe.config("pretrain").objective.shortcut and recipe.config("finetune").objective.shortcut


def test_the_control_run_writes_the_seeds_table_with_the_paired_gap(trained):
    root, recipe, _ = trained
    G.run(recipe, seeds=[0], results=root / "results", control="no_actions")  # scored already: skips
    base = root / "results/dynamics/smoke/golden"
    summary = json.loads((base / "seeds.json").read_text())
    assert summary["seeds"] == [0] and len(summary["controls"]) == 4
    own = json.loads((base / "seed0/nether-sampled/rollouts.json").read_text())["continuation"]["model"]
    ctl = json.loads((base / "seed0-no_actions/nether-sampled/rollouts.json").read_text())["continuation"]["model"]
    gap = summary["controls"]["seed0-no_actions/nether-sampled"]
    assert gap["gap_db"] == pytest.approx(
        sum(a - b for a, b in zip(own["psnr_per_window"], ctl["psnr_per_window"])) / len(own["psnr_per_window"]))
    assert "seed0-no_actions/nether-sampled" in (base / "seeds.md").read_text()


def test_a_control_alone_under_a_results_root_is_scored_without_a_seeds_table(trained, capsys):
    root, recipe, _ = trained
    G.run(recipe, seeds=[0], results=root / "elsewhere", control="no_actions")  # trained already: scores only
    base = root / "elsewhere/dynamics/smoke/golden"
    assert (base / "seed0-no_actions/nether-sampled/rollouts.json").is_file() and not (base / "seeds.md").exists()
    assert "no seeds table" in capsys.readouterr().out


def _rollouts(gain: float, copy: list[float], variance_x: float = 1.0) -> dict:
    model = [c + gain for c in copy]
    return {"continuation": {"psnr_gain_db": gain, "psnr_gain_ci95": [gain - 1, gain + 1],
                             "model": {"psnr": sum(model) / len(model), "psnr_per_window": model},
                             "copy_last_frame": {"psnr": sum(copy) / len(copy), "psnr_per_window": copy}},
            "long_rollout": {"mse_last_quarter": 0.06, "unrelated_mse_last_quarter": 0.05, "bounded": True,
                             "frame_statistics": {"ratio": {"variance": variance_x, "high_freq": 0.9}}}}


def _write(root, name: str, record: dict) -> None:
    path = root / "dynamics/small/golden" / name / "overworld-mean/rollouts.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(record))


def test_seeds_table_reports_the_mean_over_seeds_with_a_t_interval(tmp_path):
    from scipy import stats

    from dreamer4.report.golden import write_table

    copy = [20.0, 21.0, 19.0]
    for seed, gain in enumerate([0.5, 1.0, 2.1]):
        _write(tmp_path, f"seed{seed}", _rollouts(gain, copy, variance_x=1.4 if seed == 2 else 1.0))
    _write(tmp_path, "seed1-no_actions", _rollouts(-0.5, copy))  # 1.5 dB below seed 1 on every window
    write_table(tmp_path, "small")
    summary = json.loads((tmp_path / "dynamics/small/golden/seeds.json").read_text())
    row = summary["table"]["overworld-mean"]
    half = stats.t.ppf(0.975, 2) * stats.tstd([0.5, 1.0, 2.1]) / 3 ** 0.5
    assert row["gain_mean_db"] == pytest.approx(1.2)
    assert row["gain_ci95_seeds"] == pytest.approx([1.2 - half, 1.2 + half])
    gap = summary["controls"]["seed1-no_actions/overworld-mean"]
    assert gap["gap_db"] == pytest.approx(1.5) and gap["ci95"] == pytest.approx([1.5, 1.5])
    assert gap["windows_model_better"] == 3
    long = summary["rollouts"]["overworld-mean"]
    assert long["0"]["error_x_unrelated"] == pytest.approx(1.2) and long["0"]["in_band"]
    assert not long["2"]["in_band"]  # variance ×1.4 of the data's: outside the 0.7–1.3 band
    assert "×1.40 / ×0.90 (outside band)" in (tmp_path / "dynamics/small/golden/seeds.md").read_text()


def test_a_control_scored_on_other_windows_is_an_error(tmp_path):
    from dreamer4.report.golden import write_table

    _write(tmp_path, "seed0", _rollouts(1.0, [20.0, 21.0]))
    _write(tmp_path, "seed0-no_actions", _rollouts(0.0, [20.0, 22.0]))
    with pytest.raises(ConfigError, match="different windows"):
        write_table(tmp_path, "small")
    with pytest.raises(ConfigError, match="no scored golden seed"):
        write_table(tmp_path / "empty", "small")
