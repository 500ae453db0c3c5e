"""Action generalization (fig:actgen): spec resolution, label counts, normalisation, the paired
bootstrap against a direct computation, the three-way gap and claim verdicts on hand-made numbers,
and the whole experiment at the smoke profile."""

import csv
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dreamer4.data.episodes import Episode, write_dataset
from dreamer4.data.loader import SequenceLoader
from dreamer4.experiments.actgen import label_stats, run_actgen
from dreamer4.experiments.actgen_spec import (
    LABEL_KEYS,
    SPEC_PATH,
    TOTAL_HOURS,
    current,
    load_actgen_spec,
    resolve_actgen,
    tokenizer_config,
)
from dreamer4.experiments.actgen_report import (
    build_table,
    claims_csv,
    decide_above,
    evaluate_claims,
    models_note,
    normalise,
    relative_scores,
    render_claims,
    write_tables,
)
from dreamer4.experiments.resolve import config_diff
from dreamer4.experiments.spec import SpecError
from dreamer4.report.claims import CONTRADICTED, INCONCLUSIVE, NOT_EVALUATED, REPRODUCED

AMOUNT = ("actions_0h", "actions_10h", "actions_100h", "actions_1000h", "actions_all")


@pytest.fixture(scope="module")
def spec():
    return load_actgen_spec(SPEC_PATH)


# --------------------------------------------------------------------------- spec


def test_spec_rows_are_the_papers_points(spec):
    rows = {r.id: r for r in resolve_actgen(spec, "smoke")}
    assert list(rows) == [*AMOUNT, "overworld_only"]
    for rid in AMOUNT:  # fractions = hours / 2541, the first episodes of every domain
        loader = rows[rid].config.loader
        hours = spec.spec.row(rid).paper["hours"]
        assert loader.action_label_frac == pytest.approx(hours / TOTAL_HOURS, rel=1e-15), rid
        assert loader.action_label_domains is None
    ow = rows["overworld_only"].config.loader
    assert (ow.action_label_frac, ow.action_label_domains) == (1.0, ["overworld"])
    # Every model trains on the same data with the same architecture: rows differ in labels alone.
    for r in rows.values():
        assert set(config_diff(rows["actions_0h"].config, r.config)) <= set(LABEL_KEYS)
    panels = {p.id: p for p in spec.panels}
    assert panels["amount"].rows == AMOUNT and panels["amount"].eval_domains == ("overworld", "nether")
    assert panels["extrapolation"].eval_domains == ("nether",)
    assert all((p.zero, p.full) == ("actions_0h", "actions_all") for p in spec.panels)


def test_spec_paper_values_are_the_texts(spec):
    """Only what §4.3 states; the 1000-hour point is in the figure alone (not in the LaTeX)."""
    paper = {r.id: r.paper for r in spec.spec.rows}
    assert paper["actions_10h"] == {"hours": 10, "psnr_rel": 53, "ssim_rel": 75}
    assert paper["actions_100h"] == {"hours": 100, "psnr_rel": 85, "ssim_rel": 100}
    assert paper["actions_1000h"] == {"hours": 1000, "psnr_rel": None, "ssim_rel": None}
    assert paper["overworld_only"] == {"hours": None, "psnr_rel": 76, "ssim_rel": 80}
    tex = Path("/work/shared/paper/dreamer4.tex")
    if tex.is_file():
        text = tex.read_text()
        assert "53\\% PSNR and 75\\% SSIM" in text and "85\\% PSNR and 100\\% SSIM" in text
        assert "76\\% of the PSNR and 80\\% of the SSIM" in text


@pytest.mark.parametrize("profile", ["smoke", "small", "gpu", "paper"])
def test_spec_resolves_at_every_profile(spec, profile):
    rows = resolve_actgen(spec, profile)  # builds every dynamics model on the meta device
    tok = tokenizer_config(spec, rows, profile)
    assert tok.tokenizer == rows[0].config.tokenizer and tok.data_dir == "data/{profile}-actgen"
    if profile == "small":  # the golden recipe's step budgets (never the clock), on the shipped tokenizer
        (name, pre), = rows[0].stages
        assert (name, pre.train.steps, rows[0].config.train.steps) == ("pretrain", 10000, 1000)
        assert not pre.objective.shortcut and rows[0].config.objective.shortcut and pre.dynamics.context_skip
        assert spec.golden_at("small").bundle.name == "small"
    else:
        assert rows[0].stages == () and spec.golden_at(profile) is None


def _write_spec(tmp_path, edit):
    data = yaml.safe_load(SPEC_PATH.read_text())
    edit(data)
    path = tmp_path / "actgen.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["rows"][1]["overrides"].update({"dynamics.registers": 2}), "may only change the action labels"),
    (lambda d: d.update(extra=1), "unknown key 'extra'"),
    (lambda d: d["rows"][0]["overrides"].update({"loader.action_label_fracc": 0.0}), "action_label_frac"),
    # (without claims, which would name the new references first)
    (lambda d: (d["panels"][0].update(zero="actions_10h"), d.pop("claims")), "must have no labels"),
    (lambda d: (d["panels"][1].update(full="overworld_only"), d.pop("claims")), "must label every episode"),
    (lambda d: d["panels"][1].update(rows=["nope"]), "unknown row 'nope'"),
    (lambda d: d["panels"][1].update(eval_domains=["end"]), "eval_domains"),
    (lambda d: d["tokenizer"].update(profiles={"smoke": {"tokenizer.patch": 4}}), "only train.* keys"),
    (lambda d: d["tokenizer"].update(profiles={"small": {"train.steps": 9}}), "tokenizer.profiles.small: the recipe"),
    (lambda d: d["protocol"].update(windows=0), "windows must be an integer"),
    (lambda d: d["protocol"]["profiles"].update(laptop={"windows": 2}), "unknown profile 'laptop'"),
    (lambda d: d["rows"][0]["paper"].pop("hours"), "missing required key 'hours'"),
    (lambda d: d["protocol"].update(level=1.5), "level must be a number in (0, 1)"),
    (lambda d: d["protocol"].update(sigma=2.0), "unknown key 'sigma'"),
    # claims: one line naming the claim and the key
    (lambda d: d["claims"][4].update(row="actions_5h"), "claims[4]: row: 'actions_5h' is not a row of panel 'amount'"),
    (lambda d: d["claims"][8].update(row="actions_10h"),
     "claims[8]: row: 'actions_10h' is not a row of panel 'extrapolation'"),
    (lambda d: d["claims"][0].update(panel="amonut"), "claims[0]: panel: unknown panel 'amonut'; did you mean 'amount'"),
    (lambda d: d["claims"][0].update(metric="lpips"), "claims[0]: metric: unknown metric 'lpips'"),
    (lambda d: d["claims"][0].update(expect="above"), "claims[0]: expect: unknown expectation 'above'"),
    (lambda d: d["claims"][4].update(threshold="half"), "claims[4]: threshold must be a finite number, got 'half'"),
    (lambda d: d["claims"][4].update(threshold=True), "claims[4]: threshold must be a finite number, got True"),
    (lambda d: d["claims"][4].update(threshold=float("nan")), "claims[4]: threshold must be a finite number"),
    (lambda d: d["claims"][4].update(threshold=50), "claims[4]: threshold of rel_above is a fraction of the all-action "
                                                    "gain in [0, 1], got 50"),
    (lambda d: d["claims"][4].update(row="actions_all"), "claims[4]: row: 'actions_all' is a reference of panel"),
    (lambda d: d["claims"][0].update(row="actions_0h"), "claims[0]: row: 'actions_0h' is the zero reference"),
    (lambda d: d["claims"][1].update(id="amount_gap_psnr"), "claims[1]: id must be a unique lower-case identifier"),
    (lambda d: d["claims"][0].pop("threshold"), "claims[0]: missing required key 'threshold'"),
    (lambda d: d["claims"][0].update(tolerance=0.1), "claims[0]: unknown key 'tolerance'"),
    # golden: both paths required; the recipe must load; its profile's budgets are the recipe's
    (lambda d: d["golden"].pop("bundle"), "golden: missing required key 'bundle'"),
    (lambda d: d["golden"].update(recipe="recipes/nope.yaml"), "golden: recipe"),
    (lambda d: d["profiles"]["small"].update({"train.steps": 450}), "profiles.small: train.steps would override"),
])
def test_spec_is_strict(tmp_path, edit, message):
    path = _write_spec(tmp_path, edit)
    with pytest.raises(SpecError, match=re.escape(message)) as err:
        resolve_actgen(load_actgen_spec(path), "smoke", check=False)
    assert "\n" not in str(err.value) and str(err.value).startswith(str(path))  # one line, naming the file


def test_spec_claims_are_fixed_for_every_stated_value_above_half(spec):
    """Before any run: a gap claim per panel and metric, and "more than half of the all-action gain"
    for every row whose paper value the text states above 50% — and for no other row."""
    claims = {(c.panel, c.row, c.metric): c for c in spec.claims}
    assert len(claims) == len(spec.claims)
    for p in spec.panels:
        for m in ("psnr", "ssim"):
            gap = claims.pop((p.id, p.full, m))
            assert (gap.expect, gap.threshold) == ("gain_above", 0.0)
            for rid in p.rows:
                stated = spec.spec.row(rid).paper[f"{m}_rel"]
                if rid not in (p.zero, p.full) and stated is not None and stated > 50:
                    half = claims.pop((p.id, rid, m))
                    assert (half.expect, half.threshold) == ("rel_above", 0.5), half
    assert not claims, claims
    assert spec.spec.version >= 2 and spec.protocol["level"] == 0.95


# --------------------------------------------------------------------------- labels


def _episode(i: int, domain: str, length: int = 9) -> Episode:
    n = length + 1
    return Episode(image=np.full((n, 8, 8, 3), i % 256, np.uint8), action=np.arange(n) % 17,
                   reward=np.zeros(n, np.float32), done=np.arange(n) == length, discount=np.ones(n, np.float32),
                   events=np.zeros((n, 1), bool), achievements=np.zeros((n, 1), np.int32),
                   inventory=np.zeros((n, 0), np.int32), event_names=("collect_wood",), inventory_names=(),
                   domain=domain, seed=i)


@pytest.fixture(scope="module")
def hours_dataset(tmp_path_factory):
    """254 equal train episodes (one per 10 "hours", domains alternating) + 2 holdout: the spec's
    fractions must label exactly 1, 10 and 100 of them, and the overworld row the 127 overworld ones."""
    eps, splits = [], []
    for i in range(256):
        eps.append(_episode(i, "overworld" if i % 2 == 0 else "nether"))
        splits.append("holdout" if i in (0, 1) else "train")
    return write_dataset(tmp_path_factory.mktemp("hours") / "ds", eps, splits, identity={"synthetic": True})


def test_label_fraction_applied_per_row(spec, hours_dataset):
    expected = {"actions_0h": 0, "actions_10h": 1, "actions_100h": 10, "actions_1000h": 100,
                "actions_all": 254, "overworld_only": 127}
    for row in resolve_actgen(spec, "smoke", check=False):
        stats = label_stats(hours_dataset, row.config.loader)
        assert stats["episodes"] == expected[row.id], row.id
        # ... and it is what the training loader applies: the same episodes, in dataset order.
        loader = SequenceLoader(hours_dataset, row.config.loader, "train")
        assert int(loader.labeled.sum()) == stats["episodes"]
        assert [e.file for e, lab in zip(loader.episodes, loader.labeled) if lab] == stats["files"]
        assert stats["files"] == [e.file for e in loader.episodes if e.domain in stats["domains_nominal"]][:stats["episodes"]]
        if row.id == "overworld_only":
            assert stats["by_domain"] == {"overworld": 127, "nether": 0}
        assert stats["frac_realised"] == pytest.approx(stats["frames"] / stats["train_frames"])


# --------------------------------------------------------------------------- normalisation


def test_normalise_and_interval_rule():
    assert normalise(15.0, 10.0, 20.0) == 0.5
    assert normalise(10.0, 10.0, 20.0) == 0.0 and normalise(20.0, 10.0, 20.0) == 1.0
    assert normalise(22.0, 10.0, 20.0) == pytest.approx(1.2)  # above the all-action model is allowed
    assert decide_above(0.1, 0.3, 0.0) == REPRODUCED and decide_above(-0.3, -0.1, 0.0) == CONTRADICTED
    assert decide_above(-0.1, 0.3, 0.0) == INCONCLUSIVE and decide_above(0.0, 0.3, 0.0) == INCONCLUSIVE
    assert decide_above(0.55, 0.9, 0.5) == REPRODUCED and decide_above(0.1, 0.45, 0.5) == CONTRADICTED
    assert decide_above(0.4, 0.6, 0.5) == INCONCLUSIVE


def test_relative_scores_paired_exact():
    """Per-window noise shared by every model cancels in the paired bootstrap: the gap is exactly
    2 dB in every resample, so its interval is the point and the 25% row is 25% with a zero-width interval."""
    base = np.random.default_rng(0).normal(20.0, 5.0, 64)
    r = relative_scores({"zero": base, "mid": base + 0.5, "full": base + 2.0, "over": base + 3.0},
                        "zero", "full", resamples=500)
    assert r["gap_verdict"] == REPRODUCED and r["gap"] == pytest.approx(2.0) and r["level"] == 0.95
    assert r["gap_low"] == pytest.approx(2.0) and r["gap_high"] == pytest.approx(2.0)
    assert r["rows"]["mid"]["rel"] == pytest.approx(0.25) and r["rows"]["mid"]["gain"] == pytest.approx(0.5)
    assert r["rows"]["mid"]["rel_low"] == pytest.approx(0.25) and r["rows"]["mid"]["rel_high"] == pytest.approx(0.25)
    assert r["rows"]["over"]["rel"] == pytest.approx(1.5)
    assert r["rows"]["zero"]["rel"] == 0.0 and r["rows"]["full"]["rel"] == 1.0
    with pytest.raises(ValueError, match="per-window values"):
        relative_scores({"zero": base, "full": base[:10]}, "zero", "full", resamples=10)


def test_bootstrap_interval_is_the_direct_computation():
    """The intervals are percentiles of the paired resampled means: the same index draws for every
    row (numpy's generator seeded with `seed`), computed here directly; and close to the normal
    approximation gap ± z·sd/√N at this N."""
    rng = np.random.default_rng(3)
    N, B, seed, level = 96, 3000, 7, 0.9
    zero = rng.normal(20.0, 2.0, N)
    full = zero + 1.0 + rng.normal(0, 1.0, N)
    mid = zero + 0.6 + rng.normal(0, 1.0, N)
    r = relative_scores({"zero": zero, "mid": mid, "full": full}, "zero", "full", resamples=B, level=level, seed=seed)
    idx = np.random.default_rng(seed).integers(N, size=(B, N))
    gap_b = full[idx].mean(1) - zero[idx].mean(1)
    gain_b = mid[idx].mean(1) - zero[idx].mean(1)
    q = [5.0, 95.0]
    assert [r["gap_low"], r["gap_high"]] == pytest.approx(list(np.percentile(gap_b, q)), rel=1e-12)
    e = r["rows"]["mid"]
    assert [e["gain_low"], e["gain_high"]] == pytest.approx(list(np.percentile(gain_b, q)), rel=1e-12)
    assert r["gap_verdict"] == REPRODUCED and (gap_b > 0).all()
    assert [e["rel_low"], e["rel_high"]] == pytest.approx(list(np.percentile(gain_b / gap_b, q)), rel=1e-12)
    assert e["rel"] == pytest.approx((mid.mean() - zero.mean()) / (full.mean() - zero.mean()))
    d = full - zero
    half = 1.6448536269514722 * d.std(ddof=1) / np.sqrt(N)  # z at 90%
    assert r["gap_low"] == pytest.approx(d.mean() - half, abs=0.1 * half)
    assert r["gap_high"] == pytest.approx(d.mean() + half, abs=0.1 * half)


@pytest.mark.parametrize("shift, verdict", [(+0.5, REPRODUCED), (-0.5, CONTRADICTED), (0.0, INCONCLUSIVE)])
def test_gap_verdict_three_ways(shift, verdict):
    """A gap whose interval lies wholly above 0 is reproduced, wholly below contradicted, else
    inconclusive; rel (with its interval) exists only for a reproduced gap."""
    rng = np.random.default_rng(1)
    N = 64
    zero = rng.normal(20.0, 1.0, N)
    noise = rng.normal(0, 1.0, N)
    full = zero + shift + (noise - noise.mean())  # gap = shift exactly, ~0.125 dB of evaluation noise
    mid = zero + shift / 2 + rng.normal(0, 0.5, N)
    r = relative_scores({"zero": zero, "mid": mid, "full": full}, "zero", "full", resamples=2000)
    assert r["gap"] == pytest.approx(shift, abs=1e-12) and r["gap_verdict"] == verdict
    assert r["gap_low"] < shift < r["gap_high"]
    assert r["rows"]["mid"]["mean"] == pytest.approx(mid.mean())
    rel = r["rows"]["mid"]
    if verdict == REPRODUCED:
        assert r["gap_low"] > 0 and rel["rel_low"] < rel["rel"] < rel["rel_high"]
    else:
        assert rel["rel"] is None and rel["rel_low"] is None and rel["rel_high"] is None
        assert (r["gap_high"] < 0) == (verdict == CONTRADICTED)


def _claim_scores(spec, shift: dict[str, float], N: int = 64, resamples: int = 1000) -> dict:
    """Scores of every panel from synthetic per-window values: row = base + shift[row] + noise of mean 0
    (so the gain is the shift exactly; 0.05 per window for the all-action row, 0.8 for the others)."""
    rng = np.random.default_rng(5)
    base = rng.normal(20.0, 3.0, N)
    noise = {rid: rng.normal(0, 0.05 if rid == "actions_all" else 0.8, N) for rid in shift}
    vals = {rid: base + s + noise[rid] - noise[rid].mean() for rid, s in shift.items()}
    vals["actions_0h"] = base
    return {p.id: {m: relative_scores({rid: vals[rid] for rid in p.rows if rid in vals}, p.zero, p.full,
                                      resamples=resamples) for m in ("psnr", "ssim")} for p in spec.panels}


def test_claims_decided_by_the_interval(spec):
    """rel above 0.5: reproduced when the interval lies wholly above, contradicted wholly below,
    inconclusive when it straddles; all of them "not evaluated" when the gap is not reproduced."""
    shift = {"actions_0h": 0.0, "actions_10h": 1.6, "actions_100h": 0.4, "actions_1000h": 2.0, "actions_all": 2.0,
             "overworld_only": 1.0}  # rel 0.8 / 0.2 / 1.0 / 0.5
    results = {r.claim.id: r for r in evaluate_claims(spec, _claim_scores(spec, shift))}
    verdicts = {k: r.verdict for k, r in results.items()}
    assert verdicts == {**{f"{p}_gap_{m}": REPRODUCED for p in ("amount", "extrapolation") for m in ("psnr", "ssim")},
                        "h10_half_psnr": REPRODUCED, "h10_half_ssim": REPRODUCED,
                        "h100_half_psnr": CONTRADICTED, "h100_half_ssim": CONTRADICTED,
                        "overworld_half_psnr": INCONCLUSIVE, "overworld_half_ssim": INCONCLUSIVE}
    h10, ow = results["h10_half_psnr"], results["overworld_half_psnr"]
    assert h10.low > 0.5 and h10.value == pytest.approx(0.8, abs=0.01) and h10.windows == 64
    assert ow.low < 0.5 < ow.high and results["h100_half_psnr"].high < 0.5
    assert results["amount_gap_psnr"].value == pytest.approx(2.0, abs=0.05)  # gain_above: the gap itself

    md = render_claims(spec, "smoke", list(results.values()))
    assert "- **reproduced** — 10 h of actions recover more than half of the all-action PSNR gain: psnr rel. " \
           "actions_10h = 80% [" in md
    assert "(95% paired bootstrap, N = 64 windows, 1000 resamples; expect > 50%) · paper: 53% (reproduced)" in md
    assert "One training seed per row: the intervals cover evaluation noise only" in md
    assert "Summary: 6 reproduced, 2 contradicted, 2 inconclusive, 0 not evaluated (of 10)." in md
    rows = list(csv.DictReader(claims_csv(spec, list(results.values())).splitlines()))
    assert [r["id"] for r in rows] == [c.id for c in spec.claims]
    assert rows[4]["verdict"] == REPRODUCED and float(rows[4]["low"]) == h10.low and rows[4]["paper"] == "0.53"

    # The gap not reproduced (all-action model no better / worse): rel is undefined, its claims not evaluated.
    for full, gap in ((0.0, INCONCLUSIVE), (-2.0, CONTRADICTED)):
        res = {r.claim.id: r for r in evaluate_claims(spec, _claim_scores(spec, {**shift, "actions_all": full}))}
        assert res["amount_gap_psnr"].verdict == gap and res["extrapolation_gap_ssim"].verdict == gap
        half = [r for r in res.values() if r.claim.expect == "rel_above"]
        assert all(r.verdict == NOT_EVALUATED and r.reason == f"gap {gap}: rel undefined" for r in half)
        assert all(r.value is None for r in half)

    # A row without a current result: "not evaluated", naming it — never a guessed number.
    res = {r.claim.id: r for r in evaluate_claims(spec, _claim_scores(spec, {k: v for k, v in shift.items()
                                                                             if k != "actions_10h"}))}
    assert res["h10_half_ssim"].verdict == NOT_EVALUATED and res["h10_half_ssim"].reason == "no current result: actions_10h"
    assert res["h100_half_ssim"].verdict == CONTRADICTED
    res = evaluate_claims(spec, {}, {"actions_0h": "config changed"})
    assert all(r.verdict == NOT_EVALUATED and "no current result: actions_0h" in r.reason for r in res)


def _fake_record(rid: str, psnr: dict, ssim: dict, episodes: int) -> dict:
    domains = {d: {"windows": len(psnr[d]), "window_ids": [f"{d}@{i}" for i in range(len(psnr[d]))],
                   "psnr_per_window": list(psnr[d]), "ssim_per_window": list(ssim[d])} for d in psnr}
    return {"row": {"id": rid}, "protocol": {"horizon": 16, "context": 3, "windows": 8, "seed": 0},
            "provenance": {"machine": {"cpu": "test-cpu", "cpu_count": 2, "torch_threads": 2}},
            "metrics": {"domains": domains, "ceiling": {d: {"psnr": 30.0, "ssim": 0.9} for d in psnr},
                        "labels": {"episodes": episodes, "train_episodes": 100, "frac_realised": episodes / 100,
                                   "domains_nominal": ["overworld"] if rid == "overworld_only" else ["overworld", "nether"],
                                   "files": [f"ep{i}" for i in range(episodes)] + ([rid] if rid == "overworld_only" else [])},
                        "device": "cpu"}}


def test_table_on_hand_made_records(spec):
    """Amount panel: an exact paired 2 dB / 0.2 gap → percentages; extrapolation panel (nether):
    the references tie within noise → "undefined: gap inconclusive", never a percentage."""
    rng = np.random.default_rng(0)
    base = {d: rng.normal(20, 3, 8) for d in ("overworld", "nether")}
    sbase = {d: rng.uniform(0.3, 0.5, 8) for d in ("overworld", "nether")}
    # ±3 dB per window around a 0.1 dB gap: the SE of the gap is ~1 dB, 0.1 is far inside it
    noise = {"nether": 0.1 + 3.0 * (-1.0) ** np.arange(8)}
    shift = {"actions_0h": 0.0, "actions_10h": 1.0, "actions_100h": 1.5, "actions_1000h": 2.0, "actions_all": 2.0}
    records = {}
    for rid, s in shift.items():
        # nether: the all-action model only differs by noise from the no-action one
        p = {"overworld": base["overworld"] + s, "nether": base["nether"] + (noise["nether"] if rid == "actions_all" else 0)}
        q = {"overworld": sbase["overworld"] + s / 10, "nether": sbase["nether"]}
        records[rid] = _fake_record(rid, p, q, episodes=int(s * 50))
    records["overworld_only"] = _fake_record("overworld_only", {d: base[d] + 1 for d in base},
                                             {d: sbase[d] for d in base}, episodes=50)
    rows = resolve_actgen(spec, "smoke", check=False)
    table = build_table(spec, "smoke", rows, records, {})
    lines = {(line[0], line[1]): dict(zip(table.header, line)) for line in table.rows}
    amount = {r.name: lines[("Amount of actions", r.name)] for r in rows if r.id in shift}
    extra = {name: cells for (panel, name), cells in lines.items() if panel != "Amount of actions"}
    names = {r.id: r.name for r in rows}
    # Amount is evaluated on both domains: overworld gap 2 dB exactly, nether gap = noise mean.
    gap = np.concatenate([base["overworld"] + 2, base["nether"] + noise["nether"]]).mean() \
        - np.concatenate([base["overworld"], base["nether"]]).mean()
    assert amount[names["actions_0h"]]["PSNR rel."] == "0% (ref.)"
    assert amount[names["actions_all"]]["PSNR rel."] == "100% (ref.)"
    assert amount[names["actions_1000h"]]["SSIM rel."].startswith("100% [100%, 100%]")
    assert amount[names["actions_10h"]]["SSIM rel."].startswith("50% [50%, 50%]")
    assert amount[names["actions_10h"]]["Paper PSNR rel."] == "53%"
    assert amount[names["actions_1000h"]]["Paper PSNR rel."] == "n/a (figure only)"
    assert amount[names["actions_10h"]]["Actions (paper)"] == "10 of 2541 h (0.39%)"
    assert amount[names["actions_10h"]]["N"] == "16"
    ow = extra[names["overworld_only"]]
    assert ow["PSNR rel."] == ow["SSIM rel."] == "undefined: gap inconclusive" and ow["Paper SSIM rel."] == "80%"
    assert "overworld only" in ow["Actions (ours)"]
    csv = {(r[0], r[1]): dict(zip(table.csv_header, r)) for r in table.csv_rows}
    assert csv[("amount", "actions_all")]["psnr_gap"] == pytest.approx(gap)
    amount_all = csv[("amount", "actions_all")]
    assert amount_all["ssim_gap_verdict"] == REPRODUCED and amount_all["ssim_gap_low"] > 0  # no SSIM noise
    assert csv[("amount", "actions_10h")]["ssim_gap_verdict"] == REPRODUCED  # the panel's, on every row
    ex = csv[("extrapolation", "overworld_only")]
    assert ex["psnr_gap_verdict"] == INCONCLUSIVE and ex["psnr_rel"] is None
    assert ex["psnr_gap_low"] < 0 < ex["psnr_gap_high"]
    assert any(n.startswith("Overworld actions, evaluated on the nether, PSNR: gap all − no actions = +0.1 dB [")
               and n.endswith(": inconclusive.") for n in table.notes)


# --------------------------------------------------------------------------- end to end


def _missing_pieces() -> str | None:
    try:
        from dreamer4.train.encode import encode_dataset  # noqa: F401
        from dreamer4.train.tokenizer import train_tokenizer  # noqa: F401
    except ImportError as e:
        return f"tokenizer/encode pieces not ready (dreamer4.train.tokenizer / dreamer4.train.encode): {e}"
    return None


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    why = _missing_pieces()
    if why:
        pytest.skip(why)
    root = tmp_path_factory.mktemp("actgen")
    paths = {"results_root": root / "results", "data_dir": root / "data", "work_dir": root / "runs"}
    logs = []
    t0 = time.perf_counter()
    records = run_actgen("smoke", log=logs.append, **paths)
    return {"records": records, "paths": paths, "logs": logs, "seconds": time.perf_counter() - t0}


@pytest.mark.slow
def test_smoke_end_to_end(spec, smoke_run):
    from dreamer4.data.episodes import Dataset

    records, paths = smoke_run["records"], smoke_run["paths"]
    assert [r["row"]["id"] for r in records] == [r.id for r in spec.spec.rows]
    ds = Dataset.open(paths["data_dir"])
    assert set(ds.manifest["counts"]["by_domain"]) == {"overworld", "nether"}
    rows = {r.id: r for r in resolve_actgen(spec, "smoke", check=False)}
    windows = None
    for rec in records:
        rid = rec["row"]["id"]
        path = paths["results_root"] / "actgen" / "smoke" / f"{rid}.json"
        assert json.loads(path.read_text()) == json.loads(json.dumps(rec))
        assert rec["config_hash"] == rows[rid].config_hash and "git_commit" in rec["provenance"]
        assert rec["spec"]["version"] == spec.spec.version and rec["protocol"]["context"] == 3
        m = rec["metrics"]
        # The labels the record reports are the ones the training loader applied.
        loader = SequenceLoader(ds, rows[rid].config.loader, "train")
        assert m["labels"]["episodes"] == int(loader.labeled.sum())
        assert m["eval_actions"] == (m["labels"]["frames"] > 0)
        for d in ("overworld", "nether"):
            dm = m["domains"][d]
            assert dm["windows"] == 4 and len(dm["psnr_per_window"]) == 4 and len(dm["ssim_by_step"]) == 16
            assert all(np.isfinite(dm["psnr_per_window"])) and all(0 <= s <= 1 for s in dm["ssim_per_window"])
        ids = {d: m["domains"][d]["window_ids"] for d in m["domains"]}
        windows = windows or ids
        assert ids == windows  # every model on the same windows
    assert records[0]["metrics"]["labels"]["episodes"] == 0 and records[4]["metrics"]["labels"]["frac_realised"] == 1.0
    assert records[5]["metrics"]["labels"]["by_domain"]["nether"] == 0

    out = write_tables("smoke", results_root=paths["results_root"])
    md = out["md"].read_text()
    for name in ("No actions (0 h)", "Overworld actions only", "Paper PSNR rel.", "Models: every row's dynamics "
                 "model starts from scratch: dynamics (4 steps, shortcut forcing), on a tokenizer trained here"):
        assert name in md
    header = out["csv"].read_text().splitlines()[0]
    assert header.startswith("panel,id,model") and "psnr_gap_verdict" in header
    assert "Summary:" in out["claims_md"].read_text() and out["claims_csv"].read_text().startswith("id,name,panel")
    assert out["tex"].read_text().startswith("% actgen") and "\\begin{tabular}" in out["tex"].read_text()


@pytest.mark.slow
def test_golden_rows_train_the_recipe_stages_on_the_bundles_tokenizer(smoke_run, tmp_path):
    """At a recipe's profile every row pretrains, then finetunes from those weights, on the bundle's
    tokenizer (unpacked, never trained); the record names both stages and the tokenizer's sha256, and
    a changed pretraining stage makes the result stale."""
    from dreamer4.world_model import export_world_model, read_card

    paths = smoke_run["paths"]
    runs = paths["work_dir"]
    tok_run = next((runs / "shared").glob("tokenizer-*"))
    bundle = tmp_path / "bundle"
    export_world_model(tok_run, next(runs.glob("actions_all-*")) / "dynamics", bundle)
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump({
        "version": 1, "profile": "smoke", "base": ["data_dir=elsewhere", "dynamics.context_skip=true"],
        "domains": ["overworld", "nether"], "tokenizer": ["train.steps=1"],
        "pretrain": ["objective.shortcut=false", "train.steps=3"], "finetune": ["objective.shortcut=true", "train.steps=2"],
        "eval": {"sampled": ["sampling.steps=2"]}, "seeds": [0]}))
    spec_path = _write_spec(tmp_path, lambda d: d.update(golden={"recipe": str(recipe), "bundle": str(bundle)}))
    spec = load_actgen_spec(spec_path)
    out = {"results_root": tmp_path / "results", "data_dir": paths["data_dir"], "work_dir": tmp_path / "runs"}
    logs = []
    records = run_actgen("smoke", spec_path, rows=["actions_0h", "actions_all"], log=logs.append, **out)
    assert not any("tokenizer (train)" in line for line in logs)
    rows = {r.id: r for r in resolve_actgen(spec, "smoke", check=False)}
    sha = read_card(bundle, "tokenizer")["sha256"]
    for rec in records:
        row = rows[rec["row"]["id"]]
        (name, pre_cfg), = row.stages
        assert name == "pretrain" and not pre_cfg.objective.shortcut and row.config.objective.shortcut
        assert pre_cfg.dynamics.context_skip and row.config.data_dir == pre_cfg.data_dir != "elsewhere"
        train = rec["metrics"]["train"]
        assert train["stages"]["pretrain"]["steps"] == 3 and train["stages"]["dynamics"]["steps"] == 2
        assert rec["protocol"]["tokenizer_sha256"] == sha == rec["metrics"]["tokenizer"]["sha256"]
        assert rec["stages"]["pretrain"]["config_hash"] == rec["protocol"]["stages"]["pretrain"]
        run = tmp_path / "runs" / f"{row.id}-{row.config_hash}"
        assert (run / "pretrain" / "checkpoints" / "last.pt").is_file()
        assert current(rec, row, spec, spec.protocol_at("smoke")) is None
        assert models_note(rec).startswith("Models: every row's dynamics model starts from scratch: pretrain "
                                            "(3 steps, diffusion forcing + context skip) → dynamics (2 steps, "
                                            f"shortcut forcing + context skip), on the shipped golden tokenizer "
                                            f"(sha256 {sha[:12]}); generations ")
    # the latents are the bundle's tokenizer's, cached under its sha256
    assert (tmp_path / "runs" / "shared" / f"latents-golden-{sha[:12]}").is_dir()
    # another pretraining stage → stale, though the final stage's config is the same
    recipe.write_text(recipe.read_text().replace("train.steps=3", "train.steps=4"))
    spec2 = load_actgen_spec(spec_path)
    row2 = resolve_actgen(spec2, "smoke", check=False)[0]
    assert row2.config_hash == rows["actions_0h"].config_hash
    assert "protocol changed" in current(records[0], row2, spec2, spec2.protocol_at("smoke"))


@pytest.mark.slow
def test_smoke_rerun_skips_current_rows(smoke_run):
    paths = smoke_run["paths"]
    files = sorted((paths["results_root"] / "actgen" / "smoke").glob("*.json"))
    before = {p: p.stat().st_mtime_ns for p in files}
    logs = []
    records = run_actgen("smoke", log=logs.append, **paths)
    assert any("nothing to do" in line for line in logs)
    assert {p: p.stat().st_mtime_ns for p in files} == before
    assert [r["metrics"] for r in records] == [r["metrics"] for r in smoke_run["records"]]
    logs = []
    run_actgen("smoke", rows=["actions_0h"], log=logs.append, **paths)
    assert logs[0].endswith("current result kept (config %s)" % records[0]["config_hash"])
    # What makes a result stale: the measured protocol (not the table-time bootstrap settings).
    spec = load_actgen_spec(SPEC_PATH)
    row = resolve_actgen(spec, "smoke", check=False)[0]
    protocol = spec.protocol_at("smoke")
    assert current(records[0], row, spec, protocol) is None
    assert current(records[0], row, spec, {**protocol, "bootstrap": 5, "level": 0.9}) is None
    why = current(records[0], row, spec, {**protocol, "windows": 5})
    assert why.startswith("protocol changed: windows ") and why.endswith(" → 5")  # only the key that changed
    assert "config changed" in current(records[0], resolve_actgen(spec, "smoke", ["seed=1"], check=False)[0],
                                       spec, protocol)
