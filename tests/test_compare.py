"""`dreamer4 compare A B` (`dreamer4.experiments.compare`, rendered by `dreamer4.report.compare`) on smoke
bundles: the committed smoke model against itself (every difference exactly 0, no detectable difference)
and against an untrained one (its PSNR / FVD gaps detected, in the right direction), run folders with the
tokenizer found beside them, the statistics on hand-made numbers, and the CLI's outputs. FVD/KVD use a
cheap stand-in feature extractor (I3D costs ~3 s a clip here; the quality gate's tests run the real one)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dreamer4.cli import main
from dreamer4.config_load import dump_yaml, load_config
from dreamer4.experiments import compare as CMP
from dreamer4.experiments import quality as Q
from dreamer4.report.compare import render
from dreamer4.train.checkpoint import save_checkpoint
from dreamer4.world_model import export_world_model
from fakes import PooledFeatures

PROFILE = "smoke"
FAST = dict(windows=4, fps_repeats=2, fps_frames=2)


def _untrained_runs(root):
    """Untrained smoke tokenizer + dynamics run folders laid out as the cascade lays them out."""
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.tokenizer import Tokenizer

    cfg = load_config(PROFILE)
    torch.manual_seed(0)
    tok, dyn = root / "tokenizer-untrained", root / "row" / "dynamics"
    for run, model in ((tok, Tokenizer(cfg.tokenizer)), (dyn, DynamicsModel.from_config(cfg))):
        save_checkpoint(run / "checkpoints" / "last.pt", step=0, model=model)
        (run / "config.yaml").write_text(dump_yaml(cfg))
    return tok, dyn


@pytest.fixture(scope="module")
def untrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("untrained")
    tok, dyn = _untrained_runs(root)
    export_world_model(tok, dyn, root / "bundle")
    return {"root": root, "bundle": root / "bundle", "tok": tok, "dyn": dyn}


@pytest.fixture(scope="module")
def trained_vs_untrained(untrained, tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    return CMP.compare(str(Q.bundle_dir(PROFILE)), str(untrained["bundle"]), PROFILE, extractor=PooledFeatures(),
                       out=out, log=lambda s: None, **FAST)


def test_a_model_against_itself_differs_by_exactly_zero(tmp_path):
    rec = CMP.compare("golden", str(Q.bundle_dir(PROFILE)), PROFILE, extractor=PooledFeatures(), out=tmp_path,
                      log=lambda s: None, **FAST)
    for m in ("psnr", "ssim", "fvd", "kvd"):
        e = rec["metrics"][m]
        assert e["diff"] == 0.0 and e["ci95"] == [0.0, 0.0] and e["verdict"] == "no detectable difference at this N"
    assert rec["metrics"]["fps"]["ci95"][0] < rec["metrics"]["fps"]["ci95"][1]
    assert rec["protocol"]["windows"] == 4 and len(rec["protocol"]["window_ids"]) == 4


def test_trained_vs_untrained_detects_the_gap(trained_vs_untrained):
    m = trained_vs_untrained["metrics"]
    assert m["psnr"]["verdict"] == "A better" and m["psnr"]["ci95"][0] > 0, m["psnr"]
    assert m["fvd"]["diff"] < 0 and m["fvd"]["a"] < m["fvd"]["b"]
    assert len(m["psnr"]["by_step"]) == Q.HORIZON and all("verdict" in s for s in m["ssim"]["by_step"])
    assert m["psnr"]["a"] == pytest.approx(np.mean([s["a"] for s in m["psnr"]["by_step"]]))


def test_outputs_are_written_and_render_from_the_json_alone(trained_vs_untrained):
    out = Path(trained_vs_untrained["out"])
    saved, md = json.loads((out / "compare.json").read_text()), (out / "compare.md").read_text()
    assert render(saved) == md
    for text in ("| PSNR (dB), mean over windows and steps |", "| FVD (I3D) |", "| KVD (I3D) |",
                 "FPS, normalized", "A better", "95% interval", "N = 4"):
        assert text in md, text
    assert saved["a"]["kind"] == "bundle" and "git_commit" in saved["provenance"]


def test_run_folders_find_their_tokenizer(untrained, tmp_path):
    rec = CMP.compare(str(untrained["root"] / "row"), str(untrained["bundle"]), PROFILE, extractor=PooledFeatures(),
                      fps=False, out=tmp_path, log=lambda s: None, windows=2)
    assert rec["a"]["kind"] == "runs" and rec["a"]["tokenizer_run"] == str(untrained["tok"].resolve())
    assert rec["metrics"]["psnr"]["diff"] == 0.0  # the bundle was exported from these very runs
    assert "fps" not in rec["metrics"]
    shutil.copytree(untrained["tok"], untrained["root"] / "tokenizer-copy")  # now two candidates
    try:
        with pytest.raises(Exception, match="2 tokenizer runs"):
            CMP.resolve_model(str(untrained["dyn"]), PROFILE)
        wm, ident = CMP.resolve_model(str(untrained["dyn"]), PROFILE, tokenizer=str(untrained["tok"]))
        assert ident["tokenizer_run"] == str(untrained["tok"].resolve())
    finally:
        shutil.rmtree(untrained["root"] / "tokenizer-copy")


def test_statistics_on_hand_made_numbers():
    rng = np.random.default_rng(0)
    a, b = np.arange(10.0), np.arange(10.0) - 1.0  # a − b = 1 everywhere: the interval is [1, 1]
    e = CMP.paired_mean(a, b, rng)
    assert e["diff"] == 1.0 and e["ci95"] == [1.0, 1.0]
    assert CMP.verdict("psnr", e["ci95"]) == "A better" and CMP.verdict("fvd", e["ci95"]) == "A worse"
    assert CMP.verdict("fps", [1.1, 1.3], null=1.0) == "A better"
    assert CMP.verdict("kvd", [-0.1, 0.2]) == "no detectable difference at this N"
    noisy = CMP.paired_mean(rng.normal(size=200), rng.normal(size=200), rng)
    assert noisy["ci95"][0] < 0 < noisy["ci95"][1]


def test_cli_prints_markdown_and_errors_are_one_line(untrained, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(Q, "make_extractor", lambda prot: PooledFeatures())
    assert main(["compare", "golden", str(untrained["bundle"]), "--profile", PROFILE, "--windows", "2",
                 "--no-fps", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# `dreamer4 compare` — A vs B (smoke profile)") and (tmp_path / "o" / "compare.json").is_file()
    bad = tmp_path / "bad"
    shutil.copytree(untrained["bundle"], bad)
    (bad / "dynamics.pt").write_bytes(b"junk")
    assert main(["compare", "golden", str(bad), "--profile", PROFILE, "--no-fps"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dreamer4: checkpoint error: ") and "dynamics.pt" in err[0]
    assert main(["compare", "golden", str(tmp_path / "nowhere"), "--profile", PROFILE]) == 2
    assert "no model at" in capsys.readouterr().err
