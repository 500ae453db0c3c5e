"""A trained world model as one shippable thing: tokenizer + dynamics weights, each with a JSON card.

A *bundle* is a folder holding

    tokenizer.pt    {"format": 1, "kind": "tokenizer", "model": state_dict}   float weights only
    dynamics.pt     {"format": 1, "kind": "dynamics",  "model": state_dict}
    tokenizer.json  its card: config, config hash, commit, data manifest checksum, steps, wall time,
    dynamics.json   machine, precision, scores, departures from the paper, sha256 of the weight file

The golden small model the suite ships lives in `checkpoints/<profile>/` (`load_world_model("golden")`);
`export_world_model` makes a bundle from a tokenizer run folder and a dynamics run folder (training
state — optimizer, RNG, loader position — stays behind). Loading checks each weight file's sha256 and
the card's config hash against the config it carries, loads with `weights_only=True`, and raises
`WorldModelError` — one line naming the file and what was expected — on a missing, truncated or
mismatched file.

Why one module: the quality gate, `dreamer4 compare`, play and the agent's world-model rows all load
a world model the same way, from the shipped bundle or from runs (`from_runs`).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from dreamer4.data.episodes import sha256_file  # re-exported: golden, quality and play hash bundles with it
from dreamer4.config import REPO_ROOT, Config
from dreamer4.config_load import merge
from dreamer4.errors import ConfigError
from dreamer4.records import canonical, config_hash, to_dict
from dreamer4.io import atomic_write_bytes, atomic_write_json
from dreamer4.train.checkpoint import CheckpointError, load_checkpoint, load_weights

CHECKPOINTS = REPO_ROOT / "checkpoints"
BUNDLE_FORMAT = 1
PARTS = ("tokenizer", "dynamics")


class WorldModelError(CheckpointError):
    """A bundle that cannot be used: missing or truncated file, sha256 or config mismatch."""


@dataclass
class WorldModel:
    """A tokenizer and a dynamics model (eval mode, no grad) with the config both were trained with."""

    cfg: Config
    tokenizer: torch.nn.Module
    dynamics: torch.nn.Module
    cards: dict[str, dict] = field(default_factory=dict)
    source: str = ""

    @property
    def name(self) -> str:
        """One line for overlays and reports: where the model came from and its dynamics hash."""
        card = self.cards.get("dynamics", {})
        return f"{self.source} (dynamics {card.get('config_hash', '?')}, {card.get('steps', '?')} steps)"


def golden_dir(profile: str = "small") -> Path:
    return CHECKPOINTS / profile


def _build(cfg: Config, part: str) -> torch.nn.Module:
    if part == "tokenizer":
        from dreamer4.tokenizer import Tokenizer

        return Tokenizer(cfg.tokenizer)
    from dreamer4.dynamics import DynamicsModel

    return DynamicsModel.from_config(cfg)


def _frozen(module: torch.nn.Module, device) -> torch.nn.Module:
    return module.to(device).eval().requires_grad_(False)


def _card_config(card: dict, where: Path) -> Config:
    try:
        cfg = merge(Config(), card["config"], str(where))
    except KeyError:
        raise WorldModelError(f"card {str(where)!r} has no 'config'; expected the card written by "
                              f"export_world_model") from None
    except ConfigError as e:
        raise WorldModelError(f"card {str(where)!r}: {e}") from None
    if config_hash(cfg) != card.get("config_hash"):
        raise WorldModelError(f"card {str(where)!r}: its config hashes to {config_hash(cfg)}, the card says "
                              f"{card.get('config_hash')!r} (edited card or other code version)")
    return cfg


def read_card(bundle: str | Path, part: str) -> dict:
    path = Path(bundle) / f"{part}.json"
    if not path.is_file():
        raise WorldModelError(f"no card {str(path)!r}; a bundle holds {', '.join(p + '.json' for p in PARTS)} "
                              f"beside the weights (export_world_model)")
    try:
        card = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise WorldModelError(f"card {str(path)!r} is not readable JSON ({e})") from None
    if not isinstance(card, dict) or card.get("format") != BUNDLE_FORMAT or card.get("kind") != part:
        raise WorldModelError(f"card {str(path)!r} is not a {part} card of bundle format {BUNDLE_FORMAT}")
    return card


def card_config(bundle: str | Path, part: str = "dynamics") -> Config:
    """The config a bundle's part was trained with, from its card alone (checked against the card's
    hash; the weights are not read)."""
    return _card_config(read_card(bundle, part), Path(bundle) / f"{part}.json")


def _load_part(bundle: Path, part: str, cfg: Config, card: dict, device) -> torch.nn.Module:
    path = bundle / f"{part}.pt"
    if not path.is_file():
        raise WorldModelError(f"no weights {str(path)!r}; the card {part}.json expects them")
    digest = sha256_file(path)
    if digest != card.get("sha256"):
        raise WorldModelError(f"weights {str(path)!r} have sha256 {digest[:12]}…, the card says "
                              f"{str(card.get('sha256'))[:12]}… (truncated, replaced or another model)")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # the sha256 matched the card, so the card itself names a foreign file
        raise WorldModelError(f"weights {str(path)!r} do not load as tensors-only torch weights "
                              f"({type(e).__name__}); expected {part} weights of a world-model bundle") from None
    if not isinstance(state, dict) or state.get("kind") != part or "model" not in state:
        raise WorldModelError(f"weights {str(path)!r} are not {part} weights of a world-model bundle")
    module = _build(cfg, part)
    load_weights(module, state["model"], f"weights {str(path)!r}")
    return _frozen(module, device)


def load_world_model(source: str | Path = "golden", profile: str = "small",
                     device: str | torch.device = "cpu") -> WorldModel:
    """The world model of a bundle folder, or of the shipped golden bundle (`source="golden"`:
    `checkpoints/<profile>/`). Verifies sha256s and config hashes; one-line `WorldModelError`s."""
    bundle = golden_dir(profile) if str(source) == "golden" else Path(source)
    if not bundle.is_dir():
        hint = ("the golden model is trained by `make golden-model`" if str(source) == "golden"
                else "expected a bundle folder (tokenizer.pt/.json, dynamics.pt/.json)")
        raise WorldModelError(f"no world-model bundle at {str(bundle)!r}; {hint}")
    cards = {part: read_card(bundle, part) for part in PARTS}
    cfg = _card_config(cards["dynamics"], bundle / "dynamics.json")
    tok_cfg = _card_config(cards["tokenizer"], bundle / "tokenizer.json")
    if to_dict(tok_cfg.tokenizer) != to_dict(cfg.tokenizer):
        raise WorldModelError(f"bundle {str(bundle)!r}: the dynamics card's tokenizer config differs from the "
                              f"tokenizer card's (the dynamics was trained on another tokenizer)")
    link = cards["dynamics"].get("tokenizer_sha256")
    if link is not None and link != cards["tokenizer"].get("sha256"):
        # Both cards can match their own weights while the pair is mixed (an export that stopped
        # half-way, or one file copied from another bundle): the dynamics card names its tokenizer.
        raise WorldModelError(f"bundle {str(bundle)!r}: the dynamics was trained on tokenizer weights "
                              f"{str(link)[:12]}…, the bundle's tokenizer card says "
                              f"{str(cards['tokenizer'].get('sha256'))[:12]}… (a mixed bundle: export it again)")
    tokenizer = _load_part(bundle, "tokenizer", tok_cfg, cards["tokenizer"], device)
    dynamics = _load_part(bundle, "dynamics", cfg, cards["dynamics"], device)
    label = f"golden:{profile}" if str(source) == "golden" else str(bundle)
    return WorldModel(cfg=cfg, tokenizer=tokenizer, dynamics=dynamics, cards=cards, source=label)


def unpack_run(run_dir: str | Path, cfg: Config, module: torch.nn.Module, steps: int) -> Path:
    """Write one verified bundle part as a run folder (`config.yaml` + `checkpoints/last.pt`, model
    weights only), the layout the training stages and `load_tokenizer` read; returns `run_dir`."""
    from dreamer4.config_load import dump_yaml
    from dreamer4.train.checkpoint import save_checkpoint

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(dump_yaml(cfg))
    save_checkpoint(run_dir / "checkpoints" / "last.pt", step=int(steps), model=module.state_dict())
    return run_dir


def load_tokenizer_part(source: str | Path = "golden", profile: str = "small",
                        device: str | torch.device = "cpu") -> tuple[torch.nn.Module, Config, dict]:
    """A bundle's tokenizer alone (sha256 and card checked as `load_world_model` does), with its config
    and card: what an experiment that may reuse only the tokenizer reads (action generalization)."""
    bundle = golden_dir(profile) if str(source) == "golden" else Path(source)
    if not bundle.is_dir():
        raise WorldModelError(f"no world-model bundle at {str(bundle)!r}; "
                              f"{'the golden model is trained by `make golden-model`' if str(source) == 'golden' else 'expected a bundle folder'}")
    card = read_card(bundle, "tokenizer")
    cfg = _card_config(card, bundle / "tokenizer.json")
    return _load_part(bundle, "tokenizer", cfg, card, device), cfg, card


def _run_config(run_dir: Path) -> Config:
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise WorldModelError(f"no config {str(path)!r}; expected a training run folder")
    return merge(Config(), yaml.safe_load(path.read_text()), str(path))


def _run_record(run_dir: Path) -> dict:
    path = run_dir / "results.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def from_runs(tokenizer_run: str | Path, dynamics_run: str | Path,
              device: str | torch.device = "cpu") -> WorldModel:
    """The world model of a tokenizer run folder and a dynamics run folder (their `checkpoints/last.pt`)."""
    tokenizer_run, dynamics_run = Path(tokenizer_run), Path(dynamics_run)
    cfg, tok_cfg = _run_config(dynamics_run), _run_config(tokenizer_run)
    if to_dict(tok_cfg.tokenizer) != to_dict(cfg.tokenizer):
        raise WorldModelError(f"dynamics run {str(dynamics_run)!r} was trained with another tokenizer config than "
                              f"the tokenizer run {str(tokenizer_run)!r}")
    modules, cards = {}, {}
    for part, run, part_cfg in (("tokenizer", tokenizer_run, tok_cfg), ("dynamics", dynamics_run, cfg)):
        ckpt_path = run / "checkpoints" / "last.pt"
        if not ckpt_path.is_file():
            raise WorldModelError(f"no checkpoint {str(ckpt_path)!r}; train the {part} first")
        ckpt = load_checkpoint(ckpt_path, map_location=device)
        module = _build(part_cfg, part)
        load_weights(module, ckpt["model"], f"checkpoint {str(ckpt_path)!r}")
        modules[part] = _frozen(module, device)
        record = _run_record(run)
        cards[part] = {"kind": part, "config_hash": config_hash(part_cfg), "steps": int(ckpt["step"]),
                       "train_time_s": record.get("train_time_s"), "run_dir": str(run)}
    return WorldModel(cfg=cfg, tokenizer=modules["tokenizer"], dynamics=modules["dynamics"], cards=cards,
                      source=str(dynamics_run))


def export_world_model(tokenizer_run: str | Path, dynamics_run: str | Path, out_dir: str | Path,
                       card_extra: dict[str, dict] | None = None) -> dict[str, dict]:
    """Write a bundle from two run folders: float weights only (no optimizer or RNG state), each with
    its card. `card_extra[part]` adds entries (scores, sampler settings, departures, data checksum,
    description) to that part's card. Returns the cards.

    Both runs are read and checked (same tokenizer config, weights that fit the configs) before any
    file is written, and the dynamics card records the tokenizer weights' sha256, so a bundle
    cannot silently pair a dynamics model with a tokenizer it was not trained on."""
    from dreamer4.records import provenance

    out_dir = Path(out_dir)
    runs = {"tokenizer": Path(tokenizer_run), "dynamics": Path(dynamics_run)}
    cfgs = {part: _run_config(run) for part, run in runs.items()}
    if to_dict(cfgs["tokenizer"].tokenizer) != to_dict(cfgs["dynamics"].tokenizer):
        raise WorldModelError(f"dynamics run {str(runs['dynamics'])!r} was trained with another tokenizer config "
                              f"than the tokenizer run {str(runs['tokenizer'])!r}")
    blobs, steps = {}, {}
    for part, run in runs.items():
        ckpt_path = run / "checkpoints" / "last.pt"
        if not ckpt_path.is_file():
            raise WorldModelError(f"no checkpoint {str(ckpt_path)!r}; train the {part} first")
        ckpt = load_checkpoint(ckpt_path)
        weights = {k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
        load_weights(_build(cfgs[part], part), weights, f"checkpoint {str(ckpt_path)!r}")
        buf = io.BytesIO()
        torch.save({"format": BUNDLE_FORMAT, "kind": part, "model": weights}, buf)
        blobs[part], steps[part] = buf.getvalue(), int(ckpt["step"])
    cards = {}
    for part, run in runs.items():
        path = atomic_write_bytes(out_dir / f"{part}.pt", blobs[part])
        record = _run_record(run)
        card: dict[str, Any] = {
            "format": BUNDLE_FORMAT, "kind": part,
            # canonical: fields added to the config later are left out at their default, so a card
            # reads the same on older and newer code (and its hash stays `config_hash`)
            "config": canonical(to_dict(cfgs[part]), Config), "config_hash": config_hash(cfgs[part]),
            "steps": steps[part], "train_time_s": record.get("train_time_s"),
            "trained": {"provenance": record.get("provenance")},
            "exported": {"provenance": provenance()},
            "sha256": hashlib.sha256(blobs[part]).hexdigest(), "bytes": path.stat().st_size,
        }
        if part == "dynamics":
            card["tokenizer_sha256"] = cards["tokenizer"]["sha256"]
        card.update((card_extra or {}).get(part, {}))
        atomic_write_json(out_dir / f"{part}.json", card)
        cards[part] = card
    return cards
