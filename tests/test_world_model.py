"""World-model bundles (`dreamer4.world_model`): export → load round trip at the smoke profile (weights,
cards, `from_runs` agree), and every damaged bundle — truncated or replaced weights, an edited card
config, a missing file, a mixed tokenizer/dynamics pair, a foreign file under a matching card — raises a
one-line `WorldModelError` naming the file. Untrained smoke models (seconds)."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch

from dreamer4.config_load import dump_yaml, load_config
from dreamer4.dynamics import DynamicsModel
from dreamer4.tokenizer import Tokenizer
from dreamer4.train.checkpoint import save_checkpoint
from dreamer4.world_model import (
    WorldModelError,
    export_world_model,
    from_runs,
    load_world_model,
    read_card,
)

PROFILE = "smoke"


def _run(root: Path, part: str, cfg, seed: int) -> Path:
    """A training run folder as `train tokenizer|dynamics` leaves it (config.yaml + checkpoints/last.pt)."""
    torch.manual_seed(seed)
    model = Tokenizer(cfg.tokenizer) if part == "tokenizer" else DynamicsModel.from_config(cfg)
    run = root / f"{part}{seed}"
    save_checkpoint(run / "checkpoints" / "last.pt", step=7 + seed, model=model,
                    optimizer=torch.optim.AdamW(model.parameters()))
    (run / "config.yaml").write_text(dump_yaml(cfg))
    (run / "results.json").write_text(json.dumps({"train_time_s": 1.5}))
    return run


@pytest.fixture
def runs(tmp_path):
    cfg = load_config(PROFILE)
    return {"cfg": cfg, "tok": _run(tmp_path, "tokenizer", cfg, 0), "dyn": _run(tmp_path, "dynamics", cfg, 0)}


@pytest.fixture
def bundle(runs, tmp_path):
    out = tmp_path / "bundle"
    export_world_model(runs["tok"], runs["dyn"], out, card_extra={"dynamics": {"description": "test"}})
    return out


def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_round_trip_keeps_weights_and_cards(runs, bundle):
    wm = load_world_model(bundle, PROFILE)
    ref = from_runs(runs["tok"], runs["dyn"])
    for part in ("tokenizer", "dynamics"):
        a, b = _state(getattr(wm, part)), _state(getattr(ref, part))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), part
        assert not any(p.requires_grad for p in getattr(wm, part).parameters())
        card = read_card(bundle, part)
        assert card["sha256"] == hashlib.sha256((bundle / f"{part}.pt").read_bytes()).hexdigest()
        assert card["steps"] == 7 and card["train_time_s"] == 1.5 and card["config"]["profile"] == PROFILE
    assert wm.cards["dynamics"]["tokenizer_sha256"] == wm.cards["tokenizer"]["sha256"]
    assert wm.cards["dynamics"]["description"] == "test" and "dynamics" in wm.name
    # float weights only: the optimizer state stayed behind
    blob = torch.load(bundle / "dynamics.pt", weights_only=True)
    assert set(blob) == {"format", "kind", "model"} and blob["kind"] == "dynamics"
    # the same runs export to the same weight bytes (stored gate values are keyed by their sha256)
    again = export_world_model(runs["tok"], runs["dyn"], bundle.parent / "again")
    assert again["dynamics"]["sha256"] == wm.cards["dynamics"]["sha256"]


def _truncate(bundle):
    p = bundle / "dynamics.pt"
    p.write_bytes(p.read_bytes()[:1000])
    return p, "have sha256"


def _flip_byte(bundle):
    p = bundle / "tokenizer.pt"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size: only the sha256 can tell
    p.write_bytes(bytes(data))
    return p, "truncated, replaced or another model"


def _edit_config(bundle):
    p = bundle / "dynamics.json"
    card = json.loads(p.read_text())
    card["config"]["dynamics"]["registers"] += 1  # the weights would no longer fit this config
    p.write_text(json.dumps(card))
    return p, "edited card or other code version"


def _unknown_key(bundle):
    p = bundle / "tokenizer.json"
    card = json.loads(p.read_text())
    card["config"]["tokenizer"]["widht"] = 3
    p.write_text(json.dumps(card))
    return p, "widht"


def _missing_weights(bundle):
    p = bundle / "tokenizer.pt"
    p.unlink()
    return p, "no weights"


def _missing_card(bundle):
    p = bundle / "dynamics.json"
    p.unlink()
    return p, "no card"


def _not_json(bundle):
    p = bundle / "dynamics.json"
    p.write_text("{not json")
    return p, "not readable JSON"


def _wrong_kind(bundle):
    p = bundle / "tokenizer.json"
    card = json.loads(p.read_text())
    card["kind"] = "dynamics"
    p.write_text(json.dumps(card))
    return p, "is not a tokenizer card"


def _foreign_file(bundle):
    """A foreign torch file with a card updated to its sha256 (someone 'fixed' the card by hand)."""
    p = bundle / "dynamics.pt"
    torch.save({"weights": torch.zeros(3)}, p)
    card_path = bundle / "dynamics.json"
    card = json.loads(card_path.read_text())
    card["sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    card_path.write_text(json.dumps(card))
    return p, "are not dynamics weights"


@pytest.mark.parametrize("damage", [_truncate, _flip_byte, _edit_config, _unknown_key, _missing_weights,
                                    _missing_card, _not_json, _wrong_kind, _foreign_file])
def test_damaged_bundle_is_one_line_naming_the_file(damage, bundle):
    path, named = damage(bundle)
    with pytest.raises(WorldModelError) as e:
        load_world_model(bundle, PROFILE)
    msg = str(e.value)
    assert "\n" not in msg and named in msg and path.name in msg, msg


def test_a_mixed_bundle_is_refused(runs, bundle, tmp_path):
    other = tmp_path / "other"
    export_world_model(_run(tmp_path, "tokenizer", runs["cfg"], 1), runs["dyn"], other)
    for name in ("tokenizer.pt", "tokenizer.json"):  # a tokenizer copied over from another bundle
        shutil.copy(other / name, bundle / name)
    with pytest.raises(WorldModelError, match="mixed bundle"):
        load_world_model(bundle, PROFILE)


def test_export_refuses_runs_of_different_tokenizers_and_writes_nothing(runs, tmp_path):
    cfg = load_config(PROFILE, overrides=["tokenizer.bottleneck_dim=4", "dynamics.spatial_tokens=2"])
    dyn = _run(tmp_path / "b", "dynamics", cfg, 0)
    out = tmp_path / "out"
    with pytest.raises(WorldModelError, match="another tokenizer config"):
        export_world_model(runs["tok"], dyn, out)
    assert not out.exists()
    with pytest.raises(WorldModelError, match="expected a training run folder"):
        export_world_model(runs["tok"], tmp_path / "nothing", out)
    (runs["dyn"] / "checkpoints" / "last.pt").unlink()
    with pytest.raises(WorldModelError, match="no checkpoint"):
        export_world_model(runs["tok"], runs["dyn"], out)
    assert not out.exists()


def test_missing_bundle_and_missing_golden_name_what_makes_them(tmp_path, monkeypatch):
    from dreamer4 import world_model

    with pytest.raises(WorldModelError, match="expected a bundle folder"):
        load_world_model(tmp_path / "none", PROFILE)
    monkeypatch.setattr(world_model, "CHECKPOINTS", tmp_path)
    with pytest.raises(WorldModelError, match="golden model"):
        load_world_model("golden", PROFILE)


def test_committed_bundles_load():
    """The shipped bundles (the smoke gate's fixture and the small golden or interim model) are intact."""
    for profile in ("smoke", "small"):
        wm = load_world_model("golden", profile)
        assert wm.cfg.profile == profile and wm.source == f"golden:{profile}"
