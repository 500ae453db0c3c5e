"""The offline diamond challenge's spec (`ablations/diamond.yaml`, paper §4.1): its rows (reference
actors and learned agents), claims and the paper's columns, strictly checked (errors name the spec
and key), and each row's config. Shared by the runner (`dreamer4.experiments.diamond`) and the
tables (`dreamer4.experiments.diamond_report`), which read result files only.

Row config order: profile → --config files → spec `base` → `profiles.<profile>` → the `from` row's
overrides → the row's → `training.<profile>.<phase>` (the row's training phase: `agent` for Phase 2
rows, `imagine` for Phase 3 rows) → command line (`row_config`); a learned row at training seed S
then gets `seed = loader.seed = S` (`seeded`). Milestone names are the paper's items (`PAPER_NAMES`);
`MAPPED` are those with a Crafter achievement (docs/tasks.md).

Claims carry their verdict rule (`expect`, `tolerance`, fixed before the run) and are decided by the
interval rules of `dreamer4.report.claims` on per-seed values (`CLAIM_KINDS`: the metric each kind
compares as a ratio better / worse).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Sequence

import yaml

from dreamer4.config import PROFILES, Config
from dreamer4.config_load import load_config
from dreamer4.errors import ConfigError
from dreamer4.envs.tasks import MILESTONES
from dreamer4.records import canonical, to_dict

SPEC = Path(__file__).resolve().parents[2] / "ablations" / "diamond.yaml"
ROW_KINDS = ("random", "contractor", "agent", "imagine")
LEARNED = ("agent", "imagine")
# claim kind → (what the per-seed value is, the direction the paper's claim predicts for better/worse)
CLAIM_KINDS = {"success": "mean per-episode fraction of the milestones reached",
               "speed": "mean env steps to the milestones both rows reach",
               "survival": "mean episode length (env steps)",
               "crafter": "Crafter score (Hafner 2021) over the 22 achievements"}
EXPECTS = ("increase", "decrease", "no_increase", "no_decrease", "no_change")
PAPER_NAMES = {"log": "Log", "planks": "Planks", "crafting_table": "Crafting table", "stick": "Stick",
               "wooden_pickaxe": "Wooden pickaxe", "cobblestone": "Cobblestone", "stone_pickaxe": "Stone pickaxe",
               "iron_ore": "Iron ore", "furnace": "Furnace", "iron_ingot": "Iron ingot",
               "iron_pickaxe": "Iron pickaxe", "diamond": "Diamond"}
MAPPED = {m.name: m.achievement for m in MILESTONES if m.mapped}


# --------------------------------------------------------------------------- spec


_ID = re.compile(r"^[a-z][a-z0-9_]*$")


TOP_KEYS = ("version", "experiment", "description", "base", "profiles", "training", "seeds", "rows", "claims",
            "paper", "scoreboard")
CLAIM_KEYS = ("id", "name", "kind", "better", "worse", "milestones", "expect", "tolerance")
ROW_KEYS = ("id", "name", "kind", "paper", "overrides", "from")


@dataclasses.dataclass(frozen=True)
class Row:
    id: str  # names the result file and the claims' rows
    name: str  # as printed in the tables
    kind: str  # random | contractor | agent (Phase 2) | imagine (Phase 3)
    paper: str | None = None  # the paper's column for this agent (None: ours only)
    overrides: tuple[tuple[str, Any], ...] = ()
    source: str | None = None  # `from`: the agent row whose Phase 2 run an imagine row starts from


@dataclasses.dataclass(frozen=True)
class Spec:
    rows: tuple[Row, ...]
    base: tuple[tuple[str, Any], ...]
    claims: tuple[dict, ...]
    paper: dict
    version: int
    path: str
    profiles: dict = dataclasses.field(default_factory=dict)  # {profile: overrides after `base`}
    training: dict = dataclasses.field(default_factory=dict)  # {profile: {"agent"|"imagine": overrides}}
    seeds: tuple[int, ...] = (0,)  # training seeds of the learned rows
    scoreboard: dict = dataclasses.field(default_factory=dict)  # published Crafter scores (reference only)

    def row(self, rid: str) -> Row:
        for r in self.rows:
            if r.id == rid:
                return r
        raise ConfigError(f"diamond spec has no row {rid!r}; rows: {', '.join(r.id for r in self.rows)}")


def _pairs(mapping: Any, where: str) -> tuple[tuple[str, Any], ...]:
    if mapping is None:
        return ()
    if not isinstance(mapping, dict):
        raise ConfigError(f"{where}: overrides must be a mapping of dotted keys, got {mapping!r}")
    return tuple(mapping.items())


def load_spec(path: str | Path = SPEC) -> Spec:
    """Parse and check a diamond spec (see ablations/diamond.yaml); errors name the spec and key."""
    path = Path(path)
    data = yaml.safe_load(path.read_text())
    unknown = set(data) - set(TOP_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown top-level keys {sorted(unknown)}; valid: {', '.join(TOP_KEYS)}")
    rows = []
    for i, r in enumerate(data.get("rows") or []):
        bad = set(r) - set(ROW_KEYS)
        if bad or not _ID.match(str(r.get("id", ""))) or "name" not in r or r.get("kind") not in ROW_KINDS:
            raise ConfigError(f"{path}: row {i} {r!r}: needs an id (lower_snake), a name and a kind in "
                              f"{ROW_KINDS}; unknown keys {sorted(bad)} (valid: {', '.join(ROW_KEYS)})")
        rows.append(Row(r["id"], r["name"], r["kind"], r.get("paper"),
                        _pairs(r.get("overrides"), f"{path} row {r['id']}"), r.get("from")))
    ids = [r.id for r in rows]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{path}: row ids must be unique: {ids}")
    for r in rows:
        if r.kind == "imagine" and (r.source not in ids or next(x for x in rows if x.id == r.source).kind != "agent"):
            raise ConfigError(f"{path}: imagine row {r.id!r} needs `from:` naming an agent row")
        if r.kind in ("random", "contractor") and (r.overrides or r.source):
            raise ConfigError(f"{path}: reference row {r.id!r} takes no overrides or `from`")
    paper = data.get("paper") or {}
    cols = paper.get("columns", [])
    for table in ("success", "timing"):
        for item, values in (paper.get(table) or {}).items():
            if item not in PAPER_NAMES or len(values) != len(cols):
                raise ConfigError(f"{path}: paper.{table}.{item}: unknown item or not {len(cols)} values")
    claim_ids = []
    for c in data.get("claims") or []:
        bad_keys = set(c) - set(CLAIM_KEYS)
        if bad_keys or not _ID.match(str(c.get("id", ""))) or "name" not in c:
            raise ConfigError(f"{path}: claim {c!r} needs an id (lower_snake) and a name; unknown keys "
                              f"{sorted(bad_keys)} (valid: {', '.join(CLAIM_KEYS)})")
        claim_ids.append(c["id"])
        if c.get("kind") not in CLAIM_KINDS or c.get("better") not in ids or c.get("worse") not in ids:
            raise ConfigError(f"{path}: claim {c['id']!r} needs kind {'|'.join(CLAIM_KINDS)} and row ids better/worse")
        if c.get("expect") not in EXPECTS or not isinstance(c.get("tolerance"), (int, float)) or c["tolerance"] < 0:
            raise ConfigError(f"{path}: claim {c['id']!r} needs expect in {EXPECTS} and a tolerance ≥ 0 "
                              f"(the verdict rule is fixed before the run)")
        if c["kind"] in ("success", "speed"):
            bad = [m for m in c.get("milestones", []) if m not in MAPPED]
            if bad or not c.get("milestones"):
                raise ConfigError(f"{path}: claim {c['id']!r}: milestones must be mapped ones, got {bad}")
        elif c.get("milestones"):
            raise ConfigError(f"{path}: claim {c['id']!r} of kind {c['kind']} takes no milestones")
    if len(set(claim_ids)) != len(claim_ids):
        raise ConfigError(f"{path}: claim ids must be unique: {claim_ids}")
    profiles = data.get("profiles") or {}
    if not isinstance(profiles, dict) or set(profiles) - set(PROFILES):
        raise ConfigError(f"{path}: profiles must map profile names ({', '.join(PROFILES)}) to overrides, "
                          f"got {profiles!r}")
    training = data.get("training") or {}
    if not isinstance(training, dict) or set(training) - set(PROFILES) or any(
            not isinstance(v, dict) or set(v) - {"agent", "imagine"} for v in training.values()):
        raise ConfigError(f"{path}: training must map profile names to {{agent: overrides, imagine: overrides}}, "
                          f"got {training!r}")
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or any(not isinstance(x, int) or x < 0 for x in seeds) \
            or len(set(seeds)) != len(seeds):
        raise ConfigError(f"{path}: seeds must be a non-empty list of distinct integers ≥ 0, got {seeds!r}")
    return Spec(tuple(rows), _pairs(data.get("base"), f"{path} base"), tuple(data.get("claims") or ()),
                paper, int(data.get("version", 0)), str(path),
                {k: _pairs(v, f"{path} profiles.{k}") for k, v in profiles.items()},
                {p: {ph: _pairs(o, f"{path} training.{p}.{ph}") for ph, o in v.items()} for p, v in training.items()},
                tuple(seeds), dict(data.get("scoreboard") or {}))


def _as_overrides(pairs: Sequence[tuple[str, Any]]) -> list[str]:
    # JSON is YAML flow syntax, so `parse_overrides` reads every value back with its type.
    return [f"{k}={json.dumps(v)}" for k, v in pairs]


def row_config(spec: Spec, row: Row | None, profile: str, overrides: Sequence[str] = (),
               files: Sequence[str | Path] = ()) -> Config:
    """profile → `files` (--config) → spec `base` → `profiles.<profile>` → `from` row's overrides →
    row's → `training.<profile>.<phase>` → command line. `row=None`: the shared base config (data,
    tokenizer, world model, evaluation settings)."""
    pairs = list(spec.base) + list(spec.profiles.get(profile, ()))
    if row is not None and row.source is not None:
        pairs += list(spec.row(row.source).overrides)
    if row is not None:
        pairs += list(row.overrides)
        if row.kind in LEARNED:
            pairs += list(spec.training.get(profile, {}).get(row.kind, ()))
    return load_config(profile, files=files, overrides=_as_overrides(pairs) + list(overrides))


STAGE_SECTIONS = {
    "tokenizer": ("tokenizer",),
    "dynamics": ("tokenizer", "dynamics", "objective"),
    "agent": ("seed", "tokenizer", "dynamics", "objective", "sampling", "loader", "optim", "train", "agent"),
    "imagine": ("seed", "tokenizer", "dynamics", "objective", "sampling", "loader", "optim", "train", "agent",
                "imagine"),
}
EVAL_SECTIONS = ("env", "contractor", "diamond")


def config_sections(cfg: Config | dict, names: Sequence[str]) -> dict:
    """The named sections of a config (or of a stored result's config dict), as compared: JSON
    types, fields added since with their default value dropped (`config.canonical`)."""
    d = json.loads(json.dumps(cfg if isinstance(cfg, dict) else to_dict(cfg), default=list))
    d = canonical(d)
    return {k: d.get(k) for k in names}


def result_sections(row: Row) -> tuple[str, ...]:
    """The config sections a row's evaluation (seed file) is identified by, beside its checkpoint."""
    return EVAL_SECTIONS if row.kind not in LEARNED else STAGE_SECTIONS[row.kind] + EVAL_SECTIONS


WM_SECTIONS = ("tokenizer", "dynamics", "objective")  # what a bundle's card fixes for every row


def world_model_config(cfg: Config) -> Config | None:
    """The config of the bundle `diamond.world_model` names ("golden": the shipped one of the profile, or
    a bundle folder), read from its card; None for "runs" (the rows train their own)."""
    source = cfg.diamond.world_model
    if source == "runs":
        return None
    from dreamer4.world_model import card_config, golden_dir

    return card_config(golden_dir(cfg.profile) if source == "golden" else Path(source))


def with_world_model(cfg: Config, wm: Config | None) -> Config:
    """A row config with the bundle's tokenizer / dynamics / objective sections (`wm`; None: unchanged)."""
    if wm is None:
        return cfg
    return dataclasses.replace(cfg, **{k: copy.deepcopy(getattr(wm, k)) for k in WM_SECTIONS})


def row_configs(spec: Spec, profile: str, overrides: Sequence[str] = (),
                files: Sequence[str | Path] = ()) -> tuple[Config, dict[str, Config]]:
    """The shared base config and every row's, as the harness runs them (the world model's sections
    applied; `seeded` gives a learned row's config at a training seed)."""
    base = row_config(spec, None, profile, overrides, files)
    wm = world_model_config(base)
    return with_world_model(base, wm), {r.id: with_world_model(row_config(spec, r, profile, overrides, files), wm)
                                        for r in spec.rows}


def seeded(cfg: Config, seed: int) -> Config:
    """A learned row at training seed S: `seed` and `loader.seed` set to S (init, objective noise, data
    order, acting noise), so rows at one seed share their draws (paired, as the cascade's)."""
    return dataclasses.replace(cfg, seed=seed, loader=dataclasses.replace(cfg.loader, seed=seed))
