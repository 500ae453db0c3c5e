"""FVD (dreamer4.metrics.fvd) and the I3D port (dreamer4.metrics.i3d): math vs references, safety, loading."""

import os
import pickle

import numpy as np
import pytest
import scipy.linalg
import torch

from dreamer4.metrics import fvd as fvdmod
from dreamer4.metrics.fvd import FVDStats, I3DFeatures, frechet_distance, fvd_from_stats, holdout_stats
from dreamer4.metrics.i3d import NumpyOnlyUnpickler, _same_pads, _tf1_bilinear_matrix, load_numpy_pickle, preprocess


def _spd(rng, d, rank=None):
    a = rng.normal(size=(d, rank or d))
    return a @ a.T / (rank or d) + (0 if rank else 1e-3) * np.eye(d)


def _scipy_fd(mu1, c1, mu2, c2):
    covmean = scipy.linalg.sqrtm(c1 @ c2).real
    return float(((mu1 - mu2) ** 2).sum() + np.trace(c1 + c2 - 2 * covmean))


def test_frechet_closed_form_diagonal():
    # for commuting (diagonal) covariances FD = ‖Δμ‖² + Σ (√a − √b)²
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.1, 3, 20), rng.uniform(0.1, 3, 20)
    mu1, mu2 = rng.normal(size=20), rng.normal(size=20)
    ref = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum()
    got = frechet_distance(mu1, np.diag(a), mu2, np.diag(b))
    assert got == pytest.approx(ref, rel=1e-10)
    assert _scipy_fd(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(ref, rel=1e-8)


def test_frechet_matches_scipy_sqrtm_and_scaled_closed_form():
    rng = np.random.default_rng(1)
    d = 30
    c1, c2 = _spd(rng, d), _spd(rng, d)
    mu1, mu2 = rng.normal(size=d), rng.normal(size=d)
    assert frechet_distance(mu1, c1, mu2, c2) == pytest.approx(_scipy_fd(mu1, c1, mu2, c2), rel=1e-8)
    # Σ₂ = k²Σ₁ → tr term = k tr Σ₁, so FD = (1 − k)² tr Σ₁ for equal means
    k = 1.7
    assert frechet_distance(mu1, c1, mu1, k * k * c1) == pytest.approx((1 - k) ** 2 * np.trace(c1), rel=1e-9)


def test_frechet_rank_deficient_is_stable():
    # N < D (as with a few hundred clips of 400-d logits): singular covariances, still real and ≥ ~0
    rng = np.random.default_rng(2)
    f = rng.normal(size=(50, 400))
    s = FVDStats.from_features(f, "x")
    assert abs(frechet_distance(s.mean, s.cov, s.mean, s.cov)) < 1e-8
    g = FVDStats.from_features(rng.normal(size=(50, 400)) + 0.5, "x")
    d = fvd_from_stats(g, s).fvd
    assert np.isfinite(d) and d > 0


def test_identical_and_shifted_sets():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(200, 16)) @ rng.normal(size=(16, 16))
    a = FVDStats.from_features(f, "ext")
    r = fvd_from_stats(a, a)
    assert abs(r.fvd) < 1e-9 and r.n_gen == r.n_ref == 200 and r.extractor_id == "ext"
    shift = rng.normal(size=16)
    b = FVDStats.from_features(f + shift, "ext")  # same covariance, shifted mean
    assert fvd_from_stats(b, a).fvd == pytest.approx(float(shift @ shift), rel=1e-8)
    np.testing.assert_allclose(a.cov, np.cov(f, rowvar=False), rtol=1e-12)
    with pytest.raises(ValueError, match="different extractors"):
        fvd_from_stats(FVDStats.from_features(f, "other"), a)


def test_stats_and_distance_errors():
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        FVDStats.from_features(np.zeros(5), "x")
    with pytest.raises(ValueError, match="at least 2"):
        FVDStats.from_features(np.zeros((1, 4)), "x")
    with pytest.raises(ValueError, match="NaN"):
        FVDStats.from_features(np.full((3, 4), np.nan), "x")
    with pytest.raises(ValueError, match="shapes"):
        frechet_distance(np.zeros(3), np.eye(3), np.zeros(4), np.eye(4))
    with pytest.raises(ValueError, match="symmetric"):
        frechet_distance(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]), np.zeros(2), np.eye(2))


def test_holdout_stats_cache(tmp_path):
    class FakeExtractor:  # the cache logic does not depend on the network
        extractor_id = "fake:v1"

        def stats(self, clips):
            return FVDStats.from_features(clips.reshape(len(clips), -1)[:, :8].astype(np.float64), self.extractor_id)

    calls = []

    def make():
        calls.append(1)
        return np.random.default_rng(0).integers(0, 256, (6, 16, 4, 4, 3), dtype=np.uint8)

    kw = dict(dataset_checksum="abc", chunking={"clip_len": 16, "stride": 16}, extractor=FakeExtractor(), make_clips=make)
    s1 = holdout_stats(tmp_path, **kw)
    s2 = holdout_stats(tmp_path, **kw)
    assert len(calls) == 1 and s2.n == 6 and s2.extractor_id == "fake:v1"
    np.testing.assert_array_equal(s1.cov, s2.cov)
    holdout_stats(tmp_path, **{**kw, "chunking": {"clip_len": 16, "stride": 8}})
    holdout_stats(tmp_path, **{**kw, "dataset_checksum": "abd"})
    assert len(calls) == 3 and len(list(tmp_path.glob("fvd_stats_*.npz"))) == 3
    assert not list(tmp_path.glob("*.tmp"))


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_unpickler_refuses_code(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"params": {"w": _Evil()}}))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        load_numpy_pickle(p)
    # a plain array tree round-trips; builtins like eval are refused even if "harmless"
    p.write_bytes(pickle.dumps({"a": {"b": np.arange(6, dtype=np.float32).reshape(2, 3)}}))
    np.testing.assert_array_equal(load_numpy_pickle(p)["a"]["b"], np.arange(6).reshape(2, 3))
    p.write_bytes(pickle.dumps({"a": np.array([1, "x"], dtype=object)}))
    with pytest.raises(pickle.UnpicklingError):
        load_numpy_pickle(p)
    with open(p, "wb") as f:
        pickle.dump(eval, f)
    with pytest.raises(pickle.UnpicklingError, match="builtins.eval"):
        with open(p, "rb") as f:
            NumpyOnlyUnpickler(f).load()


def test_same_padding_and_resize():
    # TF SAME: odd pad goes at the end; stride-2 7×7 stem on 16×224×224 pads (2, 3)
    assert _same_pads((16, 224, 224), (7, 7, 7), (2, 2, 2)) == [(2, 3)] * 3
    assert _same_pads((8, 112, 112), (1, 3, 3), (1, 2, 2)) == [(0, 0), (0, 1), (0, 1)]
    assert _same_pads((4, 14, 14), (2, 2, 2), (2, 2, 2)) == [(0, 0)] * 3
    # TF1 resize_bilinear (no half-pixel centres): 2 → 4 samples at 0, 0.5, 1, 1(clamped)
    np.testing.assert_allclose(_tf1_bilinear_matrix(2, 4).numpy(), [[1, 0], [0.5, 0.5], [0, 1], [0, 1]])
    v = np.random.default_rng(0).integers(0, 256, (1, 2, 224, 224, 3), dtype=np.uint8)
    np.testing.assert_allclose(preprocess(v).numpy(), v / 127.5 - 1, atol=1e-6)  # 224 → 224 is identity


def test_input_errors():
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((1, 16, 64, 64, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(B, T, H, W, 3\)"):
        preprocess(np.zeros((16, 64, 64, 3), np.uint8))


@pytest.fixture(scope="module")
def extractor():
    return I3DFeatures(batch_size=1)


def test_i3d_loads_and_embeds(extractor):
    clip = np.random.default_rng(0).integers(0, 256, (1, 16, 32, 32, 3), dtype=np.uint8)
    f = extractor(clip)
    assert f.shape == (1, 400) and f.dtype == np.float64 and np.isfinite(f).all()
    assert f.std() > 0.1  # real logits, not a zeroed network
    assert extractor.extractor_id.startswith(fvdmod.I3D_EXTRACTOR_ID) and extractor.extractor_id.endswith(":fp32")
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        extractor.model(torch.full((1, 16, 224, 224, 3), 2.0))
    with pytest.raises(ValueError, match="16"):
        extractor(clip[:, :8])
    with pytest.raises(ValueError, match="uint8"):
        extractor(clip.astype(np.float32) / 255)
