"""Claim verdicts: a spec's `claims` (declarative rules, `dreamer4.experiments.spec.Claim`)
evaluated on measured numbers → `claims.md`.

A check compares one metric of two rows as a ratio r = metric(row) / metric(vs) and an expected
direction. Its band of "no effect" is margin = max(tolerance, noise), where noise is the relative
spread of r from the measured spreads (`<metric>_spread` in the results, absolute):
noise = sqrt((s_row / row)² + (s_vs / vs)²), 0 when none was measured (the paper's numbers).

    expect       reproduced        not reproduced    inconclusive
    increase     r > 1 + margin    r < 1 − margin    otherwise (within noise)
    decrease     r < 1 − margin    r > 1 + margin    otherwise
    no_increase  r ≤ 1 + tol       r > 1 + margin    otherwise (only when noise > tol)
    no_decrease  r ≥ 1 − tol       r < 1 − margin    otherwise

A claim is reproduced if all its checks are, not reproduced if any is not, "not evaluated" if a
row it needs has no result (never a guessed number), otherwise inconclusive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dreamer4.experiments.spec import Check, Claim, Spec

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE, NOT_EVALUATED = (
    "reproduced", "not reproduced", "inconclusive", "not evaluated")
_SYMBOL = {"increase": ">", "decrease": "<", "no_increase": "≤", "no_decrease": "≥"}


@dataclass(frozen=True)
class CheckResult:
    check: Check
    verdict: str
    ratio: float | None = None
    noise: float = 0.0
    reason: str = ""  # for "not evaluated" / a zero reference

    @property
    def margin(self) -> float:
        return max(self.check.tolerance, self.noise)

    def expected(self) -> str:
        """E.g. "> ×1.10"."""
        e, tol = self.check.expect, self.check.tolerance
        bound = 1 + tol if e in ("increase", "no_increase") else 1 - tol
        return f"{_SYMBOL[e]} ×{bound:.2f}"


@dataclass(frozen=True)
class ClaimResult:
    claim: Claim
    checks: tuple[CheckResult, ...]

    @property
    def verdict(self) -> str:
        verdicts = [c.verdict for c in self.checks]
        if NOT_EVALUATED in verdicts:
            return NOT_EVALUATED
        if NOT_REPRODUCED in verdicts:
            return NOT_REPRODUCED
        if all(v == REPRODUCED for v in verdicts):
            return REPRODUCED
        return INCONCLUSIVE

    @property
    def noise(self) -> float:
        """The largest band among the inconclusive checks (what "within noise" refers to)."""
        return max((c.margin for c in self.checks if c.verdict == INCONCLUSIVE), default=0.0)


def decide(expect: str, ratio: float, tolerance: float, noise: float = 0.0) -> str:
    """The table of the module docstring."""
    margin = max(tolerance, noise)
    if expect == "increase":
        return REPRODUCED if ratio > 1 + margin else NOT_REPRODUCED if ratio < 1 - margin else INCONCLUSIVE
    if expect == "decrease":
        return REPRODUCED if ratio < 1 - margin else NOT_REPRODUCED if ratio > 1 + margin else INCONCLUSIVE
    if expect == "no_increase":
        return REPRODUCED if ratio <= 1 + tolerance else NOT_REPRODUCED if ratio > 1 + margin else INCONCLUSIVE
    if expect == "no_decrease":
        return REPRODUCED if ratio >= 1 - tolerance else NOT_REPRODUCED if ratio < 1 - margin else INCONCLUSIVE
    raise ValueError(f"unknown expectation {expect!r}")


def _value(values: dict, ref: str, metric: str) -> tuple[float | None, float]:
    m = values.get(ref)
    if not isinstance(m, dict) or m.get(metric) is None:
        return None, 0.0
    return float(m[metric]), float(m.get(f"{metric}_spread") or 0.0)


def evaluate_check(check: Check, values: dict) -> CheckResult:
    """`values`: {row ref ("row" or "row@value"): {metric: number, "<metric>_spread": number}}."""
    a, sa = _value(values, check.row, check.metric)
    b, sb = _value(values, check.vs, check.metric)
    absent = [ref for ref, v in ((check.row, a), (check.vs, b)) if v is None]
    if absent:
        return CheckResult(check, NOT_EVALUATED, reason=", ".join(absent))
    if b <= 0 or a < 0:
        return CheckResult(check, INCONCLUSIVE, reason=f"ratio undefined ({check.metric} {a:g} / {b:g})")
    ratio = a / b
    noise = math.hypot(sa / a if a else 0.0, sb / b)
    return CheckResult(check, decide(check.expect, ratio, check.tolerance, noise), ratio=ratio, noise=noise)


def evaluate_claims(spec: Spec, values: dict) -> list[ClaimResult]:
    return [ClaimResult(c, tuple(evaluate_check(k, values) for k in c.checks)) for c in spec.claims]


def values_from_records(spec: Spec, records: dict[str, dict]) -> dict[str, dict]:
    """Result records {row id: record} → {row ref: metrics} (sweep points as "row@value")."""
    out = {}
    for row_id, record in records.items():
        metrics = record["metrics"]
        if spec.sweep:
            for point in metrics["sweep"]:
                out[f"{row_id}@{point['value']}"] = point
        else:
            out[row_id] = metrics
    return out


def values_from_paper(spec: Spec) -> dict[str, dict]:
    """The paper's numbers as carried by the spec's rows (no spreads: noise 0)."""
    return {r.id: {m: v for m, v in r.paper.items() if v is not None} for r in spec.rows if r.paper}


# --------------------------------------------------------------------------- rendering


def _describe(c: CheckResult) -> str:
    k = c.check
    if c.ratio is None:
        return f"{k.metric} {k.row}/{k.vs} = — ({'missing ' if c.verdict == NOT_EVALUATED else ''}{c.reason})"
    return f"{k.metric} {k.row}/{k.vs} = ×{c.ratio:.2f} (expect {c.expected()})"


def verdict_text(result: ClaimResult) -> str:
    v = result.verdict
    if v == INCONCLUSIVE:
        return f"inconclusive (within noise: spread ±{100 * result.noise:.0f}%)"
    if v == NOT_EVALUATED:
        refs = [ref for c in result.checks if c.verdict == NOT_EVALUATED for ref in c.reason.split(", ")]
        return f"not evaluated (no result: {', '.join(dict.fromkeys(refs))})"
    return v


def render_claims(spec: Spec, profile: str, ours: list[ClaimResult], paper: list[ClaimResult] | None) -> str:
    """claims.md: one line per claim — verdict on our numbers, measured ratios, the paper's ratios."""
    lines = [f"# Claims of {spec.experiment} ({spec.path.name} v{spec.version}), profile {profile}", "",
             "Generated by `dreamer4 cascade table` from result files only; rules in the spec's `claims` "
             "(docs/cascade.md). Ratios are row / reference of the same metric.", ""]
    paper_by_id = {r.claim.id: r for r in (paper or [])}
    for res in ours:
        line = f"- **{verdict_text(res)}** — {res.claim.claim}: " + "; ".join(_describe(c) for c in res.checks)
        p = paper_by_id.get(res.claim.id)
        if p is not None and all(c.ratio is not None for c in p.checks):
            line += " · paper: " + ", ".join(f"×{c.ratio:.2f}" for c in p.checks) + f" ({p.verdict})"
        lines.append(line)
    counts = {v: sum(r.verdict == v for r in ours) for v in (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE, NOT_EVALUATED)}
    lines += ["", "Summary: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + f" (of {len(ours)})."]
    return "\n".join(lines) + "\n"
