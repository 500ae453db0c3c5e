"""Declarative experiment specs (`ablations/*.yaml`): the data classes and strict loading.

A spec names experiments and holds no code (DESIGN §4): a `base` of config overrides and an
ordered list of `rows`, each applied on top of the previous row's resolved config (cumulative, as
`tab:ablations` reads), with the paper's numbers and, optionally, `claims` about them and an
evaluation-only `sweep`. The format is documented in docs/cascade.md; `load_spec` checks it
strictly (unknown keys name the valid ones, config keys are checked against the typed config).
Resolution and display live in dreamer4.experiments.resolve: `resolve(spec, profile)` turns a
spec into one validated `Config` per row, `format_rows` prints them (`dreamer4 spec show`).

Resolution at a profile:  profile config → `base` → `profiles.<profile>` → row 1 → row 2 → …

Override values (dotted leaf keys of `dreamer4.config.Config`):
- a literal: set the field (type-checked by `dreamer4.config_load.merge`);
- an operator mapping, evaluated against the *parent* (the previous row's resolved config; for
  `base`, the profile config), so the order of keys inside a row never matters:
    {times: n}               parent's value × n
    {div: n}                 parent's value ÷ n (integers must divide exactly)
    {from: profile}          this key's value in the profile config
    {from: a.b}              the parent's value of another key
    {from: profile, div: 4}  a source, then a scale
  This is how sizes stay relative: a profile holds the final design at its scale, and the cascade
  says "N_z = a quarter of the profile's, then ×2, then ×2" instead of numbers tied to one scale.

Every resolved row is validated as a trainable config (`check_config`: cross-field checks, K must
divide K_max, T2 > C when long batches are drawn, and the dynamics model built on the meta device)
and must change something (a row that is a no-op at some profile is an error, not a silent
duplicate). Errors are `SpecError` (a `ConfigError`) naming the spec, the row and the profile.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dreamer4.config import PROFILES, Config
from dreamer4.config_load import closest_keys, merge
from dreamer4.errors import ConfigError
from dreamer4.records import config_hash

# Metrics a spec may declare (its table columns), and which direction is better.
METRICS = {"train_step_s": "lower", "fps": "higher", "fvd": "lower", "kvd": "lower"}
EXPECTATIONS = ("increase", "decrease", "no_increase", "no_decrease", "no_change")
OPERATORS = ("from", "times", "div")

TOP_KEYS = ("extends", "version", "experiment", "description", "metrics", "seeds", "budget", "base", "profiles",
            "rows", "sweep", "claims")
ROW_KEYS = ("id", "name", "overrides", "paper", "note")
SWEEP_KEYS = ("key", "values")
CLAIM_KEYS = ("id", "claim", "checks")
CHECK_KEYS = ("metric", "row", "vs", "expect", "tolerance", "level")
# Config fields a spec may not set: the profile is chosen by `resolve`.
RESERVED = ("profile",)

_ID = re.compile(r"^[a-z][a-z0-9_]*$")


class SpecError(ConfigError):
    """A spec is malformed or resolves to an invalid config; the message names spec, row, key."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Op:
    """A relative override value: `source` (None = this key of the parent, "profile" = this key of
    the profile config, else another dotted key of the parent), then × `times` or ÷ `div`."""

    source: str | None = None
    times: float | None = None
    div: float | None = None

    def describe(self) -> str:
        parts = [f"from: {self.source}"] if self.source else []
        parts += [f"times: {self.times}"] if self.times is not None else []
        parts += [f"div: {self.div}"] if self.div is not None else []
        return "{" + ", ".join(parts) + "}"


@dataclass(frozen=True)
class Check:
    """ratio = metric(row) / metric(vs), expected to `expect` by more than `tolerance`, decided by the
    ratio's `level` (two-sided) interval over seeds (`dreamer4.report.claims`)."""

    metric: str
    row: str  # "row_id" or "row_id@sweep_value"
    vs: str
    expect: str
    tolerance: float
    level: float = 0.95


@dataclass(frozen=True)
class Claim:
    id: str
    claim: str
    checks: tuple[Check, ...]


@dataclass(frozen=True)
class Sweep:
    """An evaluation-only sweep: each row is trained once and measured at every value of `key`."""

    key: str
    values: tuple


@dataclass(frozen=True)
class RowSpec:
    id: str
    name: str
    overrides: dict  # dotted key → literal | Op
    paper: dict  # metric → number | None (the paper's value)
    note: str = ""


@dataclass(frozen=True)
class Spec:
    path: Path
    version: int
    experiment: str
    description: str
    metrics: tuple[str, ...]
    base: dict
    profiles: dict  # profile → overrides
    rows: tuple[RowSpec, ...]
    sweep: Sweep | None
    claims: tuple[Claim, ...]
    seeds: dict = dataclasses.field(default_factory=dict)  # profile → seeds; "*" = every other profile
    budget: dict = dataclasses.field(default_factory=dict)  # profile → training FLOPs per row

    def seeds_at(self, profile: str) -> tuple[int, ...]:
        """The seeds every row runs at `profile` (the spec's `seeds`; (0,) when it has none)."""
        return tuple(self.seeds.get(profile, self.seeds.get("*", (0,))))

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.rows)

    def row(self, row_id: str) -> RowSpec:
        for r in self.rows:
            if r.id == row_id:
                return r
        raise SpecError(f"{self.path}: no row {row_id!r}; {closest_keys(row_id, self.ids)}")


@dataclass(frozen=True)
class SweepPoint:
    value: Any
    config: Config


@dataclass(frozen=True)
class ResolvedRow:
    """One row at one profile: its full config and what it changed relative to its parent."""

    index: int  # 0-based position in the spec
    id: str
    name: str
    config: Config
    diff: dict  # dotted key → (parent value, this row's value); row 0's parent is the profile config
    paper: dict
    parent: str | None  # previous row's id (None: the profile config)
    sweep: tuple[SweepPoint, ...] = ()
    model: dict = dataclasses.field(default_factory=dict)  # `check_config`'s summary ({} unchecked)
    seeds: tuple[int, ...] = (0,)
    flops_per_step: float | None = None  # with a spec budget: the count `train.steps` was derived from
    # Training stages run before `config`'s, in order, as (name, config): e.g. a recipe's pretraining,
    # whose weights `config`'s training continues from (actgen at a recipe's profile). `config` is the
    # row's final stage: the model that is evaluated and whose hash identifies the row.
    stages: tuple[tuple[str, Config], ...] = ()

    @property
    def config_hash(self) -> str:
        return config_hash(self.config)

    def at_seed(self, seed: int) -> "ResolvedRow":
        """This row at one seed: `seed` and `loader.seed` set to it (model init, objective noise, data
        order, generation noise), so rows at the same seed share their random draws (paired)."""
        def seeded(cfg: Config) -> Config:
            return dataclasses.replace(cfg, seed=seed, loader=dataclasses.replace(cfg.loader, seed=seed))

        return dataclasses.replace(self, config=seeded(self.config),
                                   sweep=tuple(SweepPoint(p.value, seeded(p.config)) for p in self.sweep),
                                   stages=tuple((name, seeded(cfg)) for name, cfg in self.stages))


# --------------------------------------------------------------------------- loading


def _fail(where: str, msg: str) -> typing.NoReturn:
    raise SpecError(f"{where}: {msg}")


def _check_keys(data: Any, valid: tuple[str, ...], where: str, required: tuple[str, ...] = ()) -> dict:
    if not isinstance(data, dict):
        _fail(where, f"expected a mapping with keys {', '.join(valid)}, got {data!r}")
    for key in data:
        if key not in valid:
            _fail(where, f"unknown key {key!r}; {closest_keys(str(key), valid)}")
    for key in required:
        if key not in data:
            _fail(where, f"missing required key {key!r}")
    return data


def _nest(dotted: dict) -> dict:
    out: dict = {}
    for key, value in dotted.items():
        node = out
        *head, last = key.split(".")
        for part in head:
            node = node.setdefault(part, {})
        node[last] = value
    return out


def leaf_type(key: str, where: str) -> Any:
    """Type of the config leaf `key` (dotted); unknown keys raise the config's own error."""
    if not isinstance(key, str) or not key:
        _fail(where, f"override keys must be dotted config keys, got {key!r}")
    tp: Any = Config
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not dataclasses.is_dataclass(tp):
            _fail(where, f"{'.'.join(parts[:i])!r} is a field, not a section: {key!r} does not exist")
        hints = typing.get_type_hints(tp)
        if part not in hints:
            try:  # let the config produce its standard message (closest keys, valid keys)
                merge(Config(), _nest({key: None}))
            except ConfigError as e:
                _fail(where, str(e))
            _fail(where, f"unknown config key {key!r}")  # pragma: no cover
        tp = hints[part]
    if dataclasses.is_dataclass(tp):
        _fail(where, f"{key!r} is a config section; overrides name fields (e.g. {key}.<field>)")
    if key in RESERVED:
        _fail(where, f"{key!r} cannot be set by a spec (it is chosen by --profile)")
    return tp


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _parse_value(key: str, value: Any, where: str) -> Any:
    if not isinstance(value, dict):
        return value
    where = f"{where}: {key}"
    _check_keys(value, OPERATORS, where)
    if not value:
        _fail(where, f"an operator needs one of {', '.join(OPERATORS)}")
    if "times" in value and "div" in value:
        _fail(where, "give either times or div, not both")
    for name in ("times", "div"):
        if name in value and not (_number(value[name]) and value[name] > 0):
            _fail(where, f"{name} must be a positive number, got {value[name]!r}")
    source = value.get("from")
    if source is not None and source != "profile":
        leaf_type(source, f"{where}: from")
    return Op(source=source, times=value.get("times"), div=value.get("div"))


def _parse_overrides(data: Any, where: str) -> dict:
    if data is None:
        return {}
    if not isinstance(data, dict):
        _fail(where, f"overrides must be a mapping of dotted config keys, got {data!r}")
    out = {}
    for key, value in data.items():
        leaf_type(key, where)
        out[key] = _parse_value(key, value, where)
    return out


def _parse_check(data: Any, where: str, metrics: tuple[str, ...]) -> Check:
    _check_keys(data, CHECK_KEYS, where, required=("metric", "row", "vs", "expect"))
    if data["metric"] not in metrics:
        _fail(where, f"metric {data['metric']!r} is not one of the spec's metrics {', '.join(metrics)}")
    if data["expect"] not in EXPECTATIONS:
        _fail(where, f"expect {data['expect']!r} is not one of {', '.join(EXPECTATIONS)}")
    tol = data.get("tolerance", 0.0)
    if not _number(tol) or tol < 0:
        _fail(where, f"tolerance must be a number ≥ 0, got {tol!r}")
    level = data.get("level", 0.95)
    if not _number(level) or not 0.5 <= level < 1:
        _fail(where, f"level (of the two-sided interval) must lie in [0.5, 1), got {level!r}")
    return Check(metric=data["metric"], row=str(data["row"]), vs=str(data["vs"]), expect=data["expect"],
                 tolerance=float(tol), level=float(level))


def _parse_seeds(data: Any, where: str) -> dict:
    """`seeds: [0, 1]` (every profile) or `seeds: {small: [0, 1, 2], smoke: [0, 1]}`."""
    if data is None:
        return {}
    per_profile = data if isinstance(data, dict) else {"*": data}
    out = {}
    for name, seeds in per_profile.items():
        key = f"{where}: seeds" + (f".{name}" if name != "*" else "")
        if name != "*" and name not in PROFILES:
            _fail(key, f"unknown profile {name!r}; {closest_keys(str(name), PROFILES)}")
        if not isinstance(seeds, list) or not seeds:
            _fail(key, f"expected a non-empty list of distinct integer seeds ≥ 0, got {seeds!r}")
        for s in seeds:
            if not isinstance(s, int) or isinstance(s, bool) or s < 0:
                _fail(key, f"seed {s!r} is not an integer ≥ 0")
        if len(set(seeds)) != len(seeds):
            _fail(key, f"seeds must be distinct, got {seeds!r}")
        out[name] = tuple(seeds)
    return out


def _parse_budget(data: Any, where: str) -> dict:
    """`budget: {small: 4.0e12}`: training FLOPs per row at each profile (`dreamer4.train.budget`)."""
    if data is None:
        return {}
    if not isinstance(data, dict):
        _fail(f"{where}: budget", f"expected a mapping of profile → training FLOPs per row, got {data!r}")
    data = dict(data)
    for name, flops in data.items():
        if isinstance(flops, str):  # YAML 1.1 reads 4.0e12 (no sign after e) as a string
            try:
                data[name] = flops = float(flops)
            except ValueError:
                pass
        if name not in PROFILES:
            _fail(f"{where}: budget", f"unknown profile {name!r}; {closest_keys(str(name), PROFILES)}")
        if not _number(flops) or flops <= 0:
            _fail(f"{where}: budget.{name}", f"expected a positive number of FLOPs, got {flops!r}")
    return {name: float(flops) for name, flops in data.items()}


def split_ref(ref: str) -> tuple[str, str | None]:
    """"row@4" → ("row", "4"); "row" → ("row", None)."""
    row, _, at = ref.partition("@")
    return row, (at or None)


def read_spec_file(path: Path) -> Any:
    """A spec file's YAML (safe_load); a missing file or bad YAML is a one-line SpecError naming it."""
    if not path.is_file():
        raise SpecError(f"spec file {str(path)!r} does not exist")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SpecError(f"spec file {str(path)!r} is not valid YAML: {e}") from None


def _read_spec(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """A spec file's data with `extends: <file>` (relative to it) resolved: the parent's keys, then
    this file's — each top-level key replaced whole, except `profiles`, merged per profile and key."""
    data = read_spec_file(path)
    if not isinstance(data, dict) or "extends" not in data:
        return data
    if path.resolve() in seen:
        _fail(str(path), f"extends itself through {' → '.join(map(str, seen))}")
    parent_path = path.parent / str(data.pop("extends"))
    parent = _read_spec(parent_path, seen + (path.resolve(),))
    if not isinstance(parent, dict):
        _fail(str(path), f"extends {str(parent_path)!r}, which is not a spec mapping")
    profiles = {name: dict(ov or {}) for name, ov in (parent.get("profiles") or {}).items()}
    for name, ov in (data.get("profiles") or {}).items():
        profiles[name] = {**profiles.get(name, {}), **(ov or {})}
    merged = {**parent, **data}
    if profiles:
        merged["profiles"] = profiles
    return merged


def load_spec(path: str | Path) -> Spec:
    """Read and strictly validate a spec file (profile-independent checks; see `resolve`)."""
    path = Path(path)
    data = _read_spec(path)
    where = str(path)
    _check_keys(data, TOP_KEYS, where, required=("version", "experiment", "metrics", "rows"))
    version = data["version"]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        _fail(where, f"version must be an integer ≥ 1, got {version!r}")
    experiment = data["experiment"]
    if not isinstance(experiment, str) or not _ID.match(experiment):
        _fail(where, f"experiment must be a lower-case identifier (it names results/<experiment>/), got {experiment!r}")
    metrics = data["metrics"]
    if not isinstance(metrics, list) or not metrics or any(m not in METRICS for m in metrics):
        _fail(where, f"metrics must be a non-empty list drawn from {', '.join(METRICS)}, got {metrics!r}")
    metrics = tuple(metrics)

    base = _parse_overrides(data.get("base"), f"{where}: base")
    profiles_data = data.get("profiles") or {}
    if not isinstance(profiles_data, dict):
        _fail(where, f"profiles must map profile names to overrides, got {profiles_data!r}")
    profiles = {}
    for name, overrides in profiles_data.items():
        if name not in PROFILES:
            _fail(f"{where}: profiles", f"unknown profile {name!r}; {closest_keys(str(name), PROFILES)}")
        profiles[name] = _parse_overrides(overrides, f"{where}: profiles.{name}")

    sweep = None
    if data.get("sweep") is not None:
        s = _check_keys(data["sweep"], SWEEP_KEYS, f"{where}: sweep", required=SWEEP_KEYS)
        leaf_type(s["key"], f"{where}: sweep")
        if not s["key"].startswith("sampling."):
            _fail(f"{where}: sweep", f"key {s['key']!r} is not an evaluation setting: a sweep measures one "
                                     f"trained model at several values, so only sampling.* keys may be swept")
        values = s["values"]
        if not isinstance(values, list) or not values or len(set(map(str, values))) != len(values):
            _fail(f"{where}: sweep", f"values must be a non-empty list of distinct values, got {values!r}")
        sweep = Sweep(key=s["key"], values=tuple(values))

    rows_data = data["rows"]
    if not isinstance(rows_data, list) or not rows_data:
        _fail(where, "rows must be a non-empty list")
    rows, seen = [], set()
    for i, r in enumerate(rows_data):
        rwhere = f"{where}: rows[{i}]"
        _check_keys(r, ROW_KEYS, rwhere, required=("id", "name"))
        rid, name = r["id"], r["name"]
        if not isinstance(rid, str) or not _ID.match(rid):
            _fail(rwhere, f"id must be a lower-case identifier (it names the result file), got {rid!r}")
        if rid in seen:
            _fail(rwhere, f"duplicate row id {rid!r}")
        seen.add(rid)
        if not isinstance(name, str) or not name:
            _fail(rwhere, f"name must be a non-empty string, got {name!r}")
        rwhere = f"{where}: row {rid!r} ({name})"
        paper = r.get("paper") or {}
        _check_keys(paper, metrics, f"{rwhere}: paper")
        for m, v in paper.items():
            if v is not None and not _number(v):
                _fail(f"{rwhere}: paper", f"{m} must be a number or null, got {v!r}")
        rows.append(RowSpec(id=rid, name=name, overrides=_parse_overrides(r.get("overrides"), rwhere),
                            paper=dict(paper), note=str(r.get("note") or "")))

    claims, claim_ids = [], set()
    sweep_values = {str(v) for v in sweep.values} if sweep else set()
    for i, c in enumerate(data.get("claims") or []):
        cwhere = f"{where}: claims[{i}]"
        _check_keys(c, CLAIM_KEYS, cwhere, required=CLAIM_KEYS)
        if not isinstance(c["id"], str) or not _ID.match(c["id"]) or c["id"] in claim_ids:
            _fail(cwhere, f"claim id must be a unique lower-case identifier, got {c['id']!r}")
        claim_ids.add(c["id"])
        if not isinstance(c["checks"], list) or not c["checks"]:
            _fail(cwhere, "checks must be a non-empty list")
        checks = tuple(_parse_check(k, f"{cwhere}.checks[{j}]", metrics) for j, k in enumerate(c["checks"]))
        for k in checks:
            for ref in (k.row, k.vs):
                rid, at = split_ref(ref)
                if rid not in seen:
                    _fail(cwhere, f"unknown row {rid!r}; {closest_keys(rid, seen)}")
                if sweep and (at is None or at not in sweep_values):
                    _fail(cwhere, f"row reference {ref!r}: this spec sweeps {sweep.key}, so name one point "
                                  f"as row@value with value in {', '.join(map(str, sweep.values))}")
                if not sweep and at is not None:
                    _fail(cwhere, f"row reference {ref!r}: this spec has no sweep; name a plain row id")
        claims.append(Claim(id=c["id"], claim=str(c["claim"]), checks=checks))

    seeds = _parse_seeds(data.get("seeds"), where)
    budget = _parse_budget(data.get("budget"), where)
    for name in budget:
        if "train.steps" in profiles.get(name, {}) or "train.steps" in base:
            _fail(f"{where}: budget.{name}", "the budget derives train.steps; do not also set train.steps")
    return Spec(path=path, version=version, experiment=experiment, description=str(data.get("description") or ""),
                metrics=metrics, base=base, profiles=profiles, rows=tuple(rows), sweep=sweep, claims=tuple(claims),
                seeds=seeds, budget=budget)
