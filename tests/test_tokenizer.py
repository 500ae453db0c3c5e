"""Causal tokenizer: causality, attention-mask rules, streaming = batch, loss math, MAE,
LPIPS wrapper (offline, pretrained/random trunk), paper-size instantiation on `meta`."""

import dataclasses
import math

import pytest
import torch

from dreamer4.config import TokenizerConfig
from dreamer4.config_load import load_config
from dreamer4.metrics.perceptual import ALEXNET_FILE, LPIPS
from dreamer4.tokenizer import Tokenizer, to_uint8
from dreamer4.train.loop import RunningRMS, learning_rate, weighted_sum


def smoke_cfg(**kw) -> TokenizerConfig:
    return dataclasses.replace(load_config("smoke").tokenizer, **kw)


def aligned_cfg(**kw) -> TokenizerConfig:
    """The small profile's structure at smoke size: patch 7 + pad, patch-aligned latents, space +
    time layers (context 4, as the smoke tests expect)."""
    space_time = dict(width=32, depth=2, heads=2, kv_heads=2, temporal_every=2, temporal_mode="time", context=4)
    base = load_config("smoke").tokenizer
    return dataclasses.replace(base, patch=7, pad=(6, 6), num_latents=100, bottleneck_dim=4,
                               latent_layout="patch_aligned",
                               encoder=dataclasses.replace(base.encoder, **space_time),
                               decoder=dataclasses.replace(base.decoder, **space_time), **kw)


@pytest.fixture(scope="module", params=["smoke", "aligned"])
def tok(request):
    torch.manual_seed(0)
    model = Tokenizer(smoke_cfg() if request.param == "smoke" else aligned_cfg()).eval()
    # Non-zero read-out so reconstructions depend on the decoder (it starts at zero by design).
    torch.nn.init.normal_(model.to_pixels.weight, std=0.02)
    return model


def test_small_profile_structure():
    cfg = load_config("small").tokenizer
    t = Tokenizer(cfg)
    assert t.grid == (10, 10) and t.num_latents == t.num_patches == 100
    assert t.encoder.kinds == ("space", "time") and t.decoder.kinds == ("space", "time")
    assert cfg.encoder.context == cfg.seq_len, "train on clips as long as the context (no unseen offsets)"


def frames(B=2, T=6, size=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, T, size, size, 3), dtype=torch.uint8, generator=g)


# --------------------------------------------------------------------------- causality


@torch.no_grad()
def test_future_frames_change_nothing_before(tok):
    x = frames()
    z, r = tok.encode(x), tok.decode(tok.encode(x))
    for t in range(x.shape[1] - 1):
        y = x.clone()
        y[:, t + 1:] = 255 - y[:, t + 1:]  # change every frame after t
        zy = tok.encode(y)
        torch.testing.assert_close(zy[:, : t + 1], z[:, : t + 1], rtol=0, atol=1e-6)
        torch.testing.assert_close(tok.decode(zy)[:, : t + 1], r[:, : t + 1], rtol=0, atol=1e-6)
        assert not torch.allclose(zy[:, t + 1], z[:, t + 1]), "frame t+1's latents must depend on frame t+1"
    # ... and the decoder is causal on its own: changing z at t+1 leaves frames ≤ t alone.
    z2 = z.clone()
    z2[:, 3:] = -z2[:, 3:]
    torch.testing.assert_close(tok.decode(z2)[:, :3], r[:, :3], rtol=0, atol=1e-6)


@torch.no_grad()
def test_past_is_used_within_the_context(tok):
    """Block-causal: latents at t depend on frame t-1 (context 4 in smoke) but not on t-4."""
    x = frames(T=5)
    z = tok.encode(x)
    y = x.clone()
    y[:, 3] = 255 - y[:, 3]
    assert not torch.allclose(tok.encode(y)[:, 4], z[:, 4])
    y = x.clone()
    y[:, 0] = 255 - y[:, 0]  # outside frame 4's window of C=4 frames (1..4)
    torch.testing.assert_close(tok.encode(y)[:, 4], z[:, 4], rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- mask rules


@torch.no_grad()
def test_encoder_mask_rules(tok):
    """Encoder: patches attend to patches only; latents attend to patches and latents."""
    x = tok._encoder_tokens(frames(T=3).float() / 255, mask=False)
    P = tok.enc_layout.slice("patches")
    L = tok.enc_layout.slice("latents")
    h = tok.encoder(x, tok.enc_layout)
    y = x.clone()
    y[:, :, L] += torch.randn_like(y[:, :, L])  # perturb the latent inputs of every frame
    hy = tok.encoder(y, tok.enc_layout)
    torch.testing.assert_close(hy[:, :, P], h[:, :, P], rtol=0, atol=1e-6)  # patches never see latents
    assert not torch.allclose(hy[:, :, L], h[:, :, L])
    y = x.clone()
    y[:, 0, P] += torch.randn_like(y[:, 0, P])  # perturb the patches of frame 0 only
    hy = tok.encoder(y, tok.enc_layout)
    assert not torch.allclose(hy[:, 0, L], h[:, 0, L]), "latents must read the patches"
    assert not torch.allclose(hy[:, 1, P], h[:, 1, P]), "patches see past patches (block-causal)"


@torch.no_grad()
def test_decoder_mask_rules(tok):
    """Decoder: latents attend to latents only; read-outs attend to read-outs and latents."""
    x = tok._decoder_tokens(tok.encode(frames(T=3)))
    L = tok.dec_layout.slice("latents")
    R = tok.dec_layout.slice("readout")
    h = tok.decoder(x, tok.dec_layout)
    y = x.clone()
    y[:, :, R] += torch.randn_like(y[:, :, R])
    hy = tok.decoder(y, tok.dec_layout)
    torch.testing.assert_close(hy[:, :, L], h[:, :, L], rtol=0, atol=1e-6)  # latents never see read-outs
    y = x.clone()
    y[:, 0, L] += torch.randn_like(y[:, 0, L])
    hy = tok.decoder(y, tok.dec_layout)
    assert not torch.allclose(hy[:, 0, R], h[:, 0, R]), "read-outs must read the latents"
    assert not torch.allclose(hy[:, 1, L], h[:, 1, L]), "latents see past latents (block-causal)"


@torch.no_grad()
def test_reconstruction_flows_only_through_the_bottleneck(tok):
    x = frames(T=2)
    z = tok.encode(x)
    assert z.shape == (2, 2, tok.num_latents, tok.bottleneck_dim)
    assert z.abs().max() < 1, "tanh bottleneck"
    torch.testing.assert_close(tok.decode(z), tok.decode(tok.encode(x.clone())))


# --------------------------------------------------------------------------- streaming


@torch.no_grad()
def test_streaming_equals_batch_fp32(tok):
    x = frames(B=2, T=7)  # longer than the smoke context (4): the window slides
    z = tok.encode(x)
    r = tok.decode(z)
    cache = tok.init_cache(2)
    zs, rs = [], []
    for t in range(x.shape[1]):
        zs.append(tok.encode_step(x[:, t], cache))
        rs.append(tok.decode_step(zs[-1], cache))
    torch.testing.assert_close(torch.stack(zs, 1), z, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(torch.stack(rs, 1), r, rtol=1e-4, atol=1e-5)
    # Decoding latents that were not produced by streaming (e.g. generated ones) works too.
    dec = tok.decoder.init_cache(2)
    torch.testing.assert_close(torch.stack([tok.decode_step(z[:, t], dec) for t in range(7)], 1), r,
                               rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_decode_stream_equals_decode_step(tok):
    """The fast decoder (`DecodeStream`: ring-buffer cache, read-out tokens only in the last layer)
    frame by frame == `decode_step`, past the context window (7 > 4), context frames fed without output."""
    z = tok.encode(frames(B=2, T=7))
    ref_cache, ds = tok.decoder.init_cache(2), tok.decode_stream(2)
    for t in range(z.shape[1]):
        ref = tok.decode_step(z[:, t], ref_cache)
        if t < 2:
            assert ds(z[:, t], output=False) is None
        else:
            torch.testing.assert_close(ds(z[:, t]), ref, rtol=1e-4, atol=1e-5)
    assert ds.pass_.cache.pos == 7


# --------------------------------------------------------------------------- shapes / padding


@torch.no_grad()
def test_padding_and_float_inputs():
    torch.manual_seed(0)
    t = Tokenizer(smoke_cfg(patch=7, pad=(6, 6))).eval()
    assert t.grid == (10, 10) and t.num_patches == 100
    x = frames(B=1, T=2)
    p = t.patchify(x.float() / 255)
    torch.testing.assert_close(t.unpatchify(p), x.float() / 255)  # pad then crop is lossless
    torch.testing.assert_close(t.encode(x), t.encode(x.float() / 255))
    assert t.decode(t.encode(x)).shape == x.shape
    assert to_uint8(torch.tensor([-0.2, 0.5, 1.3])).tolist() == [0, 128, 255]


def test_config_rejects_bad_patch():
    with pytest.raises(ValueError, match="patch"):
        smoke_cfg(patch=7)


# --------------------------------------------------------------------------- MAE


def test_mae_masking_only_when_asked(tok):
    x = frames(T=2)
    torch.manual_seed(1)
    a = tok._encoder_tokens(x.float() / 255, mask=True)
    b = tok._encoder_tokens(x.float() / 255, mask=False)
    dropped = (a[:, :, : tok.num_patches] - b[:, :, : tok.num_patches]).abs().sum(-1) > 0
    assert dropped.any() and not dropped.all()
    # Masked tokens are exactly mask embedding + position embedding.
    expect = (tok.mask_token + tok.patch_pos).expand_as(a[:, :, : tok.num_patches])
    torch.testing.assert_close(a[:, :, : tok.num_patches][dropped], expect[dropped])
    with torch.no_grad():
        torch.testing.assert_close(tok.encode(x), tok.encode(x))  # inference is deterministic


def test_mae_ratio_is_uniform_per_image():
    """Per image p ~ U(0, mask_prob_max): the masked share's mean is mask_prob_max / 2."""
    torch.manual_seed(0)
    t = Tokenizer(smoke_cfg(patch=8, mask_prob_max=0.9))
    x = torch.zeros(64, 8, 64, 64, 3)
    with torch.no_grad():
        a = t._encoder_tokens(x, mask=True)[:, :, : t.num_patches]
        b = t._encoder_tokens(x, mask=False)[:, :, : t.num_patches]
    share = ((a - b).abs().sum(-1) > 0).float().mean(-1)  # (64, 8) per image
    assert abs(share.mean().item() - 0.45) < 0.02
    assert share.max() > 0.75 and share.min() < 0.1


# --------------------------------------------------------------------------- loss math


def test_loss_terms_match_hand_computation(tok):
    x = frames(T=2)
    terms = tok.loss(x, mask=False)
    with torch.no_grad():
        r = tok.decode(tok.encode(x))
    assert set(terms) == {"mse"}
    torch.testing.assert_close(terms["mse"], ((r - x.float() / 255) ** 2).mean())


def test_running_rms_normalisation_by_hand():
    norm = RunningRMS(("mse", "lpips"), rate=0.1)
    seq = [(4.0, 0.5), (2.0, 0.25), (1.0, 1.0)]
    m = [0.0, 0.0]
    for k, (a, b) in enumerate(seq, start=1):
        out = norm({"mse": torch.tensor(a, requires_grad=True), "lpips": torch.tensor(b)})
        for i, v in enumerate((a, b)):
            m[i] = 0.9 * m[i] + 0.1 * v * v
        rms = [math.sqrt(mi / (1 - 0.9 ** k)) for mi in m]
        assert out["mse"].item() == pytest.approx(a / rms[0], rel=1e-6)
        assert out["lpips"].item() == pytest.approx(b / rms[1], rel=1e-6)
    assert out["mse"].requires_grad  # the scale is detached, the term is not
    out["mse"].backward()
    # First update normalises to exactly 1; eval mode leaves the estimate alone.
    fresh = RunningRMS(("a",), rate=0.01)
    assert fresh({"a": torch.tensor(3.0)})["a"].item() == pytest.approx(1.0)
    fresh.eval()
    assert fresh({"a": torch.tensor(6.0)})["a"].item() == pytest.approx(2.0)
    # The weighted sum is eq:tok's MSE + 0.2 LPIPS with checked key sets.
    total = weighted_sum({"mse": torch.tensor(1.0), "lpips": torch.tensor(2.0)}, {"mse": 1.0, "lpips": 0.2})
    assert total.item() == pytest.approx(1.4)
    with pytest.raises(AssertionError):
        weighted_sum({"mse": torch.tensor(1.0)}, {"mse": 1.0, "lpips": 0.2})


def test_running_rms_state_is_checkpointed():
    a = RunningRMS(("x",), rate=0.5)
    a({"x": torch.tensor(2.0)})
    b = RunningRMS(("x",), rate=0.5)
    b.load_state_dict(a.state_dict())
    assert b.rms() == a.rms()


def test_learning_rate_schedule():
    o = load_config("smoke", overrides=["optim.lr=1.0", "optim.warmup_steps=4", "optim.min_lr_ratio=0.1"]).optim
    assert [learning_rate(o, s, 0.0) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert learning_rate(o, 10, 0.0) == pytest.approx(1.0)
    assert learning_rate(o, 10, 0.5) == pytest.approx(0.55)
    assert learning_rate(o, 10, 1.0) == pytest.approx(0.1)
    assert learning_rate(o, 10, 2.0) == pytest.approx(0.1)


# --------------------------------------------------------------------------- LPIPS


def test_lpips_random_trunk_offline(monkeypatch, tmp_path):
    torch.hub.set_dir(str(tmp_path))  # an empty hub cache
    try:
        import torchvision.models._api as api

        def no_network(*a, **k):
            raise AssertionError("LPIPS tried to download weights")

        monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_network)
        monkeypatch.setattr(api.WeightsEnum, "get_state_dict", no_network)
        with pytest.warns(UserWarning, match="randomly initialised"):
            m = LPIPS()
        assert m.backbone == "random"
        m2 = LPIPS("random")  # the random trunk is seeded: one function everywhere
        for p, q in zip(m.parameters(), m2.parameters()):
            assert torch.equal(p, q)
        x = torch.rand(3, 64, 64, 3, requires_grad=True)
        d = m(x, torch.rand(3, 64, 64, 3))
        assert d.shape == (3,) and (d > 0).all()
        assert m(x, x).abs().max() < 1e-6
        d.sum().backward()
        assert x.grad is not None and not any(p.requires_grad for p in m.parameters())
        with pytest.raises(FileNotFoundError):
            LPIPS("pretrained")
    finally:
        torch.hub.set_dir(str(tmp_path / "unused"))


def test_lpips_pretrained_trunk_from_hub_cache(tmp_path):
    import torchvision

    ref = torchvision.models.alexnet(weights=None)
    (tmp_path / "checkpoints").mkdir()
    torch.save(ref.state_dict(), tmp_path / "checkpoints" / ALEXNET_FILE)
    old = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path))
    try:
        m = LPIPS()
    finally:
        torch.hub.set_dir(old)
    assert m.backbone == "pretrained"
    torch.testing.assert_close(getattr(m.net.net.slice1, "0").weight, ref.features[0].weight)
    torch.testing.assert_close(getattr(m.net.net.slice5, "10").weight, ref.features[10].weight)


# --------------------------------------------------------------------------- paper size


def test_paper_profile_on_meta():
    cfg = load_config("paper").tokenizer
    with torch.device("meta"):
        t = Tokenizer(cfg)
    assert t.grid == (24, 40) and t.num_patches == 960  # 360×640 padded to 384×640, patch 16
    assert (t.num_latents, t.bottleneck_dim) == (512, 16)
    n = t.num_params()
    assert 380e6 <= n <= 420e6, f"paper tokenizer has ≈400M parameters, got {n / 1e6:.1f}M"
    assert next(t.parameters()).device.type == "meta"


@torch.no_grad()
@pytest.mark.parametrize("layout", ["patch_grid", "patch_aligned"])
def test_latents_on_the_patch_grid(layout):
    """latent i sits at patch i's RoPE position; the attend rules are unchanged."""
    torch.manual_seed(0)
    t = Tokenizer(smoke_cfg(patch=16, num_latents=16, latent_layout=layout)).eval()
    pos = t.enc_layout.grid_positions()
    P = t.enc_layout.slice("patches")
    L = t.enc_layout.slice("latents")
    assert torch.equal(pos[P], pos[L]) and torch.equal(t.dec_layout.grid_positions()[t.dec_layout.slice("readout")], pos[P])
    x = t._encoder_tokens(frames(T=2).float() / 255, mask=False)
    y = x.clone()
    y[:, :, L] += 1.0
    torch.testing.assert_close(t.encoder(y, t.enc_layout)[:, :, P], t.encoder(x, t.enc_layout)[:, :, P],
                               rtol=0, atol=1e-6)
    torch.nn.init.normal_(t.to_pixels.weight, std=0.02)
    z = t.encode(frames(T=2))
    z2 = z.clone()
    z2[:, :, 3] = -z2[:, :, 3]  # latent 3 only
    d = (t.decode(z2) - t.decode(z)).abs().amax(dim=(0, 1, 4))  # (H, W) influence map
    assert d.max() > 0
    with pytest.raises(ValueError, match=layout):
        Tokenizer(smoke_cfg(num_latents=8, latent_layout=layout))


@torch.no_grad()
def test_patch_aligned_inputs():
    """patch_aligned: latent i's input = latent token i + patch i's (masked) input token."""
    torch.manual_seed(0)
    t = Tokenizer(smoke_cfg(patch=16, num_latents=16, latent_layout="patch_aligned"))
    x = t._encoder_tokens(frames(T=1).float() / 255, mask=False)
    P, L = t.enc_layout.slice("patches"), t.enc_layout.slice("latents")
    torch.testing.assert_close(x[:, :, L], x[:, :, P] + t.latent_tokens)
    z = torch.rand(2, 1, 16, 8) * 2 - 1
    y = t._decoder_tokens(z)
    Ld, R = t.dec_layout.slice("latents"), t.dec_layout.slice("readout")
    torch.testing.assert_close(y[:, :, R], y[:, :, Ld] + t.readout_tokens)
