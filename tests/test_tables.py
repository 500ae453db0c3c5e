"""Tables and claims from result files only: a golden tiny table cell by cell, missing and stale
rows, the claim rules on hand-made numbers, and the paper's numbers (spec = paper.py = .tex)."""

import csv
import io
import re
import textwrap

import pytest

from dreamer4.config import REPO_ROOT
from dreamer4.experiments.cascade import make_record, result_path
from dreamer4.experiments.spec import Check, load_spec, resolve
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
OURS = {"a": {"train_step_s": 0.5, "fps": 4.0, "fvd": 200.0, "fvd_chunks": 32, "fvd_extractor": "i3d:fp32"},
        "b": {"train_step_s": 0.25, "fps": 40.0, "fvd": 500.0, "fvd_chunks": 32, "fvd_extractor": "i3d:fp32"}}


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(textwrap.dedent(TINY))
    spec = load_spec(path)
    rows = resolve(spec, "smoke")
    root = tmp_path / "results"
    for row in rows:
        if row.id in OURS:  # row c was never measured
            atomic_write_json(result_path(root, spec, "smoke", row.id), make_record(spec, "smoke", row, OURS[row.id], 1.0))
    return path, spec, root


def test_golden_csv_cell_by_cell(tiny):
    path, spec, root = tiny
    table, _ = build(spec, "smoke", root)
    got = list(csv.reader(io.StringIO(to_csv(table))))
    golden = [
        ["id", "model", "train_step_s", "fps", "fvd", "fvd_chunks", "train_step_s_ratio", "fps_ratio", "fvd_ratio",
         "paper_train_step_s", "paper_fps", "paper_fvd", "paper_train_step_s_ratio", "paper_fps_ratio", "paper_fvd_ratio"],
        ["a", "Base & co", 0.5, 4.0, 200.0, 32, 1.0, 1.0, 1.0, 2.0, 1.0, 300, 1.0, 1.0, 1.0],
        ["b", "+ K=4", 0.25, 40.0, 500.0, 32, 0.5, 10.0, 2.5, 2.0, 10.0, 600, 1.0, 10.0, 2.0],
        ["c", "+ N_z x2", "", "", "", "", "", "", "", 3.0, 8.0, 150, 1.5, 8.0, 0.5],
    ]
    assert got[0] == golden[0]
    assert len(got) == len(golden)
    for g_row, e_row in zip(got[1:], golden[1:]):
        assert len(g_row) == len(e_row)
        for g, e in zip(g_row, e_row):
            if isinstance(e, str):
                assert g == e
            else:
                assert float(g) == pytest.approx(e, rel=1e-9)


def test_markdown_and_latex_cells(tiny):
    path, spec, root = tiny
    table, _ = build(spec, "smoke", root)
    md = to_markdown(table)
    assert "| Model | Train step s | FPS | FVD | N | Paper Train step s | Paper FPS | Paper FVD |" in md
    assert "| + K=4 | 0.25 (×0.50) | 40.0 (×10.00) | 500 (×2.50) | 32 | 2.00 (×1.00) | 10.0 (×10.00) | 600 (×2.00) |" in md
    assert "| + N_z x2 | — | — | — | — | 3.00 (×1.50) | 8.0 (×8.00) | 150 (×0.50) |" in md
    assert "no current result (no result: c)" in md and "--rows c" in md
    assert "i3d:fp32" in md and "CPU" in md  # FVD features and hardware lines
    tex = to_latex(table)
    assert r"Base \& co & 0.50 ($\times$1.00)" in tex and r"+ N\_z x2 & --- & ---" in tex
    assert tex_escape("50% of #1_a") == r"50\% of \#1\_a"


def test_stale_results_are_not_shown(tiny, tmp_path):
    path, spec, root = tiny
    edited = tmp_path / "edited.yaml"
    edited.write_text(textwrap.dedent(TINY).replace("sampling.steps: 4}", "sampling.steps: 8}"))
    table, _ = build(load_spec(edited), "smoke", root)
    by_id = {r[0]: r for r in table.csv_rows}
    assert by_id["a"][2] == 0.5 and by_id["b"][2] is None  # b's config changed: its old number is stale
    assert any("config changed" in n for n in table.notes)


def test_write_tables_and_claims_files(tiny):
    path, spec, root = tiny
    paths = write_tables(path, "smoke", root)
    assert sorted(paths) == ["claims", "csv", "md", "tex"]
    claims = paths["claims"].read_text()
    assert "- **reproduced** — fewer steps degrade FVD: fvd b/a = ×2.50 (expect > ×1.10) · paper: ×2.00 (reproduced)" in claims
    assert "- **not evaluated (no result: c)** — more tokens improve FVD" in claims


def test_first_row_missing_means_no_ratios(tiny):
    path, spec, root = tiny
    result_path(root, spec, "smoke", "a").unlink()
    table, _ = build(spec, "smoke", root)
    assert table.csv_rows[1][6:9] == [None, None, None] and table.csv_rows[1][2] == 0.25
    assert any("need the first row" in n for n in table.notes)


# --------------------------------------------------------------------------- claims logic


@pytest.mark.parametrize("expect, ratio, tol, noise, verdict", [
    ("increase", 1.5, 0.1, 0.0, C.REPRODUCED),
    ("increase", 1.05, 0.1, 0.0, C.INCONCLUSIVE),
    ("increase", 0.5, 0.1, 0.0, C.NOT_REPRODUCED),
    ("increase", 1.3, 0.1, 0.4, C.INCONCLUSIVE),  # a real-looking effect inside the measured spread
    ("decrease", 0.5, 0.1, 0.0, C.REPRODUCED),
    ("decrease", 0.95, 0.1, 0.0, C.INCONCLUSIVE),
    ("decrease", 1.2, 0.1, 0.0, C.NOT_REPRODUCED),
    ("no_increase", 1.08, 0.1, 0.0, C.REPRODUCED),
    ("no_increase", 0.5, 0.1, 0.0, C.REPRODUCED),
    ("no_increase", 1.2, 0.1, 0.0, C.NOT_REPRODUCED),
    ("no_increase", 1.2, 0.1, 0.3, C.INCONCLUSIVE),
    ("no_decrease", 0.95, 0.1, 0.0, C.REPRODUCED),
    ("no_decrease", 0.7, 0.1, 0.0, C.NOT_REPRODUCED),
])
def test_decide(expect, ratio, tol, noise, verdict):
    assert C.decide(expect, ratio, tol, noise) == verdict


def test_check_uses_measured_spreads_and_refuses_missing_rows():
    check = Check(metric="fvd", row="b", vs="a", expect="decrease", tolerance=0.05)
    values = {"a": {"fvd": 100.0, "fvd_spread": 30.0}, "b": {"fvd": 80.0, "fvd_spread": 24.0}}
    r = C.evaluate_check(check, values)
    assert r.ratio == pytest.approx(0.8) and r.noise == pytest.approx((0.3**2 + 0.3**2) ** 0.5)
    assert r.verdict == C.INCONCLUSIVE
    assert C.evaluate_check(check, {"a": {"fvd": 100.0}, "b": {"fvd": 80.0}}).verdict == C.REPRODUCED
    missing = C.evaluate_check(check, {"a": {"fvd": 100.0}})
    assert missing.verdict == C.NOT_EVALUATED and missing.ratio is None


def test_claim_verdict_combines_checks_and_reports_the_spread(tiny):
    path, spec, root = tiny
    claim = spec.claims[0]
    ok = C.CheckResult(claim.checks[0], C.REPRODUCED, 2.0)
    unsure = C.CheckResult(claim.checks[0], C.INCONCLUSIVE, 1.05, noise=0.2)
    bad = C.CheckResult(claim.checks[0], C.NOT_REPRODUCED, 0.5)
    assert C.ClaimResult(claim, (ok, ok)).verdict == C.REPRODUCED
    assert C.ClaimResult(claim, (ok, unsure)).verdict == C.INCONCLUSIVE
    assert C.verdict_text(C.ClaimResult(claim, (ok, unsure))) == "inconclusive (within noise: spread ±20%)"
    assert C.ClaimResult(claim, (unsure, bad)).verdict == C.NOT_REPRODUCED


def test_every_cascade_claim_holds_on_the_papers_numbers():
    spec = load_spec(CASCADE)
    assert {c.id for c in spec.claims} >= {"fewer_steps_degrade", "shortcut_recovers", "x_loss", "ramp", "alt_lengths",
                                           "temporal_every", "gqa", "time_factorized", "spatial_tokens"}
    results = C.evaluate_claims(spec, C.values_from_paper(spec))
    assert {r.claim.id: r.verdict for r in results} == {c.id: C.REPRODUCED for c in spec.claims}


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
        base = 100.0 if row.config.objective.shortcut else 300.0
        m = {"sweep": [{"value": p.value, "fvd": base + 1000.0 / p.value, "fvd_chunks": 4, "fvd_extractor": "f"}
                       for p in row.sweep]}
        atomic_write_json(result_path(tmp_path, spec, "smoke", row.id), make_record(spec, "smoke", row, m, 1.0))
    table, claims_md = build(spec, "smoke", tmp_path)
    assert table.csv_header == ["sampling.steps", "shortcut_forcing_fvd", "shortcut_forcing_fvd_chunks",
                                "diffusion_forcing_fvd", "diffusion_forcing_fvd_chunks"]
    assert table.csv_rows[2] == [4, 350.0, 4, 550.0, 4]
    assert table.rows[6] == ["64", "116", "4", "316", "4"]
    # shortcut@4 = 350 vs diffusion@64 = 315.6: ratio 1.11 ≤ 1.25; and 350 < 550 at K = 4
    assert claims_md.count("**reproduced**") == 2
    assert "fvd shortcut_forcing@4/diffusion_forcing@64 = ×1.11" in claims_md
