"""results/scorecard.md is generated from result files only: missing experiments name their command,
measured claims carry verdict, interval, seeds and provenance."""

import textwrap

from dreamer4.report import scorecard


def test_empty_results_name_the_commands(tmp_path):
    text = scorecard.render("smoke", tmp_path)
    assert "No current results: run `make table-ablations PROFILE=smoke`." in text
    assert "No results: run `make table-actgen PROFILE=smoke`." in text
    assert "No results: run `make table-diamond PROFILE=smoke`." in text


def test_measured_claims_show_verdict_interval_and_provenance(tmp_path, monkeypatch):
    from test_tables import OURS, TINY, _write

    from dreamer4.experiments.resolve import resolve
    from dreamer4.experiments.spec import load_spec

    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(textwrap.dedent(TINY))
    spec = load_spec(spec_path)
    _write(tmp_path / "results", spec, resolve(spec, "smoke"), OURS)
    monkeypatch.setattr(scorecard, "CASCADE_SPECS", ((str(spec_path), "make tiny"),))
    text = scorecard.render("smoke", tmp_path / "results")
    assert "| fewer steps degrade FVD | **reproduced** | fvd b/a = ×2.52 [" in text
    assert "Welch t, S = 2" in text and "Seeds per row: 2 (0, 1); FVD N per seed: 32" in text
    assert "| more tokens improve FVD | **not evaluated (no result: c)** |" in text
    assert "fp32" in text or "bf16" in text  # the resolved precision of the records
    assert scorecard.main(["--profile", "smoke", "--results", str(tmp_path / "results"), "--check"]) == 1
    assert scorecard.main(["--profile", "smoke", "--results", str(tmp_path / "results")]) == 0
    assert scorecard.main(["--profile", "smoke", "--results", str(tmp_path / "results"), "--check"]) == 0
