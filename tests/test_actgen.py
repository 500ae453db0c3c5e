"""Action generalization (fig:actgen): spec resolution, label counts, normalisation and the
"not resolved" rule on hand-made numbers, and the whole experiment at the smoke profile."""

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
from dreamer4.experiments.actgen_report import NOT_RESOLVED, build_table, normalise, relative_scores, resolved, write_tables
from dreamer4.experiments.resolve import config_diff
from dreamer4.experiments.spec import SpecError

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
    if profile == "small":
        assert tok.train.steps == 1800 and rows[0].config.train.steps == 450  # step budgets, never the clock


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
    (lambda d: d["panels"][0].update(zero="actions_10h"), "must have no labels"),
    (lambda d: d["panels"][1].update(full="overworld_only"), "must label every episode"),
    (lambda d: d["panels"][1].update(rows=["nope"]), "unknown row 'nope'"),
    (lambda d: d["panels"][1].update(eval_domains=["end"]), "eval_domains"),
    (lambda d: d["tokenizer"]["profiles"]["small"].update({"tokenizer.patch": 4}), "only train.* keys"),
    (lambda d: d["protocol"].update(windows=0), "windows must be an integer"),
    (lambda d: d["protocol"]["profiles"].update(laptop={"windows": 2}), "unknown profile 'laptop'"),
    (lambda d: d["rows"][0]["paper"].pop("hours"), "missing required key 'hours'"),
])
def test_spec_is_strict(tmp_path, edit, message):
    path = _write_spec(tmp_path, edit)
    with pytest.raises(SpecError, match=re.escape(message)):
        resolve_actgen(load_actgen_spec(path), "smoke", check=False)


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


def test_normalise_and_resolution_rule():
    assert normalise(15.0, 10.0, 20.0) == 0.5
    assert normalise(10.0, 10.0, 20.0) == 0.0 and normalise(20.0, 10.0, 20.0) == 1.0
    assert normalise(22.0, 10.0, 20.0) == pytest.approx(1.2)  # above the all-action model is allowed
    assert resolved(1.0, 0.4, 2.0) and not resolved(1.0, 0.6, 2.0)
    assert not resolved(0.0, 0.0, 2.0) and not resolved(-1.0, 0.0, 2.0)  # all actions no better: never resolved
    assert resolved(1e-6, 0.0, 2.0)  # noiseless and positive


def test_relative_scores_paired_exact():
    """Per-window noise shared by every model cancels in the paired bootstrap: the gap is exactly
    2 dB in every resample, so its SE is 0 and the 25% row is 25% with a zero-width interval."""
    base = np.random.default_rng(0).normal(20.0, 5.0, 64)
    r = relative_scores({"zero": base, "mid": base + 0.5, "full": base + 2.0, "over": base + 3.0},
                        "zero", "full", resamples=500, sigma=2.0)
    assert r["resolved"] and r["gap"] == pytest.approx(2.0) and r["gap_se"] == pytest.approx(0.0, abs=1e-9)
    assert r["rows"]["mid"]["rel"] == pytest.approx(0.25)
    assert r["rows"]["mid"]["rel_low"] == pytest.approx(0.25) and r["rows"]["mid"]["rel_high"] == pytest.approx(0.25)
    assert r["rows"]["over"]["rel"] == pytest.approx(1.5)
    assert r["rows"]["zero"]["rel"] == 0.0 and r["rows"]["full"]["rel"] == 1.0


def test_relative_scores_not_resolved_within_noise():
    rng = np.random.default_rng(1)
    N = 64
    zero = rng.normal(20.0, 1.0, N)
    full = zero + rng.normal(0.02, 1.0, N)  # a true gap of 0.02 dB under ~0.125 dB of noise
    mid = zero + rng.normal(0.01, 1.0, N)
    r = relative_scores({"zero": zero, "mid": mid, "full": full}, "zero", "full", resamples=2000, sigma=2.0)
    assert not r["resolved"]
    assert r["rows"]["mid"]["rel"] is None and r["rows"]["mid"]["mean"] == pytest.approx(mid.mean())
    d = full - zero  # the bootstrap SE of a mean is std / sqrt(N)
    assert r["gap_se"] == pytest.approx(d.std() / np.sqrt(N), rel=0.1)
    # The same noise with a real gap is resolved, and the interval covers the truth.
    r = relative_scores({"zero": zero, "mid": zero + 1.0 + rng.normal(0, 0.1, N), "full": zero + 2.0 + rng.normal(0, 0.1, N)},
                        "zero", "full", resamples=2000, sigma=2.0)
    assert r["resolved"] and r["rows"]["mid"]["rel_low"] < 0.5 < r["rows"]["mid"]["rel_high"]
    with pytest.raises(ValueError, match="per-window values"):
        relative_scores({"zero": zero, "full": full[:10]}, "zero", "full", resamples=10, sigma=2.0)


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
    the references tie within noise → "not resolved at this scale", never a percentage."""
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
    assert ow["PSNR rel."] == NOT_RESOLVED and ow["SSIM rel."] == NOT_RESOLVED and ow["Paper SSIM rel."] == "80%"
    assert "overworld only" in ow["Actions (ours)"]
    csv = {(r[0], r[1]): dict(zip(table.csv_header, r)) for r in table.csv_rows}
    assert csv[("amount", "actions_all")]["psnr_gap"] == pytest.approx(gap)
    assert csv[("extrapolation", "overworld_only")]["psnr_resolved"] is False
    assert csv[("extrapolation", "overworld_only")]["psnr_rel"] is None
    assert any(NOT_RESOLVED in n and "nether" in n for n in table.notes)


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
    for name in ("No actions (0 h)", "Overworld actions only", "Paper PSNR rel."):
        assert name in md
    header = out["csv"].read_text().splitlines()[0]
    assert header.startswith("panel,id,model") and "psnr_gap_se" in header
    assert out["tex"].read_text().startswith("% actgen") and "\\begin{tabular}" in out["tex"].read_text()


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
    assert current(records[0], row, spec, {**protocol, "bootstrap": 5, "sigma": 3.0}) is None
    assert "protocol changed" in current(records[0], row, spec, {**protocol, "windows": 5})
    assert "config changed" in current(records[0], resolve_actgen(spec, "smoke", ["seed=1"], check=False)[0],
                                       spec, protocol)
