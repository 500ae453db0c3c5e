"""The palette statistic (dreamer4.metrics.palette): histogram by hand, assignment of real Crafter frames of
both domains, per-step shares and their intervals."""
import numpy as np
import pytest

from dreamer4.metrics.palette import assign, colour_histogram, references, palette_kept


def test_histogram_counts_each_pixels_colour_cell():
    frame = np.array([[[0, 0, 0], [255, 255, 255]], [[0, 0, 0], [128, 0, 0]]], dtype=np.uint8)
    # bins = 2: level 0 below 128, 1 from 128; cell = (r·2 + g)·2 + b
    want = np.zeros(8)
    want[[0, 7, 4]] = [0.5, 0.25, 0.25]
    np.testing.assert_allclose(colour_histogram(frame, bins=2), want)
    assert colour_histogram(np.stack([frame] * 3), bins=2).shape == (3, 8)
    with pytest.raises(ValueError, match="uint8"):
        colour_histogram(frame.astype(np.float32))


def _frames(domain: str, seeds, steps: int = 6) -> np.ndarray:
    from dreamer4.config import EnvConfig
    from dreamer4.envs.crafter import CrafterEnv

    out = []
    for s in seeds:
        env = CrafterEnv.from_config(EnvConfig(domain=domain), seed=s)
        out.append(env.reset())
        rng = np.random.default_rng(s)
        for _ in range(steps - 1):
            out.append(env.step(int(rng.integers(env.num_actions)))[0])
    return np.stack(out)


def test_real_frames_of_unseen_worlds_are_assigned_their_own_domain():
    refs = references({d: _frames(d, [0]) for d in ("overworld", "nether")})
    for domain in ("overworld", "nether"):
        assert (assign(_frames(domain, [5], steps=12), refs) == domain).all()


def test_palette_kept_counts_windows_per_step_with_an_exact_interval():
    red, green = np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.uint8)
    red[..., 0], green[..., 1] = 200, 200
    refs = references({"nether": red[None], "overworld": green[None]})
    clips = np.stack([red] * 12).reshape(4, 3, 4, 4, 3).copy()  # 4 windows × 3 steps
    clips[:2, 1:] = green  # two windows lose the palette from step 2
    out = palette_kept(clips, "nether", refs)
    assert out["in_domain_by_step"] == [4, 2, 2] and out["min_share"] == 0.5
    lo, hi = out["ci_by_step"][1]
    assert lo < 0.5 < hi and out["ci_by_step"][0][1] == 1.0
