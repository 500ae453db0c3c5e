"""Tables and claims from result files only: a golden tiny table cell by cell, missing and stale
rows, the claim rules on hand-made numbers, and the paper's numbers (spec = paper.py = .tex)."""

import csv
import io
import json
import math
import re
import statistics
import textwrap

import numpy as np

import pytest

from dreamer4.config import REPO_ROOT
from dreamer4.experiments.cascade import make_record
from dreamer4.experiments.results import row_path, seed_path
from dreamer4.experiments.resolve import resolve
from dreamer4.experiments.spec import Check, load_spec
from dreamer4.io import atomic_write_json
from dreamer4.report import claims as C
from dreamer4.report.paper import TAB_ABLATIONS, paper_rows
from dreamer4.report.tables import build, tex_escape, to_csv, to_latex, to_markdown, write_tables

CASCADE = REPO_ROOT / "ablations" / "cascade.yaml"
TEX = REPO_ROOT.parent / "shared" / "paper" / "dreamer4.tex"

TINY = """\
    version: 1
    experiment: tiny
    metrics: [train_step_s, fps, fvd]
    seeds: [0, 1]
    base: {sampling.steps: 64}
    rows:
      - {id: a, name: "Base & co", paper: {train_step_s: 2.0, fps: 1.0, fvd: 300}}
      - {id: b, name: "+ K=4", overrides: {sampling.steps: 4}, paper: {train_step_s: 2.0, fps: 10.0, fvd: 600}}
      - {id: c, name: "+ N_z x2", overrides: {dynamics.spatial_tokens: {times: 2}},
         paper: {train_step_s: 3.0, fps: 8.0, fvd: 150}}
    claims:
      - id: k4_worse
        claim: fewer steps degrade FVD
        checks: [{metric: fvd, row: b, vs: a, expect: increase, tolerance: 0.1}]
      - id: nz_better
        claim: more tokens improve FVD
        checks: [{metric: fvd, row: c, vs: b, expect: decrease, tolerance: 0.1}]
    """


def _m(ts, fps, fvd):
    return {"train_step_s": ts, "fps": fps, "fvd": fvd, "fvd_chunks": 32, "fvd_extractor": "i3d:fp32"}


# {row: {seed: metrics}}; row c was never measured
OURS = {"a": {0: _m(0.5, 4.0, 200.0), 1: _m(0.7, 4.0, 220.0)},
        "b": {0: _m(0.25, 40.0, 500.0), 1: _m(0.35, 40.0, 560.0)}}
T1 = 12.706204736174698  # Student t, 0.975 quantile, 1 dof (tables)


def _write(root, spec, rows, ours):
    for row in rows:
        for seed, m in ours.get(row.id, {}).items():
            seeded = row.at_seed(seed)
            atomic_write_json(seed_path(root, spec, "smoke", row.id, seed),
                              make_record(spec, "smoke", seeded, m, 1.0, seed=seed))


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(textwrap.dedent(TINY))
    spec = load_spec(path)
    root = tmp_path / "results"
    _write(root, spec, resolve(spec, "smoke"), OURS)
    return path, spec, root


def test_golden_csv_cell_by_cell(tiny):
    path, spec, root = tiny
    table, _, _ = build(spec, "smoke", root)
    got = list(csv.reader(io.StringIO(to_csv(table))))
    half_ts = T1 * statistics.stdev([0.5, 0.7]) / 2 ** 0.5
    half_fvd_a, half_fvd_b = (T1 * statistics.stdev(v) / 2 ** 0.5 for v in ([200, 220], [500, 560]))
    golden = [
        ["id", "model", "train_step_s", "fps", "fvd", "train_step_s_ci95", "fps_ci95", "fvd_ci95", "seeds",
         "fvd_chunks", "train_step_s_ratio", "fps_ratio", "fvd_ratio", "paper_train_step_s", "paper_fps",
         "paper_fvd", "paper_train_step_s_ratio", "paper_fps_ratio", "paper_fvd_ratio"],
        ["a", "Base & co", 0.6, 4.0, 210.0, half_ts, 0.0, half_fvd_a, 2, 64, 1.0, 1.0, 1.0,
         2.0, 1.0, 300, 1.0, 1.0, 1.0],
        ["b", "+ K=4", 0.3, 40.0, 530.0, half_ts / 2, 0.0, half_fvd_b, 2, 64, 0.5, 10.0, 530 / 210,
         2.0, 10.0, 600, 1.0, 10.0, 2.0],
        ["c", "+ N_z x2", "", "", "", "", "", "", "", "", "", "", "", 3.0, 8.0, 150, 1.5, 8.0, 0.5],
    ]
    assert got[0] == golden[0]
    assert len(got) == len(golden)
    for g_row, e_row in zip(got[1:], golden[1:]):
        assert len(g_row) == len(e_row)
        for g, e in zip(g_row, e_row):
            if isinstance(e, str):
                assert g == e
            else:
                assert float(g) == pytest.approx(e, rel=1e-9, abs=1e-12)


def test_markdown_and_latex_cells(tiny):
    path, spec, root = tiny
    table, _, _ = build(spec, "smoke", root)
    md = to_markdown(table)
    assert "| Model | Train step s | FPS | FVD | S | N | Paper Train step s | Paper FPS | Paper FVD |" in md
    assert "| + K=4 | 0.30 ± 0.64 (×0.50) | 40.0 ± 0.0 (×10.00) | 530 ± 381 (×2.52) | 2 | 64 | 2.00 (×1.00) |" in md
    assert "| + N_z x2 | — | — | — | — | — | 3.00 (×1.50) | 8.0 (×8.00) | 150 (×0.50) |" in md
    assert "no current result (seeds 0, 1: no result: c)" in md and "--rows c" in md
    assert "i3d:fp32" in md and "CPU" in md and "precision" in md  # FVD features, hardware, precision
    tex = to_latex(table)
    assert r"Base \& co & 0.60 $\pm$ 1.27 ($\times$1.00)" in tex and r"+ N\_z x2 & --- & ---" in tex
    assert tex_escape("50% of #1_a") == r"50\% of \#1\_a"


def test_stale_results_are_not_shown(tiny, tmp_path):
    path, spec, root = tiny
    edited = tmp_path / "edited.yaml"
    edited.write_text(textwrap.dedent(TINY).replace("sampling.steps: 4}", "sampling.steps: 8}"))
    table, _, _ = build(load_spec(edited), "smoke", root)
    by_id = {r[0]: r for r in table.csv_rows}
    assert by_id["a"][2] == pytest.approx(0.6) and by_id["b"][2] is None  # b's config changed: stale
    assert any("config changed" in n for n in table.notes)


def test_a_missing_seed_is_named_and_the_row_shows_its_other_seed(tiny):
    path, spec, root = tiny
    seed_path(root, spec, "smoke", "b", 1).unlink()
    table, claims_md, records = build(spec, "smoke", root)
    assert records["b"]["seeds"] == [0] and records["b"]["metrics"]["fvd"] == 500.0
    assert any("seed 1: no result: b" in n for n in table.notes)
    assert "S = 1" not in claims_md and "one seed: no interval" in claims_md
    assert "**inconclusive** — fewer steps degrade FVD" in claims_md


def test_write_tables_claims_and_aggregates(tiny):
    path, spec, root = tiny
    paths = write_tables(path, "smoke", root)
    assert sorted(paths) == ["claims", "csv", "md", "tex"]
    claims = paths["claims"].read_text()
    # b/a over seeds: ln ratios 0.916 / 0.934 → Welch (S = 2) interval around ×2.52, wholly above ×1.10
    assert "- **reproduced** — fewer steps degrade FVD: fvd b/a = ×2.52 [" in claims
    assert "Welch t, S = 2; expect > ×1.10) · paper: ×2.00 (reproduced)" in claims
    assert "- **not evaluated (no result: c)** — more tokens improve FVD" in claims
    assert "Seeds per row: 2 (0, 1). FVD/KVD: N = 32 generated chunks per seed." in claims
    agg = json.loads(row_path(root, spec, "smoke", "a").read_text())
    assert agg["seeds"] == [0, 1] and agg["metrics"]["fvd_per_seed"] == [200.0, 220.0]


def test_first_row_missing_means_no_ratios(tiny):
    path, spec, root = tiny
    for seed in (0, 1):
        seed_path(root, spec, "smoke", "a", seed).unlink()
    table, _, _ = build(spec, "smoke", root)
    assert table.csv_rows[1][10:13] == [None, None, None] and table.csv_rows[1][2] == pytest.approx(0.3)
    assert any("need the first row" in n for n in table.notes)


def test_compare_a_reproduction_row_by_row_and_claim_by_claim(tiny, tmp_path):
    import shutil

    from dreamer4.report.reproduce import compare, write_comparison

    path, spec, root = tiny
    fresh = tmp_path / "fresh"
    shutil.copytree(root, fresh)
    text, summary = compare(path, "smoke", fresh, root)
    assert summary == {"rows": 2, "differ": [], "missing": ["c"]}
    assert "| a | fvd | 210 | 210 | ×1.00 (bit-identical) | 2 | same |" in text
    assert "| fewer steps degrade FVD | reproduced | reproduced |" in text
    moved = {"a": OURS["a"], "b": {0: _m(0.25, 40.0, 5000.0), 1: _m(0.35, 40.0, 5600.0)}}
    _write(fresh, spec, resolve(spec, "smoke"), moved)
    text, summary = compare(path, "smoke", fresh, root)
    assert summary["differ"] == ["b.fvd"] and "| b | fvd | 530 | 5300 | ×10.00 [" in text
    assert write_comparison(path, "smoke", fresh, root).name == "reproduction.md"


# --------------------------------------------------------------------------- claims logic


@pytest.mark.parametrize("expect, lo, hi, tol, verdict", [
    ("increase", 1.2, 1.9, 0.1, C.REPRODUCED),
    ("increase", 1.05, 1.9, 0.1, C.INCONCLUSIVE),  # a real-looking effect whose interval reaches the tolerance
    ("increase", 0.5, 1.05, 0.1, C.CONTRADICTED),
    ("decrease", 0.4, 0.8, 0.1, C.REPRODUCED),
    ("decrease", 0.92, 0.99, 0.1, C.CONTRADICTED),  # surely smaller than the claimed 10% drop
    ("decrease", 0.7, 1.2, 0.1, C.INCONCLUSIVE),
    ("no_increase", 0.5, 1.08, 0.1, C.REPRODUCED),
    ("no_increase", 1.15, 1.3, 0.1, C.CONTRADICTED),
    ("no_increase", 0.9, 1.3, 0.1, C.INCONCLUSIVE),  # wide noise no longer passes a "no change" claim
    ("no_decrease", 0.95, 1.4, 0.1, C.REPRODUCED),
    ("no_decrease", 0.6, 0.85, 0.1, C.CONTRADICTED),
    ("no_change", 0.93, 1.07, 0.1, C.REPRODUCED),
    ("no_change", 0.85, 1.07, 0.1, C.INCONCLUSIVE),
    ("no_change", 1.2, 1.5, 0.1, C.CONTRADICTED),
    ("no_change", 0.5, 0.8, 0.1, C.CONTRADICTED),
])
def test_decide(expect, lo, hi, tol, verdict):
    assert C.decide(expect, lo, hi, tol) == verdict


def test_intervals_against_scipy_and_a_hand_computation():
    from scipy import stats

    a, b = [100.0, 200.0, 400.0], [50.0, 110.0, 190.0]  # positively correlated over seeds: paired
    iv = C.ratio_interval(a, b)
    la, lb = np.log(a), np.log(b)
    d = la - lb
    half = 4.302652729911275 * d.std(ddof=1) / 3 ** 0.5  # t(0.975, 2 dof) from tables, by hand
    assert iv.method == "paired t" and iv.seeds == 3 and iv.correlation > 0.99
    assert (math.log(iv.lo), math.log(iv.hi)) == pytest.approx((d.mean() - half, d.mean() + half))
    ref = stats.ttest_rel(la, lb).confidence_interval(0.95)
    assert (math.log(iv.lo), math.log(iv.hi)) == pytest.approx((ref.low, ref.high))
    # two seeds (or uncorrelated rows): Welch's unpaired interval
    a2, b2 = [100.0, 120.0], [200.0, 180.0]
    iv2 = C.ratio_interval(a2, b2)
    ref2 = stats.ttest_ind(np.log(a2), np.log(b2), equal_var=False).confidence_interval(0.95)
    assert iv2.method == "Welch t" and (math.log(iv2.lo), math.log(iv2.hi)) == pytest.approx((ref2.low, ref2.high))
    one = C.ratio_interval([100.0], [50.0])
    assert one.method == "one seed" and (one.lo, one.hi) == (0.0, math.inf) and one.ratio == pytest.approx(2.0)
    assert C.ratio_interval([100.0], [50.0], exact=True).hi == pytest.approx(2.0)
    # equal values at every seed of both rows (equal event counts): no spread estimate, so no interval and
    # no verdict, rather than a zero-width interval that decides (diamond, S = 2, session 16)
    flat = C.ratio_interval([1.0, 1.0], [4.0, 4.0])
    assert flat.method == "no seed spread" and (flat.lo, flat.hi) == (0.0, math.inf)
    assert flat.ratio == pytest.approx(0.25) and C.decide("increase", flat.lo, flat.hi, 0.0) == C.INCONCLUSIVE


def test_check_pairs_seeds_and_refuses_missing_rows():
    check = Check(metric="fvd", row="b", vs="a", expect="decrease", tolerance=0.05)
    values = {"a": {0: {"fvd": 100.0}, 1: {"fvd": 130.0}, 2: {"fvd": 90.0}},
              "b": {0: {"fvd": 80.0}, 1: {"fvd": 100.0}, 2: {"fvd": 75.0}}}
    r = C.evaluate_check(check, values)
    assert r.interval.method == "paired t" and r.ratio == pytest.approx(math.exp(np.mean(np.log([0.8, 100 / 130, 75 / 90]))))
    assert r.verdict == C.REPRODUCED  # consistent ~20% drop over 3 paired seeds
    noisy = {"a": values["a"], "b": {0: {"fvd": 80.0}, 1: {"fvd": 140.0}, 2: {"fvd": 60.0}}}
    assert C.evaluate_check(check, noisy).verdict == C.INCONCLUSIVE
    missing = C.evaluate_check(check, {"a": {0: {"fvd": 100.0}}})
    assert missing.verdict == C.NOT_EVALUATED and missing.ratio is None
    assert C.evaluate_check(check, {"a": {0: {"fvd": 1.0}}, "b": {1: {"fvd": 1.0}}}).reason.startswith("no common")


def test_claim_verdict_combines_checks(tiny):
    path, spec, root = tiny
    claim = spec.claims[0]
    ok = C.CheckResult(claim.checks[0], C.REPRODUCED)
    unsure = C.CheckResult(claim.checks[0], C.INCONCLUSIVE)
    bad = C.CheckResult(claim.checks[0], C.CONTRADICTED)
    assert C.ClaimResult(claim, (ok, ok)).verdict == C.REPRODUCED
    assert C.ClaimResult(claim, (ok, unsure)).verdict == C.INCONCLUSIVE
    assert C.ClaimResult(claim, (unsure, bad)).verdict == C.CONTRADICTED


def test_every_cascade_claim_holds_on_the_papers_numbers():
    spec = load_spec(CASCADE)
    assert {c.id for c in spec.claims} >= {"fewer_steps_degrade", "shortcut_recovers", "x_loss", "ramp", "alt_lengths",
                                           "temporal_every", "gqa", "time_factorized", "registers", "spatial_tokens"}
    results = C.evaluate_claims(spec, C.values_from_paper(spec), exact=True)
    assert {r.claim.id: r.verdict for r in results} == {c.id: C.REPRODUCED for c in spec.claims}


def test_a_claim_naming_an_unknown_metric_is_a_one_line_error(tmp_path):
    from dreamer4.experiments.spec import SpecError

    bad = textwrap.dedent(TINY).replace("checks: [{metric: fvd, row: b", "checks: [{metric: lpips, row: b")
    (tmp_path / "bad.yaml").write_text(bad)
    with pytest.raises(SpecError, match="metric 'lpips' is not one of the spec's metrics") as info:
        load_spec(tmp_path / "bad.yaml")
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- the paper's numbers


def test_spec_paper_numbers_equal_paper_py():
    spec = load_spec(CASCADE)
    assert {r.name: r.paper for r in spec.rows} == paper_rows("ablations")
    assert list(TAB_ABLATIONS) == [r.name for r in spec.rows]


@pytest.mark.skipif(not TEX.is_file(), reason="paper source not available")
def test_paper_py_equals_the_tex_table():
    text = TEX.read_text()
    body = text[text.index("Diffusion Forcing Transformer  "):text.index(r"\label{tab:ablations}")]
    parsed = {}
    for line in body.splitlines():
        if "&" not in line or "\\\\" not in line:
            continue
        name, *cells = (c.strip() for c in line.split("\\\\")[0].split("&"))
        name = re.sub(r"\(\$K=4\$\)", "(K=4)", name)
        name = re.sub(r"\(\$N_\\mathrm\{z\}=(\d+)\$\)", r"(N_z=\1)", name)
        parsed[name] = tuple(float(c.replace(r"\o", "")) for c in cells)
    assert parsed == {k: tuple(map(float, v)) for k, v in TAB_ABLATIONS.items()}


def test_sweep_table_and_point_claims(tmp_path):
    nfe = REPO_ROOT / "ablations" / "nfe.yaml"
    spec = load_spec(nfe)
    for row in resolve(spec, "smoke", check=False):
        for seed in row.seeds:
            base = (100.0 if row.config.objective.shortcut else 300.0) + 10 * seed
            m = {"sweep": [{"value": p.value, "fvd": base + 1000.0 / p.value, "fvd_chunks": 4, "fvd_extractor": "f"}
                           for p in row.sweep]}
            atomic_write_json(seed_path(tmp_path, spec, "smoke", row.id, seed),
                              make_record(spec, "smoke", row.at_seed(seed), m, 1.0, seed=seed))
    table, claims_md, _ = build(spec, "smoke", tmp_path)
    assert table.csv_header == ["sampling.steps", "shortcut_forcing_fvd", "shortcut_forcing_fvd_chunks",
                                "diffusion_forcing_fvd", "diffusion_forcing_fvd_chunks"]
    assert table.csv_rows[2] == [4, 355.0, 8, 555.0, 8]  # means over seeds 0, 1; N over both seeds
    assert table.rows[6] == ["64", "121", "8", "321", "8"]
    # shortcut@4 ≈ 355 vs diffusion@64 ≈ 321: ×1.11, interval wholly ≤ 1.25; and 355 < 555 at K = 4
    assert claims_md.count("**reproduced**") == 2, claims_md
    assert "fvd shortcut_forcing@4/diffusion_forcing@64 = ×1.11 [" in claims_md
