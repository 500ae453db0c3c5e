"""`dreamer4 eval dynamics` (dreamer4.experiments.rollouts): the no-blow-up rule on hand-made curves,
and the whole evaluation on a smoke tokenizer + dynamics pair trained on a synthetic dataset."""

import json

import numpy as np
import pytest

from dreamer4.config_load import load_config
from dreamer4.experiments.rollouts import PLATEAU_FACTOR, UNRELATED_FACTOR, bounded_error


def test_bounded_error_rules():
    unrelated = np.full(16, 0.05)
    plateau = np.minimum(np.arange(16) * 0.01, 0.04)
    assert bounded_error(plateau, unrelated)["bounded"]
    growing = np.linspace(0.001, 0.06, 16)  # under the unrelated level ×1.25 but still climbing
    r = bounded_error(growing, unrelated)
    assert r["mse_last_quarter"] > PLATEAU_FACTOR * r["mse_second_quarter"] and not r["bounded"]
    drift = np.full(16, UNRELATED_FACTOR * 0.05 + 0.01)  # flat, but worse than any real frame
    assert not bounded_error(drift, unrelated)["bounded"]
    nan = plateau.copy()
    nan[3] = np.nan
    assert not bounded_error(nan, unrelated)["finite"] and not bounded_error(nan, unrelated)["bounded"]
    r = bounded_error(plateau, unrelated)
    assert r["frames"] == 16 and r["mse_last_quarter"] == pytest.approx(0.04)
    assert r["mse_second_quarter"] == pytest.approx(np.mean(plateau[4:8]))


def test_strip_puts_recorded_above_generated_with_a_blank_under_the_context_frame():
    import io

    from PIL import Image

    from dreamer4.experiments.rollouts import STRIP_SCALE, strip_png
    rec = np.zeros((2, 3, 4, 5, 3), np.uint8)  # 2 windows, context frame + 2 recorded frames, 4×5 pixels
    rec[1, 2] = 7
    gen = np.full((2, 2, 4, 5, 3), 9, np.uint8)
    img = np.asarray(Image.open(io.BytesIO(strip_png(rec, gen))))[::STRIP_SCALE, ::STRIP_SCALE]
    assert img.shape == (2 * 2 * 4, 3 * 5, 3)
    assert (img[8:12, 10:15] == 7).all()  # window 1, recorded row, third cell
    assert (img[12:16, :5] == 255).all() and (img[12:16, 5:] == 9).all()  # its generated row
    assert (img[:4] == 0).all()


def test_a_collapse_to_the_mean_image_is_not_bounded():
    """A blur to the data's mean frame has a low, flat MSE — the collapse criterion catches it."""
    from dreamer4.experiments.rollouts import COLLAPSE_FACTOR, frame_statistics

    rng = np.random.default_rng(0)
    recorded = rng.integers(0, 256, (8, 4, 16, 16, 3)).astype(np.uint8)  # (windows, frames, H, W, 3)
    mean_image = np.broadcast_to(recorded.mean(axis=(0, 1), keepdims=True), recorded.shape).round().astype(np.uint8)
    flat = np.full(16, 0.03)  # well under an unrelated frame's error, not growing: passes the MSE rules
    unrelated = np.full(16, 0.05)
    ok = bounded_error(flat, unrelated, {"generated": frame_statistics(recorded), "recorded": frame_statistics(recorded)})
    assert ok["bounded"] and not ok["collapsed"] and ok["frame_statistics"]["ratio"]["variance"] == pytest.approx(1.0)
    bad = bounded_error(flat, unrelated, {"generated": frame_statistics(mean_image),
                                          "recorded": frame_statistics(recorded)})
    assert bad["collapsed"] and not bad["bounded"]
    assert min(bad["frame_statistics"]["ratio"].values()) < COLLAPSE_FACTOR
    # hand check of the statistics: a 2×2 frame [[0, 255], [255, 0]] in every channel
    checker = np.array([[0, 255], [255, 0]], np.uint8)[None, :, :, None].repeat(3, axis=3)
    st = frame_statistics(checker)
    assert st["variance"] == pytest.approx(0.25) and st["high_freq"] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """Synthetic 64×64 episodes → 4-step smoke tokenizer → latent cache → 4-step smoke dynamics."""
    from dreamer4.data.episodes import Episode, write_dataset
    from dreamer4.train.dynamics import train_dynamics
    from dreamer4.train.encode import encode_dataset
    from dreamer4.train.tokenizer import train_tokenizer

    root = tmp_path_factory.mktemp("rollouts")
    rng = np.random.default_rng(0)
    eps, splits = [], []
    for i in range(4):
        n = 24
        base = rng.integers(0, 256, (1, 64, 64, 3))
        image = np.clip(base + np.arange(n)[:, None, None, None] * 3, 0, 255).astype(np.uint8)  # slow fade
        eps.append(Episode(image=image, action=np.arange(n) % 17, reward=np.zeros(n, np.float32),
                           done=np.arange(n) == n - 1, discount=np.ones(n, np.float32),
                           events=np.zeros((n, 1), bool), achievements=np.zeros((n, 1), np.int32),
                           inventory=np.zeros((n, 0), np.int32), event_names=("collect_wood",),
                           inventory_names=(), domain="overworld", seed=i))
        splits.append("holdout" if i == 3 else "train")
    write_dataset(root / "data", eps, splits, identity={"synthetic": True})
    cfg = load_config("smoke", overrides=["train.steps=4", "train.ckpt_every=2", "train.eval_every=2",
                                          "optim.warmup_steps=1"])
    train_tokenizer(cfg, root / "tokenizer", root / "data")
    encode_dataset(cfg, root / "tokenizer", root / "data", root / "latents")
    train_dynamics(cfg, root / "dynamics", root / "latents", root / "data")
    dirs = dict(tokenizer_dir=root / "tokenizer", dynamics_dir=root / "dynamics", latents_dir=root / "latents",
                data_dir=root / "data")
    proto = dict(windows=3, context=2, horizon=3, long_windows=2, long_frames=8, batch=2)
    return cfg, root, dirs, proto


def test_evaluate_dynamics_end_to_end(pipeline):
    from dreamer4.data.episodes import Dataset
    from dreamer4.experiments.windows import holdout_windows
    from dreamer4.experiments.rollouts import evaluate_dynamics
    from dreamer4.metrics.image import psnr

    cfg, root, dirs, proto = pipeline
    r = evaluate_dynamics(cfg, **dirs, out=root / "out", **proto)
    c, lr = r["continuation"], r["long_rollout"]
    assert c["windows"] == 3 and len(c["model"]["psnr_by_step"]) == 3 and lr["frames"] == 8
    assert np.isfinite(c["model"]["psnr"]) and lr["finite"]
    # the copy-last-frame baseline, recomputed by hand on the same windows
    win = holdout_windows(Dataset.open(dirs["data_dir"]), dirs["latents_dir"], ["overworld"], 3, 2, 3)
    copy = np.repeat(win.image[:, 1:2], 3, axis=1)
    assert c["copy_last_frame"]["psnr"] == pytest.approx(psnr(copy, win.image[:, 2:], cap_db=100.0).mean())
    assert c["beats_copy_last_frame"] == (c["psnr_gain_ci95"][0] > 0)
    exact = (copy == win.image[:, 2:]).all(axis=(2, 3, 4)).any(axis=1)
    assert c["post_hoc"]["windows_copy_exact"] == int(exact.sum())
    gap = np.asarray(c["model"]["psnr_per_window"]) - np.asarray(c["copy_last_frame"]["psnr_per_window"])
    assert c["post_hoc"]["psnr_gain_median_db"] == pytest.approx(np.median(gap))
    if (~exact).any():
        assert c["post_hoc"]["psnr_gain_db_without_exact"] == pytest.approx(gap[~exact].mean())
    saved = json.loads((root / "out" / "rollouts.json").read_text())
    assert saved["config_hash"] == r["config_hash"] and "git_commit" in saved["provenance"]
    md = (root / "out" / "rollouts.md").read_text()
    assert "copy last context frame" in md and "8-frame rollouts" in md
    from PIL import Image
    h, w = win.image.shape[2:4]
    strip = np.asarray(Image.open(root / "out" / "openl.png"))  # 3 windows × (recorded, generated), 1 + 3 cells, ×2
    assert strip.shape == (3 * 2 * h * 2, 4 * w * 2, 3)
    assert (strip[:h * 2:2, :w * 2:2] == win.image[0, 1]).all()  # first cell: the last context frame
    assert Image.open(root / "out" / "long.png").size[1] == 2 * h * 2  # one window, two rows
    # same seed, same machine → same numbers
    again = evaluate_dynamics(cfg, **dirs, out=root / "out2", **proto)
    assert again["continuation"]["model"] == c["model"] and again["long_rollout"]["mse_by_step"] == lr["mse_by_step"]


def test_context_must_fit_the_window(pipeline):
    from dreamer4.experiments.rollouts import evaluate_dynamics

    cfg, root, dirs, proto = pipeline
    with pytest.raises(ValueError, match="context=4 must be ≤ dynamics.transformer.context − 1 = 3"):
        evaluate_dynamics(cfg, **dirs, out=root / "bad", **{**proto, "context": 4})


def test_spread_starts_cover_every_valid_window_evenly():
    from dreamer4.experiments.windows import spread_starts

    # episodes of 5 and 7 frames, T = 3: 3 + 5 valid windows, in order
    every = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (1, 3), (1, 4)]
    assert spread_starts([5, 7], 3, 100) == every  # fewer than asked: all of them
    assert spread_starts([5, 7], 3, 3) == [every[0], every[4], every[7]]  # first, middle, last
