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


def test_actgen_verdicts_are_read_from_the_claims_file(tmp_path):
    """The actgen section shows the verdicts and intervals `dreamer4 actgen table` wrote (claims.csv),
    never recomputed: an edited file shows through; a missing or out-of-date one is not scored."""
    import csv

    from test_figures import write_actgen

    from dreamer4.experiments.actgen_report import write_tables

    results = tmp_path / "results"
    write_actgen(results)  # synthetic smoke records, current for the spec
    paths = write_tables("smoke", results_root=results)
    text = scorecard.render("smoke", results)
    assert "N = windows per panel: amount 8, extrapolation 4" in text and "one training seed" in text
    assert "| amount: action labels improve PSNR (all vs no actions) | **reproduced** | gain psnr actions_all = +" in text
    assert "(95%, paired bootstrap over 8 windows; expect > 0 dB) |" in text
    assert "10 h of actions recover more than half of the all-action PSNR gain | **" in text and "· paper 53% |" in text

    rows = list(csv.DictReader(paths["claims_csv"].open()))
    rows[0].update(verdict="contradicted", value="-0.5", low="-0.75", high="-0.25")
    rows[4].update(verdict="not evaluated", value="", low="", high="", reason="gap inconclusive: rel undefined")
    with paths["claims_csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    text = scorecard.render("smoke", results)
    assert "| **contradicted** | gain psnr actions_all = -0.5 dB [-0.75 dB, -0.25 dB] (95%" in text
    assert "| **not evaluated (gap inconclusive: rel undefined)** | expect > 50% · paper 53% |" in text

    rows[0]["spec_version"] = "1"  # written under another rule set
    with paths["claims_csv"].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    assert "Claims not rendered for the current results" in scorecard.render("smoke", results)
    paths["claims_csv"].unlink()
    assert "Claims not rendered for the current results" in scorecard.render("smoke", results)
    # a row without a current result: scored only once the table has marked its claims "not evaluated"
    (results / "actgen" / "smoke" / "actions_10h.json").unlink()
    write_tables("smoke", results_root=results)
    text = scorecard.render("smoke", results)
    assert "Rows without a current result (actions_10h: no result)" in text
    assert "| **not evaluated (no current result: actions_10h)** |" in text
    assert "action labels improve PSNR (all vs no actions) | **reproduced** |" in text
    (results / "actgen" / "smoke" / "actions_all.json").unlink()  # the claims file now decides claims without it
    assert "Claims not rendered for the current results" in scorecard.render("smoke", results)
    for rid in ("actions_0h", "actions_100h", "actions_1000h", "overworld_only"):
        (results / "actgen" / "smoke" / f"{rid}.json").unlink()
    assert "Not current (no result): run `make table-actgen PROFILE=smoke`" in scorecard.render("smoke", results)


def test_provenance_names_every_seed_files_commit(tmp_path):
    """A diamond row file carries its first seed's provenance only; the scorecard reads each seed file, so
    seeds run at other commits show (this read "?" while it looked for cascade records' `code_version`)."""
    from dreamer4.io import atomic_write_json

    def prov(commit, dirty=False):
        return {"provenance": {"git_commit": commit, "git_dirty": dirty, "machine": {"cpu": "CPU X"},
                               "precision": {"resolved": "fp32"}}}

    row = {"seeds": [0, 1, 2], **prov("a" * 40)}
    atomic_write_json(tmp_path / "seed0.json", prov("a" * 40))
    atomic_write_json(tmp_path / "seed1.json", prov("b" * 40, dirty=True))
    records = scorecard.seed_records(tmp_path, row)  # seed 2's file is missing: skipped
    assert scorecard._provenance(records) == "aaaaaaaaaa, bbbbbbbbbb+dirty · CPU X · fp32"
    assert scorecard.seed_records(tmp_path / "none", row) == [row]
    cascade = {"code_version": {"git_commit": "c" * 40, "git_dirty": False}, "provenance": prov("d" * 40)["provenance"]}
    assert scorecard._provenance([cascade]).startswith("cccccccccc ·")
