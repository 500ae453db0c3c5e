"""PSNR / SSIM (dreamer4.metrics.image) against scikit-image's reference implementations."""

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from dreamer4.metrics.image import frame_mean, psnr, ssim


def _ref_ssim(a, b):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=255, channel_axis=-1)


def _frames(seed, n=4, h=64, w=64):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    # b: a noisy, smoothed, shifted version of a, so SSIM spans a useful range
    noise = rng.normal(0, [[[[5.0]]], [[[20.0]]], [[[60.0]]], [[[120.0]]]][:n], (n, h, w, 3))
    b = np.clip(a.astype(np.float64) + noise, 0, 255).astype(np.uint8)
    return a, b


@pytest.mark.parametrize("hw", [(64, 64), (11, 11), (23, 40)])
def test_ssim_matches_skimage(hw):
    a, b = _frames(0, 4, *hw)
    got = ssim(a, b)
    ref = np.array([_ref_ssim(a[i], b[i]) for i in range(len(a))])
    assert got.shape == (4,) and got.dtype == np.float64
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)


def test_ssim_smooth_images_and_leading_dims():
    # smooth images (realistic structure) with a (B, T) leading shape
    y, x = np.mgrid[0:64, 0:64]
    base = np.stack([128 + 100 * np.sin(x / 7.0 + k) * np.cos(y / 5.0) for k in range(3)], -1)
    a = np.stack([np.roll(base, s, axis=1) for s in range(6)]).clip(0, 255).astype(np.uint8).reshape(2, 3, 64, 64, 3)
    b = np.roll(a, 1, axis=-2)
    got = ssim(a, b)
    assert got.shape == (2, 3)
    ref = np.array([_ref_ssim(ai, bi) for ai, bi in zip(a.reshape(-1, 64, 64, 3), b.reshape(-1, 64, 64, 3))])
    np.testing.assert_allclose(got.reshape(-1), ref, atol=1e-4, rtol=0)


def test_psnr_matches_skimage_and_torch_input():
    a, b = _frames(1)
    ref = np.array([peak_signal_noise_ratio(a[i], b[i], data_range=255) for i in range(len(a))])
    np.testing.assert_allclose(psnr(a, b), ref, rtol=1e-10)
    np.testing.assert_allclose(psnr(torch.from_numpy(a), torch.from_numpy(b)), ref, rtol=1e-10)
    np.testing.assert_allclose(ssim(torch.from_numpy(a), torch.from_numpy(b)), ssim(a, b), rtol=0, atol=0)


def test_identical_frames():
    a, b = _frames(2)
    b[1] = a[1]
    with np.errstate(all="raise"):  # no hidden divide-by-zero
        p = psnr(a, b)
    assert p[1] == np.inf and np.isfinite(p[[0, 2, 3]]).all()
    assert frame_mean(p) == np.inf
    assert psnr(a, b, cap_db=100.0)[1] == 100.0
    np.testing.assert_allclose(ssim(a, a), 1.0, atol=1e-12)
    assert frame_mean(ssim(a, a)) == pytest.approx(1.0)


def test_errors():
    a, b = _frames(3)
    with pytest.raises(ValueError, match="uint8"):
        ssim(a.astype(np.float32), b)
    with pytest.raises(ValueError, match="uint8"):
        psnr(torch.from_numpy(a).float(), torch.from_numpy(b))
    with pytest.raises(ValueError, match="same shape"):
        psnr(a, b[:2])
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W, 3\)"):
        ssim(a[..., :1], b[..., :1])
    with pytest.raises(ValueError, match="at least 11"):
        ssim(a[:, :8, :8], b[:, :8, :8])
    with pytest.raises(ValueError, match="numpy array or torch tensor"):
        psnr(a.tolist(), b)
    with pytest.raises(ValueError, match="NaN"):
        frame_mean([1.0, float("nan")])
