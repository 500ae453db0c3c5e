"""Per-frame image metrics: PSNR and SSIM on uint8 RGB frames (DESIGN.md §8, action generalization).

Protocol (DESIGN.md §8): frames are uint8, data range 255; SSIM uses the settings of
Wang et al. 2004 — an 11-tap Gaussian window with σ = 1.5, K1 = 0.01, K2 = 0.03 and population
(biased, 1/N) local statistics. Each metric is computed per frame and returned as an array; the
caller averages with `frame_mean` (or reports the array).

Shapes: inputs are `(..., H, W, 3)`; outputs are float64 numpy arrays of shape `(...)`, one value
per frame. Both numpy arrays and torch tensors are accepted; results are always numpy.

Notable choices:
- SSIM matches `skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=255, channel_axis=-1)`: the SSIM map is computed per
  channel, only where the 11×11 window fits inside the frame (skimage filters the whole frame and
  then crops 5 pixels from each border, which is the same thing), averaged over pixels and then
  over the three channels. It is computed in float64 as a separable filter (two banded matmuls),
  in chunks so that memory stays bounded for large batches (~1 ms per 64×64 frame on 2 cores).
- PSNR is 10·log10(255² / MSE) with the MSE over all pixels and channels of a frame (as
  `skimage.metrics.peak_signal_noise_ratio`). Identical frames have MSE 0 and PSNR **+inf**; we
  return +inf explicitly (no divide-by-zero warning). `frame_mean` therefore returns +inf when any
  frame is identical; pass `cap_db` to `psnr` to clamp instead (e.g. 100 dB, above any non-zero-MSE
  value for frames of ≤ 224×224×3 pixels, whose smallest non-zero MSE gives ≈ 99.9 dB).
"""

from __future__ import annotations

import numpy as np
import torch

DATA_RANGE = 255.0
SSIM_WIN = 11  # Gaussian window size; skimage: 2 * int(truncate * sigma + 0.5) + 1 with truncate 3.5
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
_CHUNK = 64  # frames per SSIM chunk: 5 maps × 64 × 3 × 64² float64 ≈ 31 MB; larger chunks were not faster


def _as_frames(x, name: str) -> torch.Tensor:
    """Validate a uint8 `(..., H, W, 3)` array/tensor and return it as a torch uint8 tensor."""
    if isinstance(x, np.ndarray):
        if x.dtype != np.uint8:
            raise ValueError(f"{name} must be uint8 (data range 255), got numpy dtype {x.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(x))
    elif isinstance(x, torch.Tensor):
        if x.dtype != torch.uint8:
            raise ValueError(f"{name} must be uint8 (data range 255), got torch dtype {x.dtype}")
        t = x.detach().cpu()
    else:
        raise ValueError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")
    if t.ndim < 3 or t.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., H, W, 3), got {tuple(t.shape)}")
    return t


def _pair(a, b) -> tuple[torch.Tensor, torch.Tensor]:
    ta, tb = _as_frames(a, "a"), _as_frames(b, "b")
    if ta.shape != tb.shape:
        raise ValueError(f"a and b must have the same shape, got {tuple(ta.shape)} and {tuple(tb.shape)}")
    return ta, tb


def psnr(a, b, *, cap_db: float | None = None) -> np.ndarray:
    """Per-frame PSNR in dB of uint8 frames `(..., H, W, 3)` → float64 array `(...)`.

    Identical frames give +inf, or `cap_db` when given (every value is clamped to ≤ cap_db).
    """
    ta, tb = _pair(a, b)
    lead = ta.shape[:-3]
    diff = ta.reshape(-1, *ta.shape[-3:]).double() - tb.reshape(-1, *tb.shape[-3:]).double()
    mse = diff.square().mean(dim=(1, 2, 3)).numpy()
    out = np.full(mse.shape, np.inf)
    nz = mse > 0
    out[nz] = 10.0 * np.log10(DATA_RANGE**2 / mse[nz])
    if cap_db is not None:
        out = np.minimum(out, float(cap_db))
    return out.reshape(lead)


def _gaussian_1d() -> torch.Tensor:
    r = SSIM_WIN // 2
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (x / SSIM_SIGMA) ** 2)
    return g / g.sum()


def _valid_filter_matrix(n: int) -> torch.Tensor:
    """(n − 10, n) banded matrix M with (M @ v)[i] = Σ_k g[k] v[i + k]: a 'valid' 1-D Gaussian filter.

    A banded matmul is the fastest float64 separable filter on CPU here (BLAS; ~10× faster than a
    grouped float64 conv2d, and faster than scipy.ndimage for 64×64 frames).
    """
    g = _gaussian_1d()
    m = torch.zeros(n - SSIM_WIN + 1, n, dtype=torch.float64)
    for i in range(m.shape[0]):
        m[i, i : i + SSIM_WIN] = g
    return m


def ssim(a, b) -> np.ndarray:
    """Per-frame SSIM (Wang et al. 2004) of uint8 frames `(..., H, W, 3)` → float64 array `(...)`."""
    ta, tb = _pair(a, b)
    H, W = ta.shape[-3], ta.shape[-2]
    if H < SSIM_WIN or W < SSIM_WIN:
        raise ValueError(f"SSIM needs frames of at least {SSIM_WIN}×{SSIM_WIN} pixels, got {H}×{W}")
    lead = ta.shape[:-3]
    fa = ta.reshape(-1, H, W, 3)
    fb = tb.reshape(-1, H, W, 3)
    N = fa.shape[0]
    C1 = (SSIM_K1 * DATA_RANGE) ** 2
    C2 = (SSIM_K2 * DATA_RANGE) ** 2
    mv, mh = _valid_filter_matrix(H), _valid_filter_matrix(W).T
    out = torch.empty(N, dtype=torch.float64)
    for s in range(0, N, _CHUNK):
        x = fa[s : s + _CHUNK].permute(0, 3, 1, 2).double()  # (n, 3, H, W)
        y = fb[s : s + _CHUNK].permute(0, 3, 1, 2).double()
        maps = torch.stack([x, y, x * x, y * y, x * y])  # (5, n, 3, H, W)
        # 'valid' separable Gaussian filter = skimage's full-frame filter cropped by 5 px per side
        ux, uy, uxx, uyy, uxy = mv @ maps @ mh  # each (n, 3, H − 10, W − 10)
        vx = uxx - ux * ux  # population variances (cov_norm = 1)
        vy = uyy - uy * uy
        vxy = uxy - ux * uy
        smap = ((2 * ux * uy + C1) * (2 * vxy + C2)) / ((ux * ux + uy * uy + C1) * (vx + vy + C2))
        out[s : s + _CHUNK] = smap.mean(dim=(2, 3)).mean(dim=1)  # pixels, then channels
    return out.numpy().reshape(lead)


def frame_mean(values) -> float:
    """Mean of per-frame metric values (float64). +inf PSNR values propagate; NaN is an error."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("frame_mean of an empty array")
    if np.isnan(v).any():
        raise ValueError("frame_mean: metric values contain NaN")
    return float(v.mean())
