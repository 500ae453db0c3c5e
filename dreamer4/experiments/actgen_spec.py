"""The action-generalization spec (`ablations/actgen.yaml`, paper §4.3, `fig:actgen`): strict
loading, resolution at a profile, and when a stored result is current. Shared by the runner
(`dreamer4.experiments.actgen`) and the table (`dreamer4.experiments.actgen_report`), which reads
result files only; docs/actgen.md.

Format: the generic spec shape (`version`, `base`, `profiles`, cumulative `rows`, resolved by
`dreamer4.experiments.resolve.resolve`) plus four keys of its own: `tokenizer` (the shared tokenizer's
`train.*` budget), `protocol` (evaluation), `panels` (the figure's two halves: rows, evaluation
domains, the zero and full reference rows) and `claims` (the rules a verdict is read by, fixed
before the run: `ActgenClaim`, evaluated by `dreamer4.experiments.actgen_report`). Rows may change
only the action labels (`loader.action_label_frac`, `loader.action_label_domains`); anything else is
an error, so two rows differ in their labels alone. Claims name a known panel, a row of that panel,
a metric, an expectation (`EXPECTS`) and a finite threshold (a fraction in [0, 1] for `rel_above`).

`golden` (optional): `recipe` (a golden-model recipe, `dreamer4.experiments.golden`) and `bundle` (a
world-model bundle folder). At the recipe's profile every row trains the recipe's dynamics stages —
`pretrain`, then `finetune` from its weights — on the bundle's tokenizer, which all rows share and
none trains (the world-model issue: action generalization "may reuse only the golden *tokenizer*").
A row's config is then profile → recipe `base` → recipe stage → spec `base` → `profiles.<profile>` →
rows, per stage: the final (`finetune`) stage is `ResolvedRow.config`, the pretraining its
`stages`. The recipe's `data_dir` / `runs_dir` are left out (where, not what: the rows keep the
spec's data). At other profiles rows train one stage on a tokenizer of their own, as without `golden`.

A result is current when its config hash and the spec version match (`cascade.staleness`) and it
was measured under the same protocol (`MEASURE_KEYS`, the context resolved to frames; at a recipe's
profile also the earlier stages' config hashes and the shared tokenizer's sha256).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from dreamer4.config import REPO_ROOT, Config
from dreamer4.config_load import closest_keys
from dreamer4.errors import ConfigError
from dreamer4.data.episodes import DOMAINS
from dreamer4.experiments.results import staleness
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import (
    _ID,
    ResolvedRow,
    RowSpec,
    Spec,
    SpecError,
    _check_keys,
    _fail,
    _parse_overrides,
    read_spec_file,
)

SPEC_PATH = REPO_ROOT / "ablations" / "actgen.yaml"
TOTAL_HOURS = 2541  # the VPT dataset of the paper's §4.3
METRICS = ("psnr", "ssim")
LABEL_KEYS = ("loader.action_label_frac", "loader.action_label_domains")  # all a row may change

TOP_KEYS = ("version", "experiment", "description", "metrics", "base", "profiles", "rows",
            "tokenizer", "protocol", "panels", "claims", "golden")
GOLDEN_KEYS = ("recipe", "bundle")
RECIPE_STAGES = ("pretrain", "finetune")  # trained in this order; the last is the evaluated model
WHERE_KEYS = ("data_dir", "runs_dir")  # recipe overrides the rows do not take (where, not what)
ROW_KEYS = ("id", "name", "overrides", "paper", "note")
PAPER_KEYS = ("hours", "psnr_rel", "ssim_rel")
PANEL_KEYS = ("id", "name", "figure", "eval_domains", "zero", "full", "rows")
CLAIM_KEYS = ("id", "name", "panel", "row", "metric", "expect", "threshold")
# gain_above: m(row) − m(zero) > threshold, in the metric's units (the gap claim: row = the panel's full
# row, threshold 0); rel_above: rel(row) > threshold, a fraction of the all-action gain.
EXPECTS = ("gain_above", "rel_above")
# Protocol: keys that define the measurement (a change re-measures) and table-time keys.
MEASURE_KEYS = ("horizon", "context", "windows", "seed")
PROTOCOL_KEYS = MEASURE_KEYS + ("batch", "bootstrap", "level")


# --------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class Panel:
    id: str
    name: str
    figure: str
    eval_domains: tuple[str, ...]
    zero: str
    full: str
    rows: tuple[str, ...]


@dataclass(frozen=True)
class ActgenClaim:
    """One claim of §4.3 on one panel, row and metric, decided by the `protocol.level` paired-bootstrap
    interval over windows (`actgen_report.evaluate_claims`): reproduced when the interval lies wholly
    above `threshold`, contradicted when wholly below, inconclusive otherwise."""

    id: str
    name: str
    panel: str
    row: str
    metric: str
    expect: str  # one of EXPECTS
    threshold: float


@dataclass(frozen=True)
class GoldenSource:
    """Rows at `profile` train the recipe's dynamics stages on `bundle`'s tokenizer (module docstring)."""

    recipe: Path
    bundle: Path
    profile: str
    overrides: dict  # stage → the recipe's dotted overrides (base + stage, without WHERE_KEYS)

    def tokenizer_card(self) -> dict:
        from dreamer4.world_model import read_card

        return read_card(self.bundle, "tokenizer")


@dataclass(frozen=True)
class ActgenSpec:
    spec: Spec  # the generic part (rows, base, profiles), for `resolve` and the result records
    tokenizer: dict  # profile → `train.*` overrides of the shared tokenizer's training
    protocol: dict  # the base protocol
    protocol_profiles: dict  # profile → protocol overrides
    panels: tuple[Panel, ...]
    claims: tuple[ActgenClaim, ...] = ()
    golden: GoldenSource | None = None

    def protocol_at(self, profile: str) -> dict:
        return {**self.protocol, **self.protocol_profiles.get(profile, {})}

    def golden_at(self, profile: str) -> GoldenSource | None:
        """The golden source where rows train its recipe (its profile), else None."""
        return self.golden if self.golden is not None and self.golden.profile == profile else None

    def claim_rows(self, claim: ActgenClaim) -> tuple[str, ...]:
        """The rows a claim stands on: its panel's zero and full references, and its own row."""
        panel = next(p for p in self.panels if p.id == claim.panel)
        return tuple(dict.fromkeys((panel.zero, panel.full, claim.row)))


def _check_protocol(data: Any, where: str, required: bool) -> dict:
    _check_keys(data, PROTOCOL_KEYS, where, required=PROTOCOL_KEYS if required else ())
    out = dict(data)
    for key, value in out.items():
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if key == "context" and value is None:
            continue
        if key in ("horizon", "windows", "batch", "bootstrap") and not (ok and isinstance(value, int) and value >= 1):
            _fail(where, f"{key} must be an integer ≥ 1, got {value!r}")
        if key == "context" and not (ok and isinstance(value, int) and value >= 0):
            _fail(where, f"context must be an integer ≥ 0 or null (= dynamics context − 1), got {value!r}")
        if key == "seed" and not (ok and isinstance(value, int)):
            _fail(where, f"seed must be an integer, got {value!r}")
        if key == "level" and not (ok and 0 < value < 1):
            _fail(where, f"level must be a number in (0, 1) (the intervals' coverage, e.g. 0.95), got {value!r}")
    return out


def _check_claim(c: Any, where: str, panels: dict[str, Panel], claim_ids: set) -> ActgenClaim:
    _check_keys(c, CLAIM_KEYS, where, required=CLAIM_KEYS)
    if not isinstance(c["id"], str) or not _ID.match(c["id"]) or c["id"] in claim_ids:
        _fail(where, f"id must be a unique lower-case identifier, got {c['id']!r}")
    if not isinstance(c["name"], str) or not c["name"].strip():
        _fail(where, f"name must be a non-empty string, got {c['name']!r}")
    panel = panels.get(c["panel"])
    if panel is None:
        _fail(where, f"panel: unknown panel {c['panel']!r}; {closest_keys(str(c['panel']), panels)}")
    if c["row"] not in panel.rows:
        _fail(where, f"row: {c['row']!r} is not a row of panel {panel.id!r}; {closest_keys(str(c['row']), panel.rows)}")
    if c["metric"] not in METRICS:
        _fail(where, f"metric: unknown metric {c['metric']!r}; {closest_keys(str(c['metric']), METRICS)}")
    if c["expect"] not in EXPECTS:
        _fail(where, f"expect: unknown expectation {c['expect']!r}; {closest_keys(str(c['expect']), EXPECTS)}")
    t = c["threshold"]
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        _fail(where, f"threshold must be a finite number, got {t!r}")
    if c["expect"] == "rel_above":
        if not 0 <= t <= 1:
            _fail(where, f"threshold of rel_above is a fraction of the all-action gain in [0, 1], got {t!r}")
        if c["row"] in (panel.zero, panel.full):
            _fail(where, f"row: {c['row']!r} is a reference of panel {panel.id!r} (rel = 0 / 1 by definition); "
                         f"rel_above needs another row")
    if c["expect"] == "gain_above" and c["row"] == panel.zero:
        _fail(where, f"row: {c['row']!r} is the zero reference of panel {panel.id!r} (its gain is 0 by definition)")
    return ActgenClaim(id=c["id"], name=c["name"], panel=panel.id, row=c["row"], metric=c["metric"],
                       expect=c["expect"], threshold=float(t))


def load_actgen_spec(path: str | Path = SPEC_PATH) -> ActgenSpec:
    """Read and strictly validate an action-generalization spec (see the module docstring)."""
    from dreamer4.config import PROFILES

    path = Path(path)
    data = read_spec_file(path)
    where = str(path)
    _check_keys(data, TOP_KEYS, where, required=("version", "experiment", "metrics", "rows", "protocol", "panels"))
    version = data["version"]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        _fail(where, f"version must be an integer ≥ 1, got {version!r}")
    if not isinstance(data["experiment"], str) or not _ID.match(data["experiment"]):
        _fail(where, f"experiment must be a lower-case identifier, got {data['experiment']!r}")
    if list(data["metrics"]) != list(METRICS):
        _fail(where, f"metrics must be {list(METRICS)} (what this runner measures), got {data['metrics']!r}")

    def per_profile(block: Any, bwhere: str) -> dict:
        block = block or {}
        if not isinstance(block, dict):
            _fail(bwhere, f"expected a mapping of profile names, got {block!r}")
        for name in block:
            if name not in PROFILES:
                _fail(bwhere, f"unknown profile {name!r}; {closest_keys(str(name), PROFILES)}")
        return block

    base = _parse_overrides(data.get("base"), f"{where}: base")
    profiles = {p: _parse_overrides(o, f"{where}: profiles.{p}")
                for p, o in per_profile(data.get("profiles"), f"{where}: profiles").items()}
    tok = _check_keys(data.get("tokenizer") or {}, ("profiles",), f"{where}: tokenizer")
    tokenizer = {}
    for p, o in per_profile(tok.get("profiles"), f"{where}: tokenizer.profiles").items():
        tokenizer[p] = _parse_overrides(o, f"{where}: tokenizer.profiles.{p}")
        for key in tokenizer[p]:
            if not key.startswith("train."):
                _fail(f"{where}: tokenizer.profiles.{p}", f"{key!r}: only train.* keys may be set for the shared "
                                                          f"tokenizer (its architecture is the rows' tokenizer.*)")
    proto = dict(data["protocol"] or {})
    proto_profiles = per_profile(proto.pop("profiles", None), f"{where}: protocol.profiles")
    protocol = _check_protocol(proto, f"{where}: protocol", required=True)
    protocol_profiles = {p: _check_protocol(o, f"{where}: protocol.profiles.{p}", required=False)
                         for p, o in proto_profiles.items()}

    rows_data = data["rows"]
    if not isinstance(rows_data, list) or not rows_data:
        _fail(where, "rows must be a non-empty list")
    rows, seen = [], set()
    for i, r in enumerate(rows_data):
        rwhere = f"{where}: rows[{i}]"
        _check_keys(r, ROW_KEYS, rwhere, required=("id", "name", "paper"))
        if not isinstance(r["id"], str) or not _ID.match(r["id"]) or r["id"] in seen:
            _fail(rwhere, f"id must be a unique lower-case identifier, got {r['id']!r}")
        seen.add(r["id"])
        paper = _check_keys(r["paper"], PAPER_KEYS, f"{rwhere}: paper", required=PAPER_KEYS)
        for key, value in paper.items():
            if value is not None and (not isinstance(value, (int, float)) or isinstance(value, bool)):
                _fail(f"{rwhere}: paper", f"{key} must be a number or null, got {value!r}")
        overrides = _parse_overrides(r.get("overrides"), rwhere)
        for key in overrides:
            if key not in LABEL_KEYS:
                _fail(rwhere, f"override {key!r}: a row may only change the action labels ({', '.join(LABEL_KEYS)}); "
                              f"put everything else in base/profiles so all models differ in labels alone")
        rows.append(RowSpec(id=r["id"], name=str(r["name"]), overrides=overrides, paper=dict(paper),
                            note=str(r.get("note") or "")))

    panels, panel_ids = [], set()
    for i, p in enumerate(data["panels"] or []):
        pwhere = f"{where}: panels[{i}]"
        _check_keys(p, PANEL_KEYS, pwhere, required=PANEL_KEYS)
        if not isinstance(p["id"], str) or not _ID.match(p["id"]) or p["id"] in panel_ids:
            _fail(pwhere, f"id must be a unique lower-case identifier, got {p['id']!r}")
        panel_ids.add(p["id"])
        doms = p["eval_domains"]
        if not isinstance(doms, list) or not doms or any(d not in DOMAINS for d in doms) or len(set(doms)) != len(doms):
            _fail(pwhere, f"eval_domains must be a non-empty list of distinct domains from {DOMAINS}, got {doms!r}")
        for key in ("zero", "full"):
            if p[key] not in seen:
                _fail(pwhere, f"{key}: unknown row {p[key]!r}; {closest_keys(str(p[key]), seen)}")
        if not isinstance(p["rows"], list) or not p["rows"]:
            _fail(pwhere, "rows must be a non-empty list of row ids")
        for rid in p["rows"]:
            if rid not in seen:
                _fail(pwhere, f"unknown row {rid!r}; {closest_keys(str(rid), seen)}")
        panels.append(Panel(id=p["id"], name=str(p["name"]), figure=str(p["figure"]), eval_domains=tuple(doms),
                            zero=p["zero"], full=p["full"], rows=tuple(p["rows"])))
    if not panels:
        _fail(where, "panels must be a non-empty list")

    claims_data = data.get("claims") or []
    if not isinstance(claims_data, list):
        _fail(where, f"claims must be a list, got {claims_data!r}")
    claims, claim_ids = [], set()
    for i, c in enumerate(claims_data):
        claims.append(_check_claim(c, f"{where}: claims[{i}]", {p.id: p for p in panels}, claim_ids))
        claim_ids.add(claims[-1].id)

    golden = _check_golden(data.get("golden"), f"{where}: golden", profiles, tokenizer)

    spec = Spec(path=path, version=version, experiment=data["experiment"],
                description=str(data.get("description") or ""), metrics=METRICS, base=base, profiles=profiles,
                rows=tuple(rows), sweep=None, claims=())
    return ActgenSpec(spec=spec, tokenizer=tokenizer, protocol=protocol, protocol_profiles=protocol_profiles,
                      panels=tuple(panels), claims=tuple(claims), golden=golden)


def _check_golden(data: Any, where: str, profiles: dict, tokenizer: dict) -> GoldenSource | None:
    if data is None:
        return None
    from dreamer4.experiments.golden import load_recipe

    _check_keys(data, GOLDEN_KEYS, where, required=GOLDEN_KEYS)
    paths = {}
    for key in GOLDEN_KEYS:
        if not isinstance(data[key], str) or not data[key]:
            _fail(where, f"{key} must be a path (relative to the repository), got {data[key]!r}")
        paths[key] = Path(data[key]) if Path(data[key]).is_absolute() else REPO_ROOT / data[key]
    try:
        recipe = load_recipe(paths["recipe"])
    except ConfigError as e:
        _fail(where, str(e))
    profile = recipe.raw["profile"]
    if profile in tokenizer:
        _fail(f"{where.rsplit(':', 1)[0]}: tokenizer.profiles.{profile}", "the recipe's profile uses the bundle's "
              f"tokenizer {str(paths['bundle'])!r}, never trained here; drop this entry")
    if "train.steps" in profiles.get(profile, {}):
        _fail(f"{where.rsplit(':', 1)[0]}: profiles.{profile}", "train.steps would override both recipe stages' "
              f"budgets at the recipe's profile; the recipe {str(paths['recipe'])!r} sets them")
    overrides = {stage: [o for o in [*(recipe.raw.get("base") or []), *recipe.raw[stage]]
                         if o.split("=", 1)[0].strip() not in WHERE_KEYS] for stage in RECIPE_STAGES}
    return GoldenSource(recipe=paths["recipe"], bundle=paths["bundle"], profile=profile, overrides=overrides)


def resolve_actgen(spec: ActgenSpec, profile: str, overrides: Iterable[str] = (), check: bool = True) -> list[ResolvedRow]:
    """Every row at `profile` (generic resolution), plus this experiment's checks: rows differ from
    the first row in action labels only, and every panel's zero / full rows are 0% / 100% labelled."""
    import dataclasses

    from dreamer4.experiments.resolve import config_diff

    golden = spec.golden_at(profile)
    if golden is None:
        rows = resolve(spec.spec, profile, overrides, check=check)
        stages = [rows]
    else:  # one resolution per recipe stage; the last is the rows' config, the others their `stages`
        stages = [resolve(spec.spec, profile, [*golden.overrides[s], *overrides], check=check) for s in RECIPE_STAGES]
        rows = [dataclasses.replace(final, stages=tuple((name, st[i].config) for name, st in
                                                        zip(RECIPE_STAGES[:-1], stages[:-1])))
                for i, final in enumerate(stages[-1])]
    where = f"{spec.spec.path} at profile {profile!r}"
    for stage in stages:
        for row in stage[1:]:
            extra = [k for k in config_diff(stage[0].config, row.config) if k not in LABEL_KEYS]
            if extra:  # unreachable through load_actgen_spec; guards hand-built specs
                _fail(f"{where}: row {row.id!r}", f"differs from {stage[0].id!r} in {extra}, not only in action labels")
    by_id = {r.id: r for r in rows}
    for panel in spec.panels:
        zero, full = by_id[panel.zero].config.loader, by_id[panel.full].config.loader
        if zero.action_label_frac != 0.0:
            _fail(f"{where}: panel {panel.id!r}", f"zero row {panel.zero!r} must have no labels "
                                                  f"(loader.action_label_frac = 0), has {zero.action_label_frac}")
        if full.action_label_frac != 1.0 or full.action_label_domains is not None:
            _fail(f"{where}: panel {panel.id!r}", f"full row {panel.full!r} must label every episode of every domain "
                                                  f"(action_label_frac = 1, action_label_domains = null)")
    return rows


def tokenizer_config(spec: ActgenSpec, rows: list[ResolvedRow], profile: str) -> Config:
    """The shared tokenizer's training config: the spec's first row (every row agrees on the data
    and the tokenizer) with `tokenizer.profiles.<profile>` on top."""
    from dreamer4.experiments.resolve import apply_overrides

    first = rows[0].config
    return apply_overrides(first, first, spec.tokenizer.get(profile, {}), f"{spec.spec.path}: tokenizer")


# --------------------------------------------------------------------------- current results


def context_frames(protocol: dict, cfg: Config) -> int:
    """The protocol's context in frames (null = the dynamics context − 1)."""
    return cfg.dynamics.transformer.context - 1 if protocol["context"] is None else protocol["context"]


def measured_protocol(protocol: dict, row: ResolvedRow, spec: ActgenSpec) -> dict:
    """The protocol values that define a measurement, with the context resolved to frames; at a
    recipe's profile also what the row's model stands on: its earlier stages' config hashes and the
    shared tokenizer's sha256 (the bundle's card)."""
    out = {k: protocol[k] for k in MEASURE_KEYS}
    out["context"] = context_frames(protocol, row.config)
    if row.stages:
        from dreamer4.records import config_hash

        out["stages"] = {name: config_hash(cfg) for name, cfg in row.stages}
    golden = spec.golden_at(row.config.profile)
    if golden is not None:
        out["tokenizer_sha256"] = golden.tokenizer_card().get("sha256")
    return out


def current(record: dict | None, row: ResolvedRow, spec: ActgenSpec, protocol: dict) -> str | None:
    """None if `record` is a current result of `row` under `protocol`; else why not."""
    why = staleness(record, row, spec.spec)
    if why is None:
        measured = measured_protocol(protocol, row, spec)
        stored = record.get("protocol") or {}
        changed = sorted(k for k in {*stored, *measured} if stored.get(k) != measured.get(k))
        if changed:  # only the keys that differ: a whole protocol (stage hashes, sha256s) hides them
            why = "protocol changed: " + "; ".join(
                f"{k} {_brief(stored.get(k))} → {_brief(measured.get(k))}" for k in changed)
    return why


def _brief(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "…"

