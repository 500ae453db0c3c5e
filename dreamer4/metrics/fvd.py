"""Fréchet and Kernel Video Distance (Unterthiner et al. 2018) with the Kinetics-400 I3D (DESIGN.md §8).

FVD = ‖μ₁ − μ₂‖² + tr Σ₁ + tr Σ₂ − 2 tr (Σ₁^½ Σ₂ Σ₁^½)^½ between Gaussians fitted to the I3D
logits (400-d, see `i3d.py`) of generated and holdout 16-frame clips.
KVD = the unbiased MMD² between the same two feature sets with the cubic polynomial kernel
k(x, y) = (xᵀy / D + 1)³ — KVD is to FVD what KID is to FID (Bińkowski et al. 2018).

Notable choices:
- Statistics are float64; the covariance is the unbiased sample covariance (divide by N − 1), as in
  TF-GAN's `frechet_classifier_distance_from_activations` used by the original FVD code.
- The trace term uses the symmetric form tr (Σ₁^½ Σ₂ Σ₁^½)^½ (equal to tr (Σ₁Σ₂)^½), computed by
  two symmetric eigen-decompositions with eigenvalues below the round-off floor (including tiny
  negative ones; the matrices are PSD, and singular whenever N ≤ 400) set to 0. Unlike `scipy.linalg.sqrtm` of the
  non-symmetric Σ₁Σ₂ it never returns complex parts, and it is stable for rank-deficient
  covariances. The result is returned as computed (it may be ~−1e-10 for identical sets).
- FVD at small N is biased upward; KVD is unbiased (its expectation is the population MMD², 0 for
  equal distributions), so a single KVD can be negative. Every `FVDResult` carries both N and the
  extractor id, and stats with different extractor ids are refused.
- KVD is float64 and sums the Gram matrices in row blocks (memory ∝ block · N, not N²);
  `kvd_bootstrap` gets every bootstrap resample from one pass over the same Gram matrices.
- KVD needs the reference features themselves, so `FVDStats` keeps them (float32, `(N, D)`).
- Holdout statistics (mean, covariance and features) are cached on disk (`holdout_stats`) keyed by
  the dataset checksum, a description of how clips were chunked, and the extractor id; files are
  written atomically, loaded with `allow_pickle=False`; a file without features is recomputed.
- Precision (fp32 or bf16) is part of the extractor id: bf16 features are close to, but
  not the same as, fp32 features (measured in docs/metrics.md).

Shapes: clips `(N, T=16, H, W, 3)` uint8; features `(N, D=400)`.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from dreamer4.io import atomic_write_bytes
from dreamer4.metrics.i3d import I3D_EXTRACTOR_ID, load_i3d, preprocess

CLIP_LEN = 16  # frames per FVD clip (original FVD protocol)
STATS_FORMAT = 2  # bump when the on-disk stats layout or the statistics definition changes (2: features)


# ----------------------------------------------------------------------------- Fréchet distance

def _psd_eigvals(w: np.ndarray) -> np.ndarray:
    """Zero eigenvalues below the round-off floor D·eps·λmax of a PSD matrix (negative ones included).

    Rank-deficient covariances (N ≤ D) have a null space whose computed eigenvalues are ±eps-sized
    noise; √noise ≈ 1e-8·√λmax each would add up to a spurious ~1e-7 relative error in FVD.
    """
    floor = w.shape[0] * np.finfo(np.float64).eps * max(float(w.max()), 0.0)
    return np.where(w > floor, w, 0.0)


def _sqrtm_psd(a: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(a)
    return (v * np.sqrt(_psd_eigvals(w))) @ v.T


def frechet_distance(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """Fréchet (2-Wasserstein²) distance between N(mu1, cov1) and N(mu2, cov2), in float64."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    cov1, cov2 = np.asarray(cov1, np.float64), np.asarray(cov2, np.float64)
    D = mu1.shape[0]
    if mu1.shape != (D,) or mu2.shape != (D,) or cov1.shape != (D, D) or cov2.shape != (D, D):
        raise ValueError(f"shapes must be (D,), (D, D): got {mu1.shape}, {cov1.shape}, {mu2.shape}, {cov2.shape}")
    for name, c in (("cov1", cov1), ("cov2", cov2)):
        if not np.isfinite(c).all() or not np.allclose(c, c.T, rtol=1e-10, atol=1e-12 * max(np.abs(c).max(), 1.0)):
            raise ValueError(f"{name} must be a finite symmetric matrix")
    s1 = _sqrtm_psd(cov1)
    m = s1 @ cov2 @ s1
    m = 0.5 * (m + m.T)  # symmetrise away round-off before eigvalsh
    tr_covmean = np.sqrt(_psd_eigvals(np.linalg.eigvalsh(m))).sum()
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(cov1) + np.trace(cov2) - 2.0 * tr_covmean)


@dataclass(frozen=True)
class FVDStats:
    """Statistics of N clip features: mean (D,) and sample covariance (D, D), float64; and, for KVD,
    the features themselves (N, D) float32 (None for statistics built from a mean and covariance alone)."""

    mean: np.ndarray
    cov: np.ndarray
    n: int
    extractor_id: str
    features: np.ndarray | None = None

    def __post_init__(self):
        if self.features is not None and self.features.shape != (self.n, self.mean.shape[0]):
            raise ValueError(f"features must be (n, D) = ({self.n}, {self.mean.shape[0]}), got {self.features.shape}")

    @classmethod
    def from_features(cls, features, extractor_id: str) -> "FVDStats":
        f = np.asarray(features, dtype=np.float64)
        if f.ndim != 2:
            raise ValueError(f"features must be (N, D), got shape {f.shape}")
        if f.shape[0] < 2:
            raise ValueError(f"need at least 2 feature vectors for a covariance, got {f.shape[0]}")
        if not np.isfinite(f).all():
            raise ValueError("features contain NaN or inf")
        mean = f.mean(axis=0)
        c = f - mean
        cov = c.T @ c / (f.shape[0] - 1)
        # float32 is the extractor's own precision (its float64 output is upcast float32, so this loses
        # nothing) and what the cache stores: fresh and cached statistics give the same KVD
        return cls(mean=mean, cov=0.5 * (cov + cov.T), n=int(f.shape[0]), extractor_id=extractor_id,
                   features=f.astype(np.float32))

    def to_npz_bytes(self, meta: dict) -> bytes:
        buf = io.BytesIO()
        extra = {} if self.features is None else {"features": self.features.astype(np.float32)}
        np.savez(buf, mean=self.mean, cov=self.cov, n=np.int64(self.n), extractor_id=np.str_(self.extractor_id),
                 meta=np.str_(json.dumps(meta, sort_keys=True)), **extra)
        return buf.getvalue()

    @classmethod
    def from_npz(cls, path: str | Path) -> tuple["FVDStats", dict]:
        """The statistics and the stored key; `features` is None in a file written before STATS_FORMAT 2."""
        with np.load(path, allow_pickle=False) as z:
            features = z["features"].astype(np.float32) if "features" in z.files else None
            stats = cls(mean=z["mean"].astype(np.float64), cov=z["cov"].astype(np.float64), n=int(z["n"]),
                        extractor_id=str(z["extractor_id"]), features=features)
            return stats, json.loads(str(z["meta"]))


@dataclass(frozen=True)
class FVDResult:
    fvd: float
    n_gen: int
    n_ref: int
    extractor_id: str

    def to_dict(self) -> dict:
        return {"fvd": self.fvd, "n_gen": self.n_gen, "n_ref": self.n_ref, "extractor_id": self.extractor_id}


def fvd_from_stats(gen: FVDStats, ref: FVDStats) -> FVDResult:
    if gen.extractor_id != ref.extractor_id:
        raise ValueError(f"FVD between different extractors: {gen.extractor_id!r} vs {ref.extractor_id!r}")
    d = frechet_distance(gen.mean, gen.cov, ref.mean, ref.cov)
    return FVDResult(fvd=d, n_gen=gen.n, n_ref=ref.n, extractor_id=gen.extractor_id)


# ----------------------------------------------------------------------------- kernel distance

_GRAM_ROWS = 1024  # Gram matrices are reduced in blocks of this many rows: 1024 · N float64 (200 MB at N = 24576)


def _kvd_features(name: str, features) -> np.ndarray:
    if features is None:
        raise ValueError(f"{name} is None: KVD needs the features themselves (`FVDStats.features`; "
                         f"`holdout_stats` caches them from stats format 2 on)")
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] < 2:
        raise ValueError(f"{name} must be (N ≥ 2, D), got shape {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError(f"{name} contain NaN or inf")
    return f


def _gram_rows(a: np.ndarray, b: np.ndarray, reduce: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """`reduce` of the cubic Gram matrix k(a_i, b_j) = (a_iᵀb_j / D + 1)³, concatenated over row blocks."""
    return np.concatenate([reduce((a[s:s + _GRAM_ROWS] @ b.T / a.shape[1] + 1.0) ** 3)
                           for s in range(0, len(a), _GRAM_ROWS)])


def _kernel_diag(f: np.ndarray) -> np.ndarray:
    return ((f * f).sum(axis=1) / f.shape[1] + 1.0) ** 3


def _within_mean(f: np.ndarray) -> float:
    """Mean of k(f_i, f_j) over the N(N − 1) ordered pairs i ≠ j."""
    n = len(f)
    return float((_gram_rows(f, f, lambda k: k.sum(axis=1)).sum() - _kernel_diag(f).sum()) / (n * (n - 1)))


def kvd(gen_features, ref_features) -> float:
    """Kernel Video Distance between features (N_g, D) and (N_r, D): the unbiased MMD², float64.

    KVD = mean_{i≠j} k(x_i, x_j) + mean_{i≠j} k(y_i, y_j) − 2 mean_{i,j} k(x_i, y_j) with
    k(x, y) = (xᵀy / D + 1)³. Its expectation is the population MMD² (0 for equal distributions),
    so it can be negative; report it with N_g, N_r and the extractor id, like FVD.
    """
    x, y = _kvd_features("gen_features", gen_features), _kvd_features("ref_features", ref_features)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"feature dimensions differ: {x.shape[1]} vs {y.shape[1]}")
    cross = float(_gram_rows(x, y, lambda k: k.sum(axis=1)).sum()) / (len(x) * len(y))
    return _within_mean(x) + _within_mean(y) - 2.0 * cross


def kvd_bootstrap(gen_features, ref_features, resamples: Sequence[np.ndarray]) -> np.ndarray:
    """`[kvd(gen_features[i], ref_features) for i in resamples]` from one pass over the Gram matrices.

    A resample only reweights rows: with c the counts of each generated row in it (m = Σc),
    Σ_{p≠q} k(x_{i_p}, x_{i_q}) = cᵀKc − Σ_i c_i k(x_i, x_i) and Σ_{p,j} k(x_{i_p}, y_j) = cᵀr, r the row
    sums of the cross Gram; the reference term does not change. A row drawn twice counts as two
    rows (a pair of equal points), exactly as `kvd(gen_features[i], ...)` counts it.
    """
    x, y = _kvd_features("gen_features", gen_features), _kvd_features("ref_features", ref_features)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"feature dimensions differ: {x.shape[1]} vs {y.shape[1]}")
    idx = [np.asarray(i) for i in resamples]
    for i in idx:
        if i.ndim != 1 or len(i) < 2 or not np.issubdtype(i.dtype, np.integer) or i.min() < 0 or i.max() >= len(x):
            raise ValueError(f"each resample must be ≥ 2 integer row indices in [0, {len(x)}), got {i!r}")
    if not idx:
        return np.zeros(0)
    counts = np.stack([np.bincount(i, minlength=len(x)) for i in idx], axis=1).astype(np.float64)  # (N_g, B)
    m = counts.sum(axis=0)  # (B,)
    kc = _gram_rows(x, x, lambda k: k @ counts)  # (N_g, B) = K C
    xx = ((counts * kc).sum(axis=0) - _kernel_diag(x) @ counts) / (m * (m - 1))
    xy = _gram_rows(x, y, lambda k: k.sum(axis=1)) @ counts / (m * len(y))
    return xx + _within_mean(y) - 2.0 * xy


# ----------------------------------------------------------------------------- feature extraction

class Precision(str, Enum):
    FP32 = "fp32"
    BF16 = "bf16"  # weights and activations in bfloat16 (AMX on recent Xeons); logits pooled in fp32


_PRECISION_DTYPE = {Precision.FP32: torch.float32, Precision.BF16: torch.bfloat16}


class I3DFeatures:
    """Callable: uint8 clips `(N, 16, H, W, 3)` → float64 I3D logits `(N, 400)`, in batches.

    Precision and compilation are applied here, from outside the network. `compile=True` runs
    `torch.compile` with inductor weight freezing (fuses conv + bias + ReLU and pre-packs oneDNN
    weights); it costs 1–3 minutes once per process and batch size, so it pays off for the
    hundreds of clips of an FVD evaluation, not for a test. With compile the last partial batch is
    padded to `batch_size` (padding rows are dropped) so that only one shape is ever compiled.
    """

    def __init__(self, batch_size: int = 4, precision: Precision | str = Precision.FP32, compile: bool = False):
        if batch_size < 1:
            raise ValueError(f"batch_size must be ≥ 1, got {batch_size}")
        self.batch_size = batch_size
        self.precision = Precision(precision)
        self.dtype = _PRECISION_DTYPE[self.precision]
        self.model = load_i3d().to(self.dtype)
        self.compiled = compile
        self._forward = torch.compile(self.model, options={"freezing": True}) if compile else self.model

    @property
    def extractor_id(self) -> str:
        return f"{I3D_EXTRACTOR_ID}:{self.precision.value}"

    def __call__(self, clips) -> np.ndarray:
        if not isinstance(clips, (np.ndarray, torch.Tensor)) or clips.ndim != 5 or clips.shape[1] != CLIP_LEN:
            shape = tuple(clips.shape) if hasattr(clips, "shape") else type(clips).__name__
            raise ValueError(f"clips must be uint8 (N, {CLIP_LEN}, H, W, 3), got {shape}")
        out = []
        with torch.inference_mode():
            for s in range(0, clips.shape[0], self.batch_size):
                x = preprocess(clips[s : s + self.batch_size]).to(self.dtype)  # validates dtype / shape
                n = x.shape[0]
                if self.compiled and n < self.batch_size:
                    x = torch.cat([x, x[-1:].expand(self.batch_size - n, *x.shape[1:])])
                out.append(self._forward(x)[:n].float().numpy().astype(np.float64))
        return np.concatenate(out) if out else np.zeros((0, 400))

    def stats(self, clips) -> FVDStats:
        return FVDStats.from_features(self(clips), self.extractor_id)


def compute_fvd(gen_clips, ref: FVDStats, extractor: I3DFeatures) -> FVDResult:
    """FVD of generated uint8 clips against reference statistics (e.g. from `holdout_stats`)."""
    return fvd_from_stats(extractor.stats(gen_clips), ref)


# ----------------------------------------------------------------------------- holdout cache

def stats_cache_key(dataset_checksum: str, chunking: dict, extractor_id: str) -> dict:
    """Everything that determines holdout statistics; its hash names the cache file."""
    return {"dataset_checksum": dataset_checksum, "chunking": chunking, "extractor_id": extractor_id,
            "stats_format": STATS_FORMAT}


def holdout_stats(cache_dir: str | Path, *, dataset_checksum: str, chunking: dict, extractor: I3DFeatures,
                  make_clips: Callable[[], np.ndarray]) -> FVDStats:
    """Holdout FVD statistics and features (for KVD), computed once per (dataset, chunking, extractor)
    and cached on disk.

    `chunking` describes how `make_clips` cuts holdout episodes into clips (e.g. `{"clip_len": 16,
    "stride": 16, "n_clips": 256, "seed": 0}`); it must be JSON-serialisable. `make_clips` is only
    called on a cache miss. A cached file whose stored key differs (hash collision, hand edit) is
    recomputed, never trusted; so is one without features (written before KVD).
    """
    key = stats_cache_key(dataset_checksum, chunking, extractor.extractor_id)
    blob = json.dumps(key, sort_keys=True)
    path = Path(cache_dir) / f"fvd_stats_{hashlib.sha256(blob.encode()).hexdigest()[:20]}.npz"
    if path.is_file():
        stats, meta = FVDStats.from_npz(path)
        if meta == json.loads(blob) and stats.features is not None:
            return stats
    stats = extractor.stats(make_clips())
    atomic_write_bytes(path, stats.to_npz_bytes(key))
    return stats
