"""Tokenizer training end to end at the smoke profile: CLI, run folder, exact resume after a
crash, latent cache (`dreamer4 encode`) = full causal pass."""

import json

import numpy as np
import pytest
import torch
import yaml

import dreamer4.train.loop as loop
from dreamer4.cli import main
from dreamer4.config_load import load_config
from dreamer4.data.episodes import Episode, write_dataset
from dreamer4.train.logging import read_metrics
from dreamer4.train.tokenizer import train_tokenizer


def synthetic_episode(i: int, length: int = 12) -> Episode:
    """A coloured square drifting over a gradient: smooth, learnable, and different per episode."""
    n = length + 1
    yy, xx = np.mgrid[:64, :64]
    image = np.empty((n, 64, 64, 3), np.uint8)
    for t in range(n):
        frame = np.stack([xx * 4, yy * 4, np.full_like(xx, 40 * (i % 6))], -1)
        r, c = (5 * t + 7 * i) % 48, (3 * t + 11 * i) % 48
        frame[r:r + 16, c:c + 16] = (255, 60 * (i % 4), 30)
        image[t] = frame.clip(0, 255)
    return Episode(image=image, action=np.zeros(n, np.int64), reward=np.zeros(n, np.float32),
                   done=np.arange(n) == length, discount=np.ones(n, np.float32), events=np.zeros((n, 0), bool),
                   achievements=np.zeros((n, 0), np.int32), inventory=np.zeros((n, 0), np.int32),
                   event_names=(), inventory_names=(), domain="overworld", seed=i)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("tokdata") / "ds"
    write_dataset(root, [synthetic_episode(i) for i in range(6)], ["holdout"] + ["train"] * 5,
                  identity={"synthetic": "tokenizer-tests"})
    return root


OVERRIDES = ["train.steps=6", "train.ckpt_every=2", "train.eval_every=2", "train.log_every=1",
             "tokenizer.lpips_weight=0.2", "tokenizer.lpips_backbone=random", "tokenizer.mask_prob_max=0.9"]


def _curve(run_dir, kind="train", keys=("loss", "mse", "lpips", "grad_norm", "lr")):
    return [(r["step"], *[r[k] for k in keys]) for r in read_metrics(run_dir / "metrics.jsonl", kind)]


def test_cli_trains_and_writes_a_self_describing_run(data_dir, tmp_path):
    run = tmp_path / "run"
    assert main(["train", "tokenizer", "--profile", "smoke", "--data", str(data_dir), "--run-dir", str(run),
                 *OVERRIDES]) == 0
    assert (run / "config.yaml").is_file() and (run / "checkpoints" / "last.pt").is_file()
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["profile"] == "smoke" and cfg["train"]["steps"] == 6
    res = json.loads((run / "results.json").read_text())
    assert {"config", "config_hash", "provenance", "final", "curve", "params"} <= set(res)
    assert res["provenance"]["lpips_backbone"] == "random"
    assert res["steps"] == 6 and res["stopped_by"] == "steps"
    assert 0 < res["final"]["psnr"] < 100 and 0 <= res["final"]["ssim"] <= 1
    assert [e["step"] for e in res["curve"]] == [2, 4, 6]
    train = read_metrics(run / "metrics.jsonl", "train")
    assert [r["step"] for r in train] == list(range(1, 7))
    assert all(np.isfinite(r["loss"]) and r["tokens_per_s"] > 0 for r in train)


class Crash(Exception):
    pass


def test_resume_after_crash_matches_uninterrupted_run(data_dir, tmp_path, monkeypatch):
    cfg = load_config("smoke", overrides=OVERRIDES)
    full, broken = tmp_path / "full", tmp_path / "broken"
    train_tokenizer(cfg, run_dir=full, data_dir=data_dir)

    real_save = loop.save_checkpoint

    def save_then_die(path, *, step, **kw):
        if step == 4:  # killed after step 4 was trained, logged and evaluated, before its checkpoint
            raise Crash
        return real_save(path, step=step, **kw)

    monkeypatch.setattr(loop, "save_checkpoint", save_then_die)
    with pytest.raises(Crash):
        train_tokenizer(cfg, run_dir=broken, data_dir=data_dir)
    assert [r["step"] for r in read_metrics(broken / "metrics.jsonl", "train")] == [1, 2, 3, 4]
    assert torch.load(broken / "checkpoints" / "last.pt", weights_only=True)["step"] == 2
    monkeypatch.setattr(loop, "save_checkpoint", real_save)

    train_tokenizer(cfg, run_dir=broken, data_dir=data_dir)  # resumes at step 2
    assert _curve(broken) == _curve(full)  # exact equality, not approximate
    assert _curve(broken, "eval", ("psnr", "ssim")) == _curve(full, "eval", ("psnr", "ssim"))
    a = torch.load(full / "checkpoints" / "last.pt", weights_only=True)
    b = torch.load(broken / "checkpoints" / "last.pt", weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert torch.equal(a["extra"]["loss_norm"]["mean_sq"], b["extra"]["loss_norm"]["mean_sq"])


def test_resume_refuses_a_different_config(data_dir, tmp_path):
    run = tmp_path / "run"
    train_tokenizer(load_config("smoke", overrides=OVERRIDES[:1] + ["train.steps=2"]), run_dir=run, data_dir=data_dir)
    with pytest.raises(RuntimeError, match="different config"):
        train_tokenizer(load_config("smoke", overrides=["train.steps=2", "optim.lr=0.01"]), run_dir=run,
                        data_dir=data_dir)


def test_encode_caches_causal_latents(data_dir, tmp_path):
    from dreamer4.data.episodes import Dataset
    from dreamer4.train.dynamics import latent_file
    from dreamer4.train.encode import encode_frames, load_tokenizer

    run, out = tmp_path / "run", tmp_path / "latents"
    cfg = load_config("smoke", overrides=["train.steps=2"])
    train_tokenizer(cfg, run_dir=run, data_dir=data_dir)
    assert main(["encode", "--profile", "smoke", "--run-dir", str(run), "--data", str(data_dir),
                 "--out", str(out), "train.steps=2"]) == 0
    ds = Dataset.open(data_dir)
    tok, info = load_tokenizer(run)
    for ep in ds.episodes:
        z = np.load(latent_file(out, ep.file))
        assert z.shape == (ep.frames, 8, 8) and z.dtype == np.float32
    frames = torch.from_numpy(ds.read(ds.episodes[0]).image)
    with torch.no_grad():
        full = tok.encode(frames[None])[0].numpy()  # one full pass (13 frames > context 4)
    np.testing.assert_allclose(np.load(latent_file(out, ds.episodes[0].file)), full, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(encode_frames(tok, frames, chunk=5), full, rtol=1e-4, atol=1e-5)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["tokenizer"]["config_hash"] == info["config_hash"] and len(manifest["episodes"]) == 6


def test_encode_cache_survives_a_moved_run_folder(data_dir, tmp_path, capsys):
    """The cache is keyed by what the tokenizer is (config hash, step, checkpoint sha256), not where its
    folder lives; a retrained tokenizer (another checkpoint) re-encodes everything."""
    import shutil

    from dreamer4.train.encode import encode_dataset

    cfg = load_config("smoke", overrides=["train.steps=2"])
    run, out = tmp_path / "run", tmp_path / "latents"
    train_tokenizer(cfg, run_dir=run, data_dir=data_dir)
    encode_dataset(cfg, run_dir=run, data_dir=data_dir, out=out)
    shutil.move(run, tmp_path / "moved")
    capsys.readouterr()
    encode_dataset(cfg, run_dir=tmp_path / "moved", data_dir=data_dir, out=out)
    assert "encode: 0 new frames" in capsys.readouterr().out
    other = load_config("smoke", overrides=["train.steps=3"])
    train_tokenizer(other, run_dir=tmp_path / "other", data_dir=data_dir)
    encode_dataset(other, run_dir=tmp_path / "other", data_dir=data_dir, out=out)
    assert "encode: 0 new frames" not in capsys.readouterr().out
