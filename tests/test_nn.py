"""Tests of `dreamer4.nn`: the block-causal space/time transformer against references.

The central reference is `reference_forward`: the same weights run naively over all T·S
tokens of a sequence at once, head by head, with a per-token-pair mask written from the spec
(same frame / same slot / causal window / group rules) and RoPE written out pair by pair. The
efficient paths (space over (B·T, S), time over (B·S, T), dense over (B, T·S), GQA without
repeated K/V, the soft-cap math path, the KV cache) must all agree with it. Everything is fp32
and tiny (2 shared CPU cores).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from dreamer4.config import TransformerConfig
from dreamer4.nn import Group, TokenLayout, Transformer, attend, attention_mask
from dreamer4.nn.stream import StreamingPass, prune_plan

W, HEADS = 32, 4  # head_dim 8: RoPE pairs split 2/1/1 in dense layers
MODES = {  # name → (temporal_every, temporal_mode), depth 4
    "dense": (1, "dense"),
    "every4-dense": (4, "dense"),
    "every4-time": (4, "time"),
    "every2-time": (2, "time"),
}

ENCODER = {"patches": ["patches"], "latents": ["patches", "latents"]}
DECODER = {"latents": ["latents"], "readout": ["readout", "latents"]}
DYN_GROUPS = [("actions", 1), ("shortcut", 1), ("registers", 2), ("spatial", 3), ("agent", 1)]
DYN_ATTEND = {g: [n for n, _ in DYN_GROUPS if n != "agent"] + [g] for g, _ in DYN_GROUPS}
DYN_ATTEND["agent"] = [n for n, _ in DYN_GROUPS]  # the agent sees all; only the agent sees the agent


def encoder_layout():
    return TokenLayout([Group("patches", 4, (2, 2)), Group("latents", 2)], ENCODER)


def decoder_layout():
    return TokenLayout([Group("latents", 2), Group("readout", 4, (2, 2))], DECODER)


def dynamics_layout():
    return TokenLayout(DYN_GROUPS, DYN_ATTEND)


def make(mode="dense", kv_heads=HEADS, softcap=None, context=3, depth=4, seed=0):
    every, kind = MODES[mode]
    torch.manual_seed(seed)
    model = Transformer(W, depth, HEADS, kv_heads, mlp_ratio=2.0, qk_norm=True, softcap=softcap,
                        temporal_every=every, temporal_mode=kind, context=context)
    # Non-trivial norm gains, so the QK-norm and output-norm paths are exercised.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1:
                p.uniform_(0.5, 2.0)
    return model.eval()


# --------------------------------------------------------------------------- reference


def _rms(x, g, eps=1e-6):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * g


def _sections(hd, kind):
    p = hd // 2
    if kind == "space":
        return {"time": 0, "row": p // 2, "col": p - p // 2}
    if kind == "time":
        return {"time": p, "row": 0, "col": 0}
    t = p // 2
    return {"time": t, "row": (p - t) // 2, "col": p - t - (p - t) // 2}


def _rope_ref(x, pos, kind, base):
    """x (N, heads, hd); pos: dict axis → (N,) positions; pairs (i, i + hd/2)."""
    hd = x.shape[-1]
    p = hd // 2
    angles = torch.zeros(x.shape[0], p, dtype=torch.float64)
    i = 0
    for axis, n in _sections(hd, kind).items():
        for j in range(n):
            angles[:, i] = pos[axis].double() * base ** (-j / n)
            i += 1
    cos, sin = angles.cos().float()[:, None], angles.sin().float()[:, None]
    a, b = x[..., :p], x[..., p:]
    return torch.cat((a * cos - b * sin, b * cos + a * sin), -1)


def reference_forward(model, x, layout, rules=None):
    """Naive full-sequence forward over all T·S tokens with the spec's masks."""
    B, T, S, D = x.shape
    H, Hkv, hd, C = model.heads, model.kv_heads, model.head_dim, model.context
    names = [g.name for g in layout.groups for _ in range(g.size)]
    rows, cols = [], []
    for g in layout.groups:
        for k in range(g.size):
            rows.append(k // g.grid[1] if g.grid else 0)
            cols.append(k % g.grid[1] if g.grid else 0)
    t = torch.arange(T).repeat_interleave(S)
    s = torch.arange(S).repeat(T)
    pos = {"time": t, "row": torch.tensor(rows).repeat(T), "col": torch.tensor(cols).repeat(T)}
    rules = rules or {n: [m.name for m in layout.groups] for n in set(names)}
    group_ok = torch.tensor([[names[b] in rules[names[a]] for b in range(S)] for a in range(S)])
    group_ok = group_ok[s[:, None], s[None, :]]
    window = (t[None, :] <= t[:, None]) & (t[None, :] > t[:, None] - C)
    masks = {"space": (t[:, None] == t[None, :]) & group_ok,
             "time": (s[:, None] == s[None, :]) & window,
             "dense": window & group_ok}
    h = x.reshape(B, T * S, D)
    for blk in model.blocks:
        att = blk.attn
        a = _rms(h, blk.norm1.weight)
        qkv = a @ att.qkv.weight.T
        q = qkv[..., : H * hd].reshape(B, T * S, H, hd)
        k = qkv[..., H * hd : (H + Hkv) * hd].reshape(B, T * S, Hkv, hd)
        v = qkv[..., (H + Hkv) * hd :].reshape(B, T * S, Hkv, hd)
        q, k = _rms(q, att.q_norm.weight), _rms(k, att.k_norm.weight)
        heads = []
        for b in range(B):
            qb, kb = _rope_ref(q[b], pos, blk.kind, model.rope_base), _rope_ref(k[b], pos, blk.kind, model.rope_base)
            out = []
            for head in range(H):
                kv = head // (H // Hkv)
                logits = qb[:, head] @ kb[:, kv].T / math.sqrt(hd)
                if model.softcap is not None:
                    logits = model.softcap * torch.tanh(logits / model.softcap)
                logits = logits.masked_fill(~masks[blk.kind], float("-inf"))
                out.append(logits.softmax(-1) @ v[b, :, kv])
            heads.append(torch.cat(out, -1))
        h = h + torch.stack(heads) @ att.out.weight.T
        m = _rms(h, blk.norm2.weight)
        gate, val = (m @ blk.mlp.w13.weight.T).chunk(2, -1)
        h = h + (F.silu(gate) * val) @ blk.mlp.w2.weight.T
    return _rms(h, model.norm.weight).reshape(B, T, S, D)


@pytest.mark.parametrize("mode", ["dense", "every4-dense", "every2-time"])
@pytest.mark.parametrize("kv_heads", [4, 2, 1])
@pytest.mark.parametrize("softcap", [None, 2.0])
def test_matches_reference(mode, kv_heads, softcap):
    """Efficient reshaped paths == naive all-token attention; T=5 > C=3 exercises the window."""
    model = make(mode, kv_heads, softcap)
    x = torch.randn(2, 5, 6, W)
    with torch.no_grad():
        got = model(x, encoder_layout())
        want = reference_forward(model, x, encoder_layout(), ENCODER)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_layout_without_rules_is_all_to_all():
    model = make("every2-time")
    x = torch.randn(1, 4, 5, W)
    with torch.no_grad():
        torch.testing.assert_close(model(x), reference_forward(model, x, TokenLayout.single(5)), rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- causality


@pytest.mark.parametrize("mode", ["dense", "every4-dense", "every4-time"])
@pytest.mark.parametrize("kv_heads", [4, 2])
def test_causal_in_time(mode, kv_heads):
    model = make(mode, kv_heads, context=8)
    x = torch.randn(2, 6, 6, W)
    with torch.no_grad():
        y = model(x, encoder_layout())
        for t in range(5):
            x2 = x.clone()
            x2[:, t + 1 :] += torch.randn_like(x2[:, t + 1 :])
            y2 = model(x2, encoder_layout())
            torch.testing.assert_close(y2[:, : t + 1], y[:, : t + 1], rtol=0, atol=1e-6)
            assert (y2[:, t + 1 :] - y[:, t + 1 :]).abs().max() > 1e-3  # not vacuous


def test_dense_and_time_differ():
    x = torch.randn(1, 4, 6, W)
    with torch.no_grad():
        dense = make("every4-dense", seed=1)(x, encoder_layout())
        time = make("every4-time", seed=1)(x, encoder_layout())  # same weights, other temporal kind
    assert (dense - time).abs().max() > 1e-3  # both are causal: see test_causal_in_time


def test_sliding_window():
    """With C=2 and one temporal layer, frame t sees t-1 but not t-2."""
    model = make("every4-dense", context=2)
    x = torch.randn(1, 5, 6, W)
    with torch.no_grad():
        y = model(x)
        x2 = x.clone()
        x2[:, 1] += 1.0
        y2 = model(x2)
    assert (y2[:, 2] - y[:, 2]).abs().max() > 1e-3
    torch.testing.assert_close(y2[:, 3:], y[:, 3:], rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- masks


def _changed(model, layout, group, frames=slice(None)):
    """Which groups' outputs change (anywhere in time) when `group`'s inputs change at `frames`."""
    torch.manual_seed(3)
    x = torch.randn(2, 4, layout.size, W)
    x2 = x.clone()
    x2[:, frames, layout.slice(group)] += torch.randn_like(x2[:, frames, layout.slice(group)])
    with torch.no_grad():
        diff = (model(x, layout) - model(x2, layout)).abs()
    return {g.name for g in layout.groups if diff[:, :, layout.slice(g.name)].max() > 1e-6}


@pytest.mark.parametrize("mode", ["dense", "every2-time", "every4-dense"])
def test_group_masks(mode):
    model = make(mode, kv_heads=2, context=4)
    enc, dec, dyn = encoder_layout(), decoder_layout(), dynamics_layout()
    assert _changed(model, enc, "latents") == {"latents"}  # patches never see latents
    assert _changed(model, enc, "patches") == {"patches", "latents"}
    assert _changed(model, dec, "readout") == {"readout"}  # latents see only latents
    assert _changed(model, dec, "latents") == {"latents", "readout"}
    # Isolated agent group: in space and in time, its inputs reach no other group.
    assert _changed(model, dyn, "agent") == {"agent"}
    assert _changed(model, dyn, "agent", frames=slice(0, 1)) == {"agent"}
    assert _changed(model, dyn, "spatial") == {n for n, _ in DYN_GROUPS}


def test_attention_mask_shapes():
    lay = encoder_layout()
    assert attention_mask("space", TokenLayout.single(6), 3, 0, 4) is None
    assert attention_mask("time", lay, 1, 3, 4) is None  # one new frame, full window: nothing masked
    m = attention_mask("dense", lay, 2, 3, 4)
    assert m.shape == (2 * 6, 5 * 6)
    assert not m[:6, 4 * 6 :].any()  # a query at frame 3 cannot see the future frame 4
    assert not m[6:, :6].any()  # a query at frame 4 cannot see frame 0 (window C=4)
    assert m[:6].sum() == m[6:].sum() == 4 * lay.group_mask().sum()


# --------------------------------------------------------------------------- KV cache


@pytest.mark.parametrize("mode", ["dense", "every4-dense", "every4-time", "every2-time"])
@pytest.mark.parametrize("softcap", [None, 2.0])
def test_cache_streaming_equals_full(mode, softcap):
    """Frame by frame with K read-only passes before each write == full pass (T=7 > C=3)."""
    model = make(mode, kv_heads=2, softcap=softcap)
    lay = dynamics_layout()
    x = torch.randn(2, 7, lay.size, W)
    with torch.no_grad():
        full = model(x, lay)
        cache = model.init_cache(2)
        outs = []
        for t in range(x.shape[1]):
            before = [tuple(kv.clone() for kv in (cache.stored(i) or ())) for i in model.temporal_layers]
            state = (cache.frames, cache.pos)
            for _ in range(3):  # e.g. denoising passes: read the cache, never append
                y = model(torch.randn_like(x[:, t : t + 1]), lay, cache=cache)
                assert y.shape == (2, 1, lay.size, W)
            assert (cache.frames, cache.pos) == state
            after = [cache.stored(i) or () for i in model.temporal_layers]
            for b, a in zip(before, after):
                assert len(b) == len(a) and all(torch.equal(u, w) for u, w in zip(b, a))
            read = model(x[:, t : t + 1], lay, cache=cache)
            outs.append(model(x[:, t : t + 1], lay, cache=cache, write=True))
            torch.testing.assert_close(read, outs[-1], rtol=0, atol=0)
        assert cache.frames == model.context - 1 and cache.pos == x.shape[1]
    torch.testing.assert_close(torch.cat(outs, 1), full, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("mode", ["dense", "every2-time"])
def test_cache_prefill_chunks_equal_full(mode):
    """Several frames per cached call (prefill a context, then stream) == full pass."""
    model = make(mode, kv_heads=2)
    lay = encoder_layout()
    x = torch.randn(1, 8, lay.size, W)
    with torch.no_grad():
        full = model(x, lay)
        cache = model.init_cache(1)
        outs = [model(x[:, a:b], lay, cache=cache, write=True) for a, b in ((0, 2), (2, 6), (6, 7), (7, 8))]
    torch.testing.assert_close(torch.cat(outs, 1), full, rtol=1e-4, atol=1e-5)


def test_cache_streaming_bf16_autocast():
    """The cache also streams under bf16 autocast (K/V stored in bf16), close to the full pass."""
    model = make("every2-time", kv_heads=2, softcap=2.0)
    x = torch.randn(1, 5, 6, W)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        full = model(x, encoder_layout())
        cache = model.init_cache(1)
        outs = [model(x[:, t : t + 1], encoder_layout(), cache=cache, write=True) for t in range(5)]
    assert cache.stored(1)[0].dtype == torch.bfloat16
    torch.testing.assert_close(torch.cat(outs, 1), full, rtol=0, atol=5e-2)


def test_cache_keeps_only_temporal_layers_and_window():
    model = make("every2-time", kv_heads=1, context=4)
    cache = model.init_cache(3)
    x = torch.randn(3, 1, 5, W)
    with torch.no_grad():
        for _ in range(6):
            model(x, cache=cache, write=True)
    assert cache.layers == (1, 3) and cache.frames == 3 and cache.pos == 6
    k, v = cache.stored(1)
    assert k.shape == (3, 5, 1, 3, model.head_dim)  # (B, S, Hkv, C - 1, hd) for a time layer
    assert cache.stored(0) is None  # space layer: nothing stored


def test_cache_context_one():
    """C=1: temporal layers see only the current frame; the cache holds nothing."""
    model = make("dense", context=1)
    x = torch.randn(1, 3, 4, W)
    with torch.no_grad():
        full = model(x)
        cache = model.init_cache(1)
        outs = [model(x[:, t : t + 1], cache=cache, write=True) for t in range(3)]
        assert cache.frames == 0 and cache.pos == 3
        torch.testing.assert_close(torch.cat(outs, 1), full, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(full[:, 1:2], model(x[:, 1:2]), rtol=1e-4, atol=1e-5)


def test_cache_errors():
    model = make("dense")
    cache = model.init_cache(2)
    with pytest.raises(RuntimeError, match="no_grad"):
        model(torch.randn(2, 1, 4, W), cache=cache)
    with torch.no_grad():
        with pytest.raises(ValueError, match="batch_size=2"):
            model(torch.randn(3, 1, 4, W), cache=cache)
        model(torch.randn(2, 1, 4, W), cache=cache, write=True)
        with pytest.raises(ValueError, match="layout"):
            model(torch.randn(2, 1, 6, W), encoder_layout(), cache=cache)
        with pytest.raises(ValueError, match="needs a cache"):
            model(torch.randn(2, 1, 4, W), write=True)
        with pytest.raises(ValueError, match="one precision"), torch.autocast("cpu", dtype=torch.bfloat16):
            model(torch.randn(2, 1, 4, W), cache=cache)
        with pytest.raises(ValueError, match="not made by this model"):
            model(torch.randn(2, 1, 4, W), cache=make("every4-dense").init_cache(2))


# --------------------------------------------------------------------------- fast one-frame passes


def _stream_case(mode, softcap, outputs):
    """A GQA model, its layout, the read-out slice, 9 frames of batch 2 (T > C: the ring wraps) and the
    full pass's outputs on them."""
    model = make(mode, kv_heads=2, softcap=softcap)
    lay = dynamics_layout()
    out = None if outputs is None else lay.slice(outputs)
    x = torch.randn(2, 9, lay.size, W)
    with torch.no_grad():
        full = model(x, lay)[:, :, out or slice(None)]
    return model, lay, out, x, full


@pytest.mark.parametrize("mode", ["dense", "every4-dense", "every4-time", "every2-time"])
@pytest.mark.parametrize("softcap", [None, 2.0])
@pytest.mark.parametrize("outputs", [None, "spatial", "agent"])
def test_streaming_pass_equals_full(mode, softcap, outputs):
    """`StreamingPass` (ring-buffer cache, one frame per call) == the full pass, through 3 wrap-arounds of
    the ring (T=9 > C=3), with read passes in between that must leave no trace, write-only passes, the
    agent group's isolation masks, GQA, and only the read-out tokens computed."""
    model, lay, out, x, full = _stream_case(mode, softcap, outputs)
    with torch.no_grad():
        sp = StreamingPass(model, lay, 2, outputs=out)
        for t in range(x.shape[1]):
            for _ in range(2):  # denoising-like read passes on other inputs
                assert sp(torch.randn_like(x[:, t]), write=False).shape == full[:, t].shape
            read = sp(x[:, t], write=False)
            torch.testing.assert_close(read, full[:, t], rtol=1e-4, atol=1e-5)
            if t % 3 == 2:
                assert sp(x[:, t], write=True, output=False) is None
            else:
                torch.testing.assert_close(sp(x[:, t], write=True), read, rtol=0, atol=0)
        assert sp.cache.pos == x.shape[1] and sp.cache.frames == model.context - 1


@pytest.mark.parametrize("mode", ["dense", "every4-dense", "every4-time", "every2-time"])
@pytest.mark.parametrize("softcap", [None, 2.0])
@pytest.mark.parametrize("outputs", [None, "spatial"])
def test_deferred_writes_equal_the_full_pass(mode, softcap, outputs):
    """`defer` (ring of C + 1 slots): a held frame's write runs inside the next read pass, one pass over
    two frames with a validity mask each, or alone at `flush`, or before a write pass — all == the full
    pass, through 3 wrap-arounds (T=9 > C=3), with read passes that must leave no trace."""
    model, lay, out, x, full = _stream_case(mode, softcap, outputs)
    with torch.no_grad():
        sp = StreamingPass(model, lay, 2, outputs=out, defer=True)
        assert sp.cache.ring == model.context + 1
        for t in range(x.shape[1]):
            if t == 6:  # a write pass while a write is held: the held one runs first, alone
                assert sp.pending
                torch.testing.assert_close(sp(x[:, t], write=True), full[:, t], rtol=1e-4, atol=1e-5)
                assert not sp.pending
                continue
            for _ in range(2 if t % 4 else 0):  # denoising-like read passes on other inputs (t = 4: none)
                sp(torch.randn_like(x[:, t]), write=False)
                assert not sp.pending
            torch.testing.assert_close(sp(x[:, t], write=False), full[:, t], rtol=1e-4, atol=1e-5)
            sp.defer(x[:, t])
            assert sp.pending and sp.cache.pos == t + 1
            if t % 3 == 1:
                sp.flush()
                assert not sp.pending and sp.cache.pos == t + 1
        assert sp.cache.pos == x.shape[1] and sp.cache.frames == model.context - 1
    with pytest.raises(RuntimeError, match="defer=True"):
        StreamingPass(model, lay, 2).defer(x[:, 0])


def test_prune_plan_computes_only_what_is_read():
    # tokenizer decoder (space, time) reading the read-outs: the space layer's queries / MLP run on the
    # read-out rows only, and the time layer never sees the latents' slots
    assert prune_plan(("space", "time"), 200, (100, 200)) == ((None, (100, 200)), (None, None))
    # a last space layer: every token stays a key, queries for the read rows only
    assert prune_plan(("time", "space"), 9, (2, 6)) == ((None, None), (None, (2, 6)))
    # dense layers keep every token; nothing is pruned when everything is read
    assert prune_plan(("dense",) * 3, 9, (2, 6)) == ((None, None), (None, None), (None, (2, 6)))
    assert prune_plan(("space", "time"), 9, (0, 9)) == ((None, None), (None, None))
    # two trailing time layers after a space layer
    assert prune_plan(("space", "time", "time"), 9, (6, 9)) == ((None, (6, 9)), (None, None), (None, None))


def test_streaming_pass_reads_weights_changed_in_place():
    """Weights (QK-norm gains included, folded into the RoPE tables) changed in place between frames are
    used from the next frame on, as by `Transformer.forward`; the state_dict is untouched."""
    model = make("every2-time", kv_heads=2, softcap=2.0)
    keys = list(model.state_dict())
    lay = decoder_layout()
    x = torch.randn(1, 6, lay.size, W)
    with torch.no_grad():
        cache, sp = model.init_cache(1), StreamingPass(model, lay, 1)
        for t in range(x.shape[1]):
            if t == 3:
                model.blocks[1].attn.q_norm.weight.mul_(1.5)
                model.blocks[0].mlp.w13.weight.mul_(0.7)
            ref = model(x[:, t:t + 1], lay, cache=cache, write=True)[:, 0]
            torch.testing.assert_close(sp(x[:, t], write=True), ref, rtol=1e-4, atol=1e-5)
    assert list(model.state_dict()) == keys


def test_streaming_pass_errors():
    model = make("every2-time")
    sp = StreamingPass(model, encoder_layout(), 2)
    with torch.no_grad():
        with pytest.raises(ValueError, match=r"x must be \(B=2, S=6, D=32\)"):
            sp(torch.randn(1, 6, W), write=True)
        with pytest.raises(ValueError, match="write the cache, return outputs, or both"):
            sp(torch.randn(2, 6, W), write=False, output=False)
    with pytest.raises(ValueError, match="contiguous slice"):
        StreamingPass(model, encoder_layout(), 1, outputs=slice(0, 6, 2))
    with pytest.raises(RuntimeError, match="inference_mode"):
        sp(torch.randn(2, 6, W), write=True)


# --------------------------------------------------------------------------- attention core


def _naive_attention(q, k, v, mask, softcap):
    """Loop over heads; query head h uses KV head h // G."""
    H, Hkv, hd = q.shape[1], k.shape[1], q.shape[-1]
    out = []
    for h in range(H):
        logits = q[:, h] @ k[:, h // (H // Hkv)].transpose(-1, -2) / math.sqrt(hd)
        if softcap is not None:
            logits = softcap * torch.tanh(logits / softcap)
        if mask is not None:
            logits = logits.masked_fill(~mask, float("-inf"))
        out.append(logits.softmax(-1) @ v[:, h // (H // Hkv)])
    return torch.stack(out, 1)


@pytest.mark.parametrize("kv_heads", [4, 2, 1])
@pytest.mark.parametrize("softcap", [None, 0.5, 30.0])
def test_attend_matches_naive(kv_heads, softcap):
    torch.manual_seed(0)
    q = torch.randn(3, 4, 7, 8) * 3  # large logits so the cap binds
    k, v = torch.randn(3, kv_heads, 9, 8) * 3, torch.randn(3, kv_heads, 9, 8)
    mask = torch.rand(7, 9) > 0.3
    mask[:, 0] = True
    for m in (None, mask):
        torch.testing.assert_close(attend(q, k, v, m, softcap), _naive_attention(q, k, v, m, softcap),
                                   rtol=1e-5, atol=1e-5)


def test_softcap_none_is_sdpa_and_mha():
    """cap=None is plain SDPA; with kv_heads == heads it equals torch's multi-head attention."""
    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(16, 2, bias=False, batch_first=True).eval()
    x = torch.randn(2, 5, 16)
    mask = torch.ones(5, 5, dtype=torch.bool).tril()
    with torch.no_grad():
        want, _ = mha(x, x, x, attn_mask=~mask, need_weights=False)  # torch: True = masked out
        q, k, v = (x @ w.T for w in mha.in_proj_weight.chunk(3))
        split = lambda t: t.view(2, 5, 2, 8).transpose(1, 2)  # noqa: E731
        o = attend(split(q), split(k), split(v), mask, None)
        got = o.transpose(1, 2).reshape(2, 5, 16) @ mha.out_proj.weight.T
        sdpa = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert torch.equal(o, sdpa)


def test_softcap_changes_outputs():
    x = torch.randn(1, 3, 6, W)
    with torch.no_grad():
        capped = make("dense", softcap=0.5)(x)
        plain = make("dense", softcap=None)(x)
    assert (capped - plain).abs().max() > 1e-3


# --------------------------------------------------------------------------- misc


def test_bf16_autocast_close_to_fp32():
    model = make("every2-time", kv_heads=2, softcap=2.0)
    x = torch.randn(2, 4, 6, W)
    with torch.no_grad():
        ref = model(x, encoder_layout())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(x, encoder_layout())
    assert low.dtype == torch.float32  # the residual stream and the final norm stay fp32
    assert (low - ref).abs().max() < 0.1 * ref.abs().max()


def test_backward_runs_all_modes():
    for mode in MODES:
        model = make(mode, kv_heads=2, softcap=2.0).train()
        model(torch.randn(1, 3, 6, W), encoder_layout()).square().mean().backward()
        assert all(p.grad is not None for p in model.parameters())


def test_from_config_and_size():
    cfg = TransformerConfig(width=32, depth=4, heads=4, kv_heads=2, temporal_every=4, context=5)
    model = Transformer.from_config(cfg)
    assert model.kinds == ("space", "space", "space", "dense") and model.temporal_layers == (3,)
    assert model.softcap == cfg.softcap and model.context == 5
    hidden = model.blocks[0].mlp.hidden
    per_layer = 32 * (4 + 2 * 2) * 8 + 32 * 32 + 3 * 32 * hidden + 2 * 32 + 2 * 8
    assert model.num_params() == 4 * per_layer + 32
    S, T = 6, 5
    window = (1 + 2 + 3 + 4 + 5) / 5
    attention = 3 * 4 * 32 * S + 4 * 32 * window * S  # 4·H·hd·keys per layer
    matmul = 2 * 4 * (32 * (4 + 2 * 2) * 8 + 32 * 32 + 3 * 32 * hidden)
    assert model.flops_per_token(S, T) == pytest.approx(matmul + attention)
    assert model.flops_per_token(S) > model.flops_per_token(S, 1)


def test_errors_name_the_value():
    with pytest.raises(ValueError, match="kv_heads=3 must divide heads=4"):
        Transformer(32, 2, 4, 3)
    with pytest.raises(ValueError, match="heads=5 must divide width=32"):
        Transformer(32, 2, 5, 5)
    with pytest.raises(ValueError, match="temporal_every=4 > depth=2"):
        Transformer(32, 2, 4, 4, temporal_every=4)
    with pytest.raises(ValueError, match="temporal_mode='time'"):
        Transformer(32, 2, 4, 4, temporal_mode="time")
    with pytest.raises(ValueError, match="temporal_mode='axial'"):
        Transformer(32, 2, 4, 4, temporal_mode="axial")
    model = Transformer(32, 1, 4, 4)
    with pytest.raises(ValueError, match=r"\(B, T, S, D=32\), got \(2, 6, 32\)"):
        model(torch.randn(2, 6, 32))
    with pytest.raises(ValueError, match=r"got \(1, 2, 6, 16\)"):
        model(torch.randn(1, 2, 6, 16))
    with pytest.raises(ValueError, match="S=5 tokens per frame but the layout has 6"):
        model(torch.randn(1, 2, 5, 32), encoder_layout())
    with pytest.raises(ValueError, match="unknown group 'latent'"):
        TokenLayout([("patches", 4), ("latents", 2)], {"patches": ["patches"], "latents": ["latent"]})
    with pytest.raises(ValueError, match="no entry for group"):
        TokenLayout([("patches", 4), ("latents", 2)], {"patches": ["patches"]})
    with pytest.raises(ValueError, match="must attend to itself"):
        TokenLayout([("patches", 4), ("latents", 2)], {"patches": ["patches"], "latents": ["patches"]})
    with pytest.raises(ValueError, match=r"grid=\(2, 3\) does not hold size=4"):
        Group("patches", 4, (2, 3))
