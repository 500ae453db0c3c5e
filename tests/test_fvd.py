"""FVD and KVD (dreamer4.metrics.fvd) and the I3D port (dreamer4.metrics.i3d): math vs references, safety, loading."""

import os
import pickle

import numpy as np
import pytest
import scipy.linalg
import torch

from dreamer4.metrics import fvd as fvdmod
from dreamer4.metrics.fvd import (FVDStats, I3DFeatures, frechet_distance, fvd_from_stats, holdout_stats, kvd,
                                  kvd_bootstrap)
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


def _kvd_loop(x, y):
    # the definition, one pair at a time: off-diagonal means within each set, full mean across
    k = lambda a, b: (a @ b / len(a) + 1.0) ** 3
    m, n = len(x), len(y)
    xx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    yy = sum(k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    xy = sum(k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return xx + yy - 2 * xy


def test_kvd_matches_double_loop(monkeypatch):
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(7, 5)), rng.normal(size=(9, 5)) + 0.3
    assert kvd(x, y) == pytest.approx(_kvd_loop(x, y), rel=1e-12)
    assert kvd(x, x) == pytest.approx(_kvd_loop(x, x), rel=1e-12)
    monkeypatch.setattr(fvdmod, "_GRAM_ROWS", 2)  # several row blocks, a partial last one
    assert kvd(x, y) == pytest.approx(_kvd_loop(x, y), rel=1e-12)
    x32 = x.astype(np.float32)  # float32 input is upcast, not computed in float32
    assert kvd(x32, y) == pytest.approx(_kvd_loop(x32.astype(np.float64), y), rel=1e-12)


def test_kvd_hand_computed():
    # D = 1, k(x, y) = (xy + 1)³. X = {0, 1}, Y = {0, −1}: k(0, ·) = 1 and k(1, −1) = 0, so
    # mean_{i≠j} k(x_i, x_j) = k(0, 1) = 1, likewise 1 for Y, and the cross mean is (1 + 1 + 1 + 0)/4:
    # KVD = 1 + 1 − 2·3/4 = 0.5
    assert kvd([[0.0], [1.0]], [[0.0], [-1.0]]) == 0.5
    # the same set twice, X = Y = {1, −1}: within pairs k(1, −1) = 0; cross (8 + 0 + 0 + 8)/4 = 4:
    # KVD = 0 + 0 − 8 = −8 (the unbiased estimate drops the self-pairs within, not across, so it can be < 0)
    assert kvd([[1.0], [-1.0]], [[1.0], [-1.0]]) == -8.0
    # D = 2 (the kernel divides by D): X = {(2, 0), (2, 0)}: k = (4/2 + 1)³ = 27; Y = {(0, 0), (0, 2)}:
    # k = 1; every cross pair has xᵀy = 0, k = 1: KVD = 27 + 1 − 2 = 26
    assert kvd([[2.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 2.0]]) == 26.0


def test_kvd_is_unbiased_fvd_style_v_statistic_is_not():
    # 20 seeds of two independent 200-point samples of N(0, I₁₆): KVD straddles 0, its mean is
    # within a few standard errors of 0 (measured: 0.006 ± 0.003, max |KVD| 0.04), while a shift of 0.5
    # per dimension gives ≥ 0.74 on every seed. The biased V-statistic (self-pairs kept) is > 0 on every
    # seed (measured mean 0.082). Fixed seeds: deterministic, and the margins are ≥ 3×.
    D, n = 16, 200
    k = lambda a, b: (a @ b.T / D + 1) ** 3
    same, shifted, biased = [], [], []
    for seed in range(100, 120):
        r = np.random.default_rng(seed)
        a, b = r.normal(size=(n, D)), r.normal(size=(n, D))
        same.append(kvd(a, b))
        shifted.append(kvd(a, b + 0.5))
        biased.append(k(a, a).mean() + k(b, b).mean() - 2 * k(a, b).mean())
    same = np.array(same)
    assert same.min() < 0 < same.max()
    assert np.abs(same).max() < 0.2 * min(shifted)
    assert min(biased) > 0 and abs(same.mean()) < 0.25 * np.mean(biased)


def test_kvd_bootstrap_equals_kvd_of_each_resample(monkeypatch):
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(6, 4)), rng.normal(size=(5, 4))
    resamples = [rng.integers(6, size=6) for _ in range(5)] + [np.array([2, 2]), np.arange(6)]
    want = [kvd(x[i], y) for i in resamples]
    np.testing.assert_allclose(kvd_bootstrap(x, y, resamples), want, rtol=1e-12)
    monkeypatch.setattr(fvdmod, "_GRAM_ROWS", 4)
    np.testing.assert_allclose(kvd_bootstrap(x, y, resamples), want, rtol=1e-12)
    assert kvd_bootstrap(x, y, []).shape == (0,)
    with pytest.raises(ValueError, match="resample"):
        kvd_bootstrap(x, y, [np.array([0, 6])])
    with pytest.raises(ValueError, match="resample"):
        kvd_bootstrap(x, y, [np.array([1])])


def test_kvd_errors():
    x = np.zeros((3, 4))
    with pytest.raises(ValueError, match="dimensions differ"):
        kvd(x, np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"N ≥ 2"):
        kvd(x[:1], x)
    with pytest.raises(ValueError, match="NaN"):
        kvd(x, np.full((3, 4), np.inf))
    with pytest.raises(ValueError, match="KVD needs the features"):
        kvd(x, None)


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
    # the features round-trip bit for bit (float32), so a cached reference gives the fresh one's KVD
    assert s2.features.dtype == np.float32 and s2.features.shape == (6, 8)
    np.testing.assert_array_equal(s1.features, s2.features)
    clips = np.random.default_rng(0).integers(0, 256, (6, 16, 4, 4, 3), dtype=np.uint8)  # = make()
    np.testing.assert_array_equal(s2.features, clips.reshape(6, -1)[:, :8].astype(np.float32))
    gen = np.random.default_rng(1).normal(100, 50, (5, 8))
    assert kvd(gen, s1.features) == kvd(gen, s2.features)
    holdout_stats(tmp_path, **{**kw, "chunking": {"clip_len": 16, "stride": 8}})
    holdout_stats(tmp_path, **{**kw, "dataset_checksum": "abd"})
    assert len(calls) == 3 and len(list(tmp_path.glob("fvd_stats_*.npz"))) == 3
    assert not list(tmp_path.glob("*.tmp"))


def test_holdout_cache_without_features_is_recomputed(tmp_path):
    # a file in the pre-KVD layout (mean and covariance only) under the current key: recomputed, not
    # returned with features=None
    class FakeExtractor:
        extractor_id = "fake:v1"

        def stats(self, clips):
            return FVDStats.from_features(clips.reshape(len(clips), -1)[:, :4].astype(np.float64), self.extractor_id)

    clips = np.random.default_rng(0).integers(0, 256, (5, 16, 2, 2, 3), dtype=np.uint8)
    calls = []
    kw = dict(dataset_checksum="abc", chunking={"n": 5}, extractor=FakeExtractor(),
              make_clips=lambda: calls.append(1) or clips)
    fresh = holdout_stats(tmp_path, **kw)
    (path,) = tmp_path.glob("fvd_stats_*.npz")
    meta = fvdmod.stats_cache_key("abc", {"n": 5}, "fake:v1")
    old = FVDStats(mean=fresh.mean, cov=fresh.cov, n=fresh.n, extractor_id=fresh.extractor_id)
    path.write_bytes(old.to_npz_bytes(meta))
    loaded, stored = FVDStats.from_npz(path)
    assert stored == meta and loaded.features is None
    with pytest.raises(ValueError, match="KVD needs the features"):
        kvd(fresh.features, loaded.features)
    again = holdout_stats(tmp_path, **kw)
    assert len(calls) == 2
    np.testing.assert_array_equal(again.features, fresh.features)
    assert FVDStats.from_npz(path)[0].features is not None  # rewritten in the current layout
    with pytest.raises(ValueError, match=r"features must be \(n, D\)"):
        FVDStats(mean=fresh.mean, cov=fresh.cov, n=fresh.n, extractor_id="x", features=fresh.features[:3])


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
