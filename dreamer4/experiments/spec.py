"""Declarative experiment specs (`ablations/*.yaml`): strict loading and per-profile resolution.

A spec names experiments and holds no code (DESIGN §4): a `base` of config overrides and an
ordered list of `rows`, each applied on top of the previous row's resolved config (cumulative, as
`tab:ablations` reads), with the paper's numbers and, optionally, `claims` about them and an
evaluation-only `sweep`. The format is documented in docs/cascade.md; `load_spec` checks it
strictly (unknown keys name the valid ones, config keys are checked against the typed config) and
`resolve(spec, profile)` turns it into one validated `Config` per row.

Resolution at a profile:  profile config → `base` → `profiles.<profile>` → row 1 → row 2 → …

Override values (dotted leaf keys of `dreamer4.config.Config`):
- a literal: set the field (type-checked by `dreamer4.config.merge`);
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

from dreamer4.config import PROFILES, Config, ConfigError, _closest, config_hash, load_config, merge, validate

# Metrics a spec may declare (its table columns), and which direction is better.
METRICS = {"train_step_s": "lower", "fps": "higher", "fvd": "lower"}
EXPECTATIONS = ("increase", "decrease", "no_increase", "no_decrease")
OPERATORS = ("from", "times", "div")

TOP_KEYS = ("extends", "version", "experiment", "description", "metrics", "base", "profiles", "rows", "sweep",
            "claims")
ROW_KEYS = ("id", "name", "overrides", "paper", "note")
SWEEP_KEYS = ("key", "values")
CLAIM_KEYS = ("id", "claim", "checks")
CHECK_KEYS = ("metric", "row", "vs", "expect", "tolerance")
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
    """ratio = metric(row) / metric(vs), expected to `expect` by more than `tolerance`."""

    metric: str
    row: str  # "row_id" or "row_id@sweep_value"
    vs: str
    expect: str
    tolerance: float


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

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.rows)

    def row(self, row_id: str) -> RowSpec:
        for r in self.rows:
            if r.id == row_id:
                return r
        raise SpecError(f"{self.path}: no row {row_id!r}; {_closest(row_id, self.ids)}")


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

    @property
    def config_hash(self) -> str:
        return config_hash(self.config)


# --------------------------------------------------------------------------- loading


def _fail(where: str, msg: str) -> typing.NoReturn:
    raise SpecError(f"{where}: {msg}")


def _check_keys(data: Any, valid: tuple[str, ...], where: str, required: tuple[str, ...] = ()) -> dict:
    if not isinstance(data, dict):
        _fail(where, f"expected a mapping with keys {', '.join(valid)}, got {data!r}")
    for key in data:
        if key not in valid:
            _fail(where, f"unknown key {key!r}; {_closest(str(key), valid)}")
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
    return Check(metric=data["metric"], row=str(data["row"]), vs=str(data["vs"]), expect=data["expect"],
                 tolerance=float(tol))


def split_ref(ref: str) -> tuple[str, str | None]:
    """"row@4" → ("row", "4"); "row" → ("row", None)."""
    row, _, at = ref.partition("@")
    return row, (at or None)


def _read_spec(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """A spec file's data with `extends: <file>` (relative to it) resolved: the parent's keys, then
    this file's — each top-level key replaced whole, except `profiles`, merged per profile and key."""
    if not path.is_file():
        raise SpecError(f"spec file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise SpecError(f"spec file {str(path)!r} is not valid YAML: {e}") from None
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
            _fail(f"{where}: profiles", f"unknown profile {name!r}; {_closest(str(name), PROFILES)}")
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
                    _fail(cwhere, f"unknown row {rid!r}; {_closest(rid, seen)}")
                if sweep and (at is None or at not in sweep_values):
                    _fail(cwhere, f"row reference {ref!r}: this spec sweeps {sweep.key}, so name one point "
                                  f"as row@value with value in {', '.join(map(str, sweep.values))}")
                if not sweep and at is not None:
                    _fail(cwhere, f"row reference {ref!r}: this spec has no sweep; name a plain row id")
        claims.append(Claim(id=c["id"], claim=str(c["claim"]), checks=checks))

    return Spec(path=path, version=version, experiment=experiment, description=str(data.get("description") or ""),
                metrics=metrics, base=base, profiles=profiles, rows=tuple(rows), sweep=sweep, claims=tuple(claims))


# --------------------------------------------------------------------------- resolution


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Dataclass tree → {dotted leaf key: value}."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = value
    return out


def config_diff(parent: Any, child: Any) -> dict[str, tuple]:
    a, b = flatten(parent), flatten(child)
    return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def _evaluate(key: str, op: Op, parent: dict, profile: dict, where: str) -> Any:
    value = profile[key] if op.source == "profile" else parent[op.source or key]
    scale = op.times if op.times is not None else op.div
    if scale is None:
        return value
    if not _number(value):
        _fail(where, f"{key}: {op.describe()} needs a number, the source is {value!r}")
    if op.times is not None:
        return value * op.times
    if isinstance(value, int) and isinstance(op.div, int):
        if value % op.div:
            _fail(where, f"{key}: {op.describe()} of {value} is not an integer ({value} / {op.div})")
        return value // op.div
    return value / op.div


def apply_overrides(parent: Config, profile_cfg: Config, overrides: dict, where: str) -> Config:
    """`overrides` (dotted key → literal | Op) on top of `parent`; operators read `parent`."""
    if not overrides:
        return parent
    flat_parent, flat_profile = flatten(parent), flatten(profile_cfg)
    values = {key: _evaluate(key, v, flat_parent, flat_profile, where) if isinstance(v, Op) else v
              for key, v in overrides.items()}
    try:
        return merge(parent, _nest(values))
    except ConfigError as e:
        _fail(where, str(e))


def check_config(cfg: Config) -> dict:
    """Everything a row's config must satisfy to be trained and sampled (raises ConfigError /
    ValueError): cross-field checks, K | K_max, batch lengths vs context, and the dynamics model
    itself, built on the meta device (no memory, ~10 ms even for the paper's 1.6B). Returns the
    model's shape: spatial tokens, channels per token, tokens per frame, parameters."""
    import torch

    from dreamer4.dynamics import DynamicsModel
    from dreamer4.objectives import check_steps
    from dreamer4.train.dynamics import check_lengths

    validate(cfg)
    check_steps(cfg.sampling.steps, cfg.objective.k_max)
    check_lengths(cfg)
    with torch.device("meta"):
        model = DynamicsModel.from_config(cfg)
    return {"spatial_tokens": model.spatial_tokens, "channels": model.channels,
            "tokens_per_frame": model.tokens_per_frame, "params": model.num_params()}


def _checked(cfg: Config, where: str, check: bool) -> dict:
    try:
        validate(cfg)
        return check_config(cfg) if check else {}
    except (ConfigError, ValueError) as e:
        _fail(where, str(e))


def resolve(spec: Spec, profile: str, overrides: typing.Iterable[str] = (), check: bool = True) -> list[ResolvedRow]:
    """Every row of `spec` at `profile` (dotted CLI `overrides` apply to the profile config, before
    the spec). `check=False` skips the model build (cross-field validation still runs)."""
    profile_cfg = load_config(profile, overrides=overrides)
    where = f"{spec.path} at profile {profile!r}"
    cfg = apply_overrides(profile_cfg, profile_cfg, spec.base, f"{where}: base")
    cfg = apply_overrides(cfg, profile_cfg, spec.profiles.get(profile, {}), f"{where}: profiles.{profile}")
    parent, parent_id, out = profile_cfg, None, []
    for i, row in enumerate(spec.rows):
        rwhere = f"{where}: row {row.id!r} ({row.name})"
        cfg = apply_overrides(cfg, profile_cfg, row.overrides, rwhere)
        model = _checked(cfg, rwhere, check)
        diff = config_diff(parent, cfg)
        if i and not diff:
            _fail(rwhere, "changes nothing relative to the previous row (a silent duplicate row)")
        points = ()
        if spec.sweep:
            points = []
            for v in spec.sweep.values:
                pwhere = f"{rwhere}: sweep {spec.sweep.key}={v!r}"
                point = apply_overrides(cfg, profile_cfg, {spec.sweep.key: v}, pwhere)
                _checked(point, pwhere, check)
                points.append(SweepPoint(v, point))
        out.append(ResolvedRow(index=i, id=row.id, name=row.name, config=cfg, diff=diff, paper=dict(row.paper),
                               parent=parent_id, sweep=tuple(points), model=model))
        parent, parent_id = cfg, row.id
    return out


def select(rows: list[ResolvedRow], ids: typing.Iterable[str] | None) -> list[ResolvedRow]:
    """The rows named by `ids` (in spec order); None = all. Unknown ids are errors."""
    if ids is None:
        return list(rows)
    ids = list(ids)
    known = [r.id for r in rows]
    for rid in ids:
        if rid not in known:
            raise SpecError(f"unknown row {rid!r}; {_closest(rid, known)}")
    return [r for r in rows if r.id in ids]


# --------------------------------------------------------------------------- display


def _fmt(value: Any) -> str:
    return "null" if value is None else (str(value).lower() if isinstance(value, bool) else str(value))


def format_rows(spec: Spec, rows: list[ResolvedRow], profile: str) -> str:
    """What `dreamer4 spec show` prints: each row's changes against its parent."""
    lines = [f"{spec.path} (experiment {spec.experiment}, version {spec.version}) at profile {profile}: "
             f"{len(rows)} rows, cumulative"]
    if spec.sweep:
        lines.append(f"sweep at evaluation: {spec.sweep.key} ∈ {{{', '.join(map(str, spec.sweep.values))}}}")
    for r in rows:
        parent = r.parent or f"profile {profile}"
        lines.append(f"\n[{r.index + 1}] {r.id}: {r.name}   (config {r.config_hash}; vs {parent})")
        if r.model:
            m = r.model
            lines.append(f"    (dynamics: N_z={m['spatial_tokens']} × {m['channels']} channels, "
                         f"{m['tokens_per_frame']} tokens/frame, {m['params'] / 1e6:.2f}M parameters)")
        for key, (old, new) in r.diff.items():
            lines.append(f"    {key}: {_fmt(old)} → {_fmt(new)}")
    return "\n".join(lines) + "\n"
