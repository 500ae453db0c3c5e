"""docs/departures.{yaml,md}: the shipped data is valid and the committed page is its rendering."""

import copy

import pytest

from dreamer4.config import REPO_ROOT, Config
from dreamer4.report import departures as dep


@pytest.fixture(scope="module")
def data():
    return dep.load(REPO_ROOT / dep.DATA)


def _entry(**changes):
    entry = {"id": "x", "what": "w", "paper": "p", "ours": "o", "switch": "sampling.context_signal"}
    entry.update(changes)
    return {"departures": [entry]}


def test_shipped_data_has_no_problems(data):
    assert dep.check(data) == []
    assert len(dep.entries(data)) >= 10


def test_committed_page_is_the_rendering(data):
    page = (REPO_ROOT / dep.PAGE).read_text()
    assert page == dep.render(data), "docs/departures.md is stale: run `make departures`"


def test_main_check_passes_on_the_shipped_files():
    assert dep.main(["--check"]) == 0


def test_unknown_switch_key_is_reported(tmp_path):
    problems = dep.check(_entry(switch=["sampling.context_signal", "sampling.context_signall"]), root=tmp_path)
    assert problems == ["x: switch 'sampling.context_signall' is not a config field of dreamer4/config.py"]
    # A section is not a leaf.
    assert dep.check(_entry(switch="sampling"), root=tmp_path) == [
        "x: switch 'sampling' is not a config field of dreamer4/config.py"]


def test_missing_evidence_file_is_reported(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "here.md").write_text("A/B\n")
    ok = {"file": "results/here.md", "note": "n"}
    assert dep.check(_entry(evidence=[ok]), root=tmp_path) == []
    problems = dep.check(_entry(evidence=[ok, {"file": "results/gone.md", "note": "n"}]), root=tmp_path)
    assert problems == ["x: evidence file 'results/gone.md' does not exist"]
    outside = dep.check(_entry(evidence=[{"file": "README.md", "note": "n"}]), root=tmp_path)
    assert outside == ["x: evidence file 'README.md' must be a relative path under results/ or docs/"]


def test_ids_and_fields_are_checked(tmp_path):
    two = _entry()
    two["departures"].append(copy.deepcopy(two["departures"][0]))
    assert dep.check(two, root=tmp_path) == ["x: duplicate id 'x'"]
    missing = _entry()
    del missing["departures"][0]["paper"]
    missing["departures"][0]["default"] = 0.9
    assert dep.check(missing, root=tmp_path) == [
        "x: missing field 'paper'", "x: unknown field(s) ['default']; valid: id, what, paper, ours, switch, evidence"]


def test_defaults_come_from_the_config():
    cfg = Config()
    cfg.sampling.context_signal = 0.75
    page = dep.render(_entry(switch=["sampling.context_signal", "tokenizer.pad"]), cfg=cfg)
    assert "`sampling.context_signal` = `0.75`<br>`tokenizer.pad` = `[0, 0]`" in page
    assert "| `x` | w | p | o |" in page
    assert "| — |" in dep.render(_entry(switch=None), cfg=cfg)  # no switch, no evidence
