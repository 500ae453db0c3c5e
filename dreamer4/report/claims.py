"""Claim verdicts from intervals over seeds: a spec's `claims` (rules fixed in the spec before the run,
`dreamer4.experiments.spec.Claim`) evaluated on per-seed result values → `claims.md`.

A check compares one metric of two rows as a ratio r = metric(row) / metric(vs). Our numbers come
from S seeds per row, and rows at one seed share their random draws, so the interval of r is built
on the log scale over the seeds both rows have:

- paired: d_s = ln a_s − ln b_s, t-interval of mean(d) with S − 1 degrees of freedom — used when
  S ≥ 3 and the rows' log values correlate positively over seeds (then pairing removes variance;
  the correlation is reported);
- otherwise unpaired: Welch's t-interval of mean(ln a) − mean(ln b) (Welch–Satterthwaite dof).

Both are valid at small S (a bootstrap over 2-3 seeds would understate the spread); S = 1 gives no
interval (inconclusive). The interval is exp(·) of the log interval at the check's `level` (0.95).
The paper's numbers are single exact values: their interval is the point.

Verdicts, with tolerance t and the ratio's interval [lo, hi] — decided wholly by the interval:

    expect       reproduced               contradicted                  inconclusive
    increase     lo > 1 + t               hi < 1 + t                    otherwise
    decrease     hi < 1 − t               lo > 1 − t                    otherwise
    no_increase  hi ≤ 1 + t               lo > 1 + t                    otherwise
    no_decrease  lo ≥ 1 − t               hi < 1 − t                    otherwise
    no_change    1 − t ≤ lo, hi ≤ 1 + t   lo > 1 + t or hi < 1 − t      otherwise (two one-sided tests)

A claim is reproduced if all its checks are, contradicted if any is, "not evaluated" if a row it
needs has no result (never a guessed number), otherwise inconclusive.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

from dreamer4.experiments.spec import Check, Claim, Spec

REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED = "reproduced", "contradicted", "inconclusive", "not evaluated"
VERDICTS = (REPRODUCED, CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED)
_SYMBOL = {"increase": ">", "decrease": "<", "no_increase": "≤", "no_decrease": "≥", "no_change": "within"}


def t_quantile(p: float, dof: float) -> float:
    """The p-quantile of Student's t with `dof` degrees of freedom (scipy)."""
    from scipy import stats

    return float(stats.t.ppf(p, dof))


@dataclass(frozen=True)
class Interval:
    """A ratio estimate with its interval over seeds."""

    ratio: float
    lo: float
    hi: float
    seeds: int  # S, the seeds both rows have
    method: str  # "paired t", "Welch t", "exact" (paper numbers), "one seed", "no seed spread"
    correlation: float | None = None  # of the rows' log values over seeds (S ≥ 3)


def ratio_interval(a: list[float], b: list[float], level: float = 0.95, exact: bool = False) -> Interval:
    """Interval of mean-ratio a / b over paired seeds (lists aligned by seed; module docstring)."""
    assert len(a) == len(b) and a, f"need aligned, non-empty per-seed values, got {len(a)} and {len(b)}"
    la, lb = [math.log(x) for x in a], [math.log(x) for x in b]
    S = len(la)
    mean_d = statistics.fmean(la) - statistics.fmean(lb)
    point = math.exp(mean_d)
    if exact:
        return Interval(point, point, point, S, "exact")
    if S == 1:
        return Interval(point, 0.0, math.inf, 1, "one seed")
    q = (1 + level) / 2
    corr = None
    if S >= 3 and statistics.pstdev(la) > 0 and statistics.pstdev(lb) > 0:
        corr = statistics.correlation(la, lb)
    if corr is not None and corr > 0:
        d = [x - y for x, y in zip(la, lb)]
        half = t_quantile(q, S - 1) * statistics.stdev(d) / math.sqrt(S)
        method = "paired t"
    else:
        va, vb = statistics.variance(la) / S, statistics.variance(lb) / S
        if va + vb == 0:  # every seed of both rows gave the same value (e.g. equal event counts): the seed
            # spread is unestimated, not zero, so there is no interval (a zero-width one would decide)
            return Interval(point, 0.0, math.inf, S, "no seed spread")
        dof = (va + vb) ** 2 / (va ** 2 / (S - 1) + vb ** 2 / (S - 1))
        half = t_quantile(q, dof) * math.sqrt(va + vb)
        method = "Welch t"
    return Interval(point, math.exp(mean_d - half), math.exp(mean_d + half), S, method, corr)


def decide(expect: str, lo: float, hi: float, tolerance: float) -> str:
    """The table of the module docstring."""
    up, down = 1 + tolerance, 1 - tolerance
    if expect == "increase":
        return REPRODUCED if lo > up else CONTRADICTED if hi < up else INCONCLUSIVE
    if expect == "decrease":
        return REPRODUCED if hi < down else CONTRADICTED if lo > down else INCONCLUSIVE
    if expect == "no_increase":
        return REPRODUCED if hi <= up else CONTRADICTED if lo > up else INCONCLUSIVE
    if expect == "no_decrease":
        return REPRODUCED if lo >= down else CONTRADICTED if hi < down else INCONCLUSIVE
    if expect == "no_change":
        if down <= lo and hi <= up:
            return REPRODUCED
        return CONTRADICTED if lo > up or hi < down else INCONCLUSIVE
    raise ValueError(f"unknown expectation {expect!r}")


@dataclass(frozen=True)
class CheckResult:
    check: Check
    verdict: str
    interval: Interval | None = None
    reason: str = ""  # for "not evaluated" / an undefined ratio

    @property
    def ratio(self) -> float | None:
        return self.interval.ratio if self.interval else None

    def expected(self) -> str:
        """E.g. "> ×1.10", "within ×0.90–×1.10"."""
        e, tol = self.check.expect, self.check.tolerance
        if e == "no_change":
            return f"within ×{1 - tol:.2f}–×{1 + tol:.2f}"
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
        if CONTRADICTED in verdicts:
            return CONTRADICTED
        if all(v == REPRODUCED for v in verdicts):
            return REPRODUCED
        return INCONCLUSIVE


def _per_seed(values: dict, ref: str, metric: str) -> dict[int, float]:
    by_seed = values.get(ref) or {}
    return {s: float(m[metric]) for s, m in by_seed.items() if isinstance(m, dict) and m.get(metric) is not None}


def evaluate_check(check: Check, values: dict, exact: bool = False) -> CheckResult:
    """`values`: {row ref ("row" or "row@value"): {seed: {metric: number}}}; `exact`: the values are
    exact numbers (the paper's), not seed draws."""
    a, b = _per_seed(values, check.row, check.metric), _per_seed(values, check.vs, check.metric)
    absent = [ref for ref, v in ((check.row, a), (check.vs, b)) if not v]
    if absent:
        return CheckResult(check, NOT_EVALUATED, reason=", ".join(absent))
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return CheckResult(check, INCONCLUSIVE, reason=f"no common seeds ({sorted(a)} vs {sorted(b)})")
    xa, xb = [a[s] for s in seeds], [b[s] for s in seeds]
    if min(xa) <= 0 or min(xb) <= 0:
        return CheckResult(check, INCONCLUSIVE, reason=f"ratio undefined ({check.metric} ≤ 0)")
    iv = ratio_interval(xa, xb, check.level, exact=exact)
    return CheckResult(check, decide(check.expect, iv.lo, iv.hi, check.tolerance), interval=iv)


def evaluate_claims(spec: Spec, values: dict, exact: bool = False) -> list[ClaimResult]:
    return [ClaimResult(c, tuple(evaluate_check(k, values, exact) for k in c.checks)) for c in spec.claims]


def values_from_records(spec: Spec, records: dict[str, dict[int, dict]]) -> dict[str, dict[int, dict]]:
    """Result records {row id: {seed: record}} → {row ref: {seed: metrics}} (sweep points "row@value")."""
    out: dict[str, dict[int, dict]] = {}
    for row_id, by_seed in records.items():
        for seed, record in by_seed.items():
            metrics = record["metrics"]
            if spec.sweep:
                for point in metrics["sweep"]:
                    out.setdefault(f"{row_id}@{point['value']}", {})[seed] = point
            else:
                out.setdefault(row_id, {})[seed] = metrics
    return out


def values_from_paper(spec: Spec) -> dict[str, dict[int, dict]]:
    """The paper's numbers as carried by the spec's rows (one exact value: evaluate with exact=True)."""
    return {r.id: {0: {m: v for m, v in r.paper.items() if v is not None}} for r in spec.rows if r.paper}


# --------------------------------------------------------------------------- rendering


def describe(c: CheckResult) -> str:
    k = c.check
    if c.interval is None:
        return f"{k.metric} {k.row}/{k.vs} = — ({'missing ' if c.verdict == NOT_EVALUATED else ''}{c.reason})"
    iv = c.interval
    if iv.method == "exact":
        return f"{k.metric} {k.row}/{k.vs} = ×{iv.ratio:.2f} (expect {c.expected()})"
    if iv.method in ("one seed", "no seed spread"):
        why = "one seed" if iv.method == "one seed" else f"S = {iv.seeds}, every seed equal"
        return f"{k.metric} {k.row}/{k.vs} = ×{iv.ratio:.2f}, {why}: no interval (expect {c.expected()})"
    corr = f", r = {iv.correlation:+.2f}" if iv.correlation is not None else ""
    return (f"{k.metric} {k.row}/{k.vs} = ×{iv.ratio:.2f} [{iv.lo:.2f}, {iv.hi:.2f}] "
            f"({100 * k.level:.0f}% {iv.method}, S = {iv.seeds}{corr}; expect {c.expected()})")


def verdict_text(result: ClaimResult) -> str:
    if result.verdict == NOT_EVALUATED:
        refs = [ref for c in result.checks if c.verdict == NOT_EVALUATED for ref in c.reason.split(", ")]
        return f"not evaluated (no result: {', '.join(dict.fromkeys(refs))})"
    return result.verdict


def summary(results: list[ClaimResult]) -> dict[str, int]:
    return {v: sum(r.verdict == v for r in results) for v in VERDICTS}


def render_claims(spec: Spec, profile: str, ours: list[ClaimResult], paper: list[ClaimResult] | None,
                  n_note: str = "") -> str:
    """claims.md: one line per claim — verdict, each check's ratio with its interval, the paper's ratios."""
    lines = [f"# Claims of {spec.experiment} ({spec.path.name} v{spec.version}), profile {profile}", "",
             "Generated by `dreamer4 cascade table` from result files only. Rules (metric, direction, "
             "tolerance, level) are the spec's `claims`, fixed before the run; a verdict is read off the "
             "ratio's interval over seeds (docs/cascade.md \"Verdicts\"). Ratios are row / reference.", ""]
    if n_note:
        lines += [n_note, ""]
    paper_by_id = {r.claim.id: r for r in (paper or [])}
    for res in ours:
        line = f"- **{verdict_text(res)}** — {res.claim.claim}: " + "; ".join(describe(c) for c in res.checks)
        p = paper_by_id.get(res.claim.id)
        if p is not None and all(c.ratio is not None for c in p.checks):
            line += " · paper: " + ", ".join(f"×{c.ratio:.2f}" for c in p.checks) + f" ({p.verdict})"
        lines.append(line)
    lines += ["", "Summary: " + ", ".join(f"{n} {v}" for v, n in summary(ours).items()) + f" (of {len(ours)})."]
    return "\n".join(lines) + "\n"
