"""Resolution of an experiment spec at a profile, and its display (`dreamer4 spec show`).

`resolve(spec, profile)` turns a loaded `Spec` (dreamer4.experiments.spec) into one validated
`Config` per row:

    profile config → `base` → `profiles.<profile>` → row 1 → row 2 → …

each step applying its overrides (literals, or operators evaluated against the parent) on top of
the previous one. With a `budget` at the profile, each row's `train.steps` is derived from the
budget ÷ its FLOPs per training step. Every row is checked as a trainable config (`check_config`)
and must change something. `format_rows` is what `dreamer4 spec show` prints.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from dreamer4.config import Config, validate
from dreamer4.config_load import closest_keys, load_config, merge
from dreamer4.errors import ConfigError
from dreamer4.experiments.spec import Op, ResolvedRow, Spec, SpecError, SweepPoint, _fail, _nest, _number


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
    flops = spec.budget.get(profile)
    for i, row in enumerate(spec.rows):
        rwhere = f"{where}: row {row.id!r} ({row.name})"
        cfg = apply_overrides(cfg, profile_cfg, row.overrides, rwhere)
        per_step = None
        if flops is not None:
            _checked(cfg, rwhere, False)  # a readable error before the FLOP count builds the model
            from dreamer4.train.budget import dynamics_step_flops, with_budget

            try:
                cfg = with_budget(cfg, flops, f"{rwhere}: budget.{profile}")
            except ConfigError as e:
                raise SpecError(str(e)) from None
            per_step = dynamics_step_flops(cfg)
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
                               parent=parent_id, sweep=tuple(points), model=model, seeds=spec.seeds_at(profile),
                               flops_per_step=per_step))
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
            raise SpecError(f"unknown row {rid!r}; {closest_keys(rid, known)}")
    return [r for r in rows if r.id in ids]


# --------------------------------------------------------------------------- display


def _fmt(value: Any) -> str:
    return "null" if value is None else (str(value).lower() if isinstance(value, bool) else str(value))


def format_rows(spec: Spec, rows: list[ResolvedRow], profile: str) -> str:
    """What `dreamer4 spec show` prints: each row's changes against its parent."""
    lines = [f"{spec.path} (experiment {spec.experiment}, version {spec.version}) at profile {profile}: "
             f"{len(rows)} rows, cumulative; seeds {', '.join(map(str, spec.seeds_at(profile)))}"]
    if profile in spec.budget:
        lines.append(f"budget: {spec.budget[profile]:.3g} training FLOPs per row (train.steps = budget / FLOPs per step)")
    if spec.sweep:
        lines.append(f"sweep at evaluation: {spec.sweep.key} ∈ {{{', '.join(map(str, spec.sweep.values))}}}")
    for r in rows:
        parent = r.parent or f"profile {profile}"
        lines.append(f"\n[{r.index + 1}] {r.id}: {r.name}   (config {r.config_hash}; vs {parent})")
        if r.model:
            m = r.model
            lines.append(f"    (dynamics: N_z={m['spatial_tokens']} × {m['channels']} channels, "
                         f"{m['tokens_per_frame']} tokens/frame, {m['params'] / 1e6:.2f}M parameters)")
        if r.flops_per_step is not None:
            lines.append(f"    ({r.flops_per_step / 1e9:.2f} GFLOP per training step → {r.config.train.steps} steps)")
        for key, (old, new) in r.diff.items():
            lines.append(f"    {key}: {_fmt(old)} → {_fmt(new)}")
    return "\n".join(lines) + "\n"
