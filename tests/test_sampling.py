"""Interactive sampling: pass counts, cache vs recompute, policy loop, context rules, errors — on the
eager reference path and the fast path (`DynamicsStream`: ring-buffer cache, fused passes; compiled in
one smoke-sized test, fused eagerly elsewhere so the suite does not depend on a compiler)."""

import dataclasses
import shutil
import warnings

import pytest
import torch

from dreamer4.config import ObjectiveConfig, SamplingConfig, TransformerConfig
from dreamer4.errors import ConfigError
import dreamer4.nn.stream as stream
from dreamer4.dynamics import DynamicsModel, DynamicsStream
from dreamer4.sampling import InteractiveSampler, StreamDecoder, snap_signal

NB, DB = 8, 8


def tiny(mode="time", every=2, context=4, space="crafter", seed=0, context_skip=False, depth=2):
    torch.manual_seed(seed)
    tc = TransformerConfig(width=32, depth=depth, heads=2, kv_heads=1, temporal_every=every, temporal_mode=mode,
                           context=context)
    model = DynamicsModel(latent_tokens=NB, latent_dim=DB, k_max=64, spatial_tokens=4, registers=1,
                          action_space=space, transformer=tc, context_skip=context_skip).eval()
    with torch.no_grad():  # random, non-trivial weights (the head is zero-initialised)
        for p in model.parameters():
            p.normal_(0, 0.3)
    return model


def sampler(model, steps=4, mean=False, fast=True, compile=False, **objective):
    return InteractiveSampler(model, dataclasses.replace(ObjectiveConfig(), **objective),
                              SamplingConfig(steps=steps, mean=mean, fast=fast, compile=compile))


class PassCounter:
    """Counts passes, whether each wrote to the cache, and the (τ, d) fed: eager passes through hooks on
    the model, fast ones by wrapping `DynamicsStream.__call__` and `.defer` (a deferred write counts
    where it is asked for: `test_deferred_writes_fuse_into_the_next_frames_first_pass` counts the
    transformer passes that run)."""

    def __init__(self, model, monkeypatch=None):
        self.writes = []
        self.inputs = []
        model.transformer.register_forward_pre_hook(self.hook, with_kwargs=True)
        model.register_forward_pre_hook(self.model_hook, with_kwargs=True)
        if monkeypatch is not None:
            call = DynamicsStream.__call__

            def counted(st, z, tau, d, write=False, output=True):
                self.writes.append(write)
                self.inputs.append((torch.tensor(tau), torch.tensor(d)))
                return call(st, z, tau, d, write, output)

            monkeypatch.setattr(DynamicsStream, "__call__", counted)
            defer = DynamicsStream.defer

            def deferred(st, z, tau, d):
                self.writes.append(True)
                self.inputs.append((torch.tensor(tau), torch.tensor(d)))
                return defer(st, z, tau, d)

            monkeypatch.setattr(DynamicsStream, "defer", deferred)

    def hook(self, module, args, kwargs):
        self.writes.append(bool(kwargs.get("write", False)))

    def model_hook(self, module, args, kwargs):
        self.inputs.append((args[1].clone(), args[2].clone()))


def gen(seed=1):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("steps", [1, 2, 4])
def test_exactly_k_passes_plus_one_cache_write_per_frame(steps, fast, monkeypatch):
    model = tiny()
    count = PassCounter(model, monkeypatch if fast else None)
    s = sampler(model, steps, fast=fast)
    s.generate(5, policy=lambda z, t: t % 17, generator=gen())
    assert s.path == ("fused" if fast else "eager")
    assert len(count.writes) == 5 * (steps + 1)
    per_frame = [count.writes[i:i + steps + 1] for i in range(0, len(count.writes), steps + 1)]
    assert all(f == [False] * steps + [True] for f in per_frame)
    # with context: eagerly one prefill write pass for all context frames (the fast path writes them
    # frame by frame), then K + 1 per frame
    count.writes.clear()
    s.generate(3, context=torch.zeros(1, 2, NB, DB), generator=gen())
    assert count.writes == [True] * (2 if fast else 1) + ([False] * steps + [True]) * 3


@pytest.mark.parametrize("fast", [False, True])
def test_signal_levels_and_step_sizes_fed_to_the_model(fast, monkeypatch):
    model = tiny()
    count = PassCounter(model, monkeypatch if fast else None)
    sampler(model, 4, fast=fast).generate(1, generator=gen())
    taus = [float(t) for t, _ in count.inputs]
    ds = [float(d) for _, d in count.inputs]
    assert taus == [0.0, 0.25, 0.5, 0.75, 58 / 64]  # K steps from noise, then the context write
    assert ds == [0.25] * 4 + [1 / 64]
    # diffusion forcing never saw d ≠ d_min: it is told d_min whatever K
    count.inputs.clear()
    sampler(model, 4, shortcut=False, fast=fast).generate(1, generator=gen())
    assert [float(d) for _, d in count.inputs] == [1 / 64] * 5


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("prediction", ["x", "v"])
def test_mean_prediction_is_one_pass_at_d_min_returning_the_clean_estimate(prediction, fast, monkeypatch):
    model = tiny()
    count = PassCounter(model, monkeypatch if fast else None)
    s = sampler(model, 1, mean=True, prediction=prediction, fast=fast)
    out = s.generate(1, generator=gen(2))["z"]
    assert [(float(t), float(d)) for t, d in count.inputs] == [(0.0, 1 / 64), (58 / 64, 1 / 64)]
    noise = torch.randn(1, 1, NB, DB, generator=gen(2))  # the sampler's first draw
    pred = model(noise, torch.zeros(1, 1), torch.full((1, 1), 1 / 64)).pred
    want = pred if prediction == "x" else noise + pred  # ẑ1 = z0 + v̂ at τ = 0
    torch.testing.assert_close(out, want, rtol=1e-4, atol=1e-5)
    with pytest.raises(ConfigError, match="sampling.mean=true is one pass per frame; set sampling.steps=1"):
        SamplingConfig(steps=4, mean=True)


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("mode,every,skip", [("dense", 1, False), ("time", 2, False), ("dense", 2, False),
                                             ("time", 2, True)])
@pytest.mark.parametrize("prediction", ["x", "v"])
def test_cached_generation_equals_uncached(mode, every, skip, prediction, fast):
    """KV cache (eager) and ring buffer (fast) == recomputing everything: 3 context + 6 generated frames
    at context C = 4, so the window slides and the fast path's ring wraps around twice."""
    model = tiny(mode, every, context=4, context_skip=skip)
    s = sampler(model, 2, prediction=prediction, fast=fast)
    ctx = torch.rand(1, 3, NB, DB) * 2 - 1
    ctx_a = torch.tensor([[0, 5, 16]])
    policy = lambda z, t: int(z.abs().sum() * 1000) % 17  # depends on the frame just made
    a = s.generate(6, context=ctx, context_action=ctx_a, policy=policy, generator=gen(3))
    b = s.generate_uncached(6, context=ctx, context_action=ctx_a, policy=policy, generator=gen(3))
    assert a["z"].shape == (1, 6, NB, DB)
    torch.testing.assert_close(a["z"], b["z"], rtol=1e-4, atol=1e-5)
    # and without context (the start frame is generated), batch 2
    a = s.generate(5, batch_size=2, generator=gen(4))
    b = s.generate_uncached(5, batch_size=2, generator=gen(4))
    torch.testing.assert_close(a["z"], b["z"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("fast", [False, True])
def test_keyboard_mouse_generation_with_a_policy(fast):
    model = tiny(space="keyboard_mouse")
    s = sampler(model, 2, fast=fast)

    def policy(z, t):
        return {"keys": (torch.arange(23) % (t + 2) == 0).long(), "mouse": (7 * t) % 121}

    a = s.generate(4, policy=policy, generator=gen(5))
    b = s.generate_uncached(4, policy=policy, generator=gen(5))
    torch.testing.assert_close(a["z"], b["z"], rtol=1e-4, atol=1e-5)
    assert a["action"][0] is None and a["action"][1]["mouse"] == 0


def test_policy_sees_each_frame_just_made_and_decoder_runs_per_frame():
    model = tiny()
    seen, decoded = [], []

    def policy(z, t):
        seen.append((t, z.clone()))
        return 3

    def decode(z):
        decoded.append(z.clone())
        return torch.zeros(z.shape[0], 1, 16, 16, 3)

    s = InteractiveSampler(model, ObjectiveConfig(), SamplingConfig(steps=2, compile=False), decode=decode)
    out = s.generate(4, policy=policy, generator=gen(), decode=True)
    assert [t for t, _ in seen] == [0, 1, 2]  # no call after the last frame
    for t, z in seen:
        torch.testing.assert_close(z, out["z"][:, t])
    assert len(decoded) == 4 and out["pixels"].shape == (1, 4, 16, 16, 3)


def test_fixed_actions_and_reproducibility():
    model = tiny()
    s = sampler(model, 2)
    acts = torch.tensor([[1, 2, 3, 4]])
    a = s.generate(4, actions=acts, generator=gen(7))
    b = s.generate(4, actions=acts, generator=gen(7))
    c = s.generate(4, actions=torch.tensor([[1, 2, 9, 4]]), generator=gen(7))
    assert torch.equal(a["z"], b["z"])
    torch.testing.assert_close(a["z"][:, :2], c["z"][:, :2])
    assert not torch.allclose(a["z"][:, 2:], c["z"][:, 2:])


def test_context_signal_default_is_ten_percent_noise_snapped_to_the_grid():
    assert SamplingConfig().context_signal == 0.9
    s = sampler(tiny())
    assert s.context_signal == 58 / 64 == snap_signal(0.9, 64)
    assert InteractiveSampler(tiny(), ObjectiveConfig(), SamplingConfig(compile=False),
                              context_signal=1.0).context_signal == 1.0


def test_bad_inputs_are_clear_errors():
    model = tiny(context=4)
    with pytest.raises(ValueError, match=r"K=3 must divide objective.k_max=64"):
        sampler(model, 3)
    s = sampler(model)
    with pytest.raises(ValueError, match=r"context of 4 frames .* at most C − 1 = 3 .* context C = 4"):
        s.generate(2, context=torch.zeros(1, 4, NB, DB))
    with pytest.raises(ValueError, match=r"action value 17 outside action space 'crafter'"):
        s.generate(3, policy=lambda z, t: 17, generator=gen())
    with pytest.raises(ValueError, match="either a policy or a fixed action sequence"):
        s.generate(2, policy=lambda z, t: 0, actions=torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="no decoder"):
        s.generate(2, decode=True)
    with pytest.raises(RuntimeError, match="reset"):
        sampler(model).step(0)


def test_streaming_api_matches_generate():
    model = tiny()
    s = sampler(model, 2)
    ref = s.generate(3, actions=torch.tensor([[0, 4, 5]]), generator=gen(9))["z"]
    g = gen(9)
    s.reset(1, generator=g)
    frames = [s.step(0, g), s.step(4, g), s.step(torch.tensor([5]), g)]
    torch.testing.assert_close(torch.cat(frames, 1), ref)
    assert s.frames == 3


# --------------------------------------------------------------------------- fast path


def _stack_passes(monkeypatch) -> list:
    """Frame counts T of the transformer passes the fast path runs (`StreamingPass._pass`)."""
    runs = []
    run = stream.StreamingPass._pass

    def counted(sp, spec, frames, consts, pos):
        runs.append(spec.frames)
        return run(sp, spec, frames, consts, pos)

    monkeypatch.setattr(stream.StreamingPass, "_pass", counted)
    return runs


@pytest.mark.parametrize("steps", [1, 4])
def test_deferred_writes_fuse_into_the_next_frames_first_pass(steps, monkeypatch):
    """At batch 1 a frame's cache write runs inside the next frame's first pass (one two-frame pass):
    K transformer passes per frame; `flush` runs a held write alone; batched streams keep K + 1."""
    model = tiny()
    runs = _stack_passes(monkeypatch)
    s = sampler(model, steps)
    s.generate(5, generator=gen())
    assert s.stream.pass_.defers and s.stream.pass_.pending
    assert runs == [1] * steps + ([2] + [1] * (steps - 1)) * 4
    assert s.cache.pos == s.frames == 5  # the window counts the held frame already
    runs.clear()
    s.flush()
    assert runs == [1] and not s.stream.pass_.pending and s.cache.pos == 5
    s.flush()
    assert runs == [1]  # nothing held: nothing to run
    # context frames are written at reset (one by one), the first generated frame then held
    runs.clear()
    s.generate(2, context=torch.zeros(1, 2, NB, DB), generator=gen())
    assert runs == [1, 1] + [1] * steps + [2] + [1] * (steps - 1)
    runs.clear()
    s.generate(3, batch_size=2, generator=gen())
    assert not s.stream.pass_.defers and runs == [1] * (steps + 1) * 3


@pytest.mark.parametrize("mode,every,skip", [("dense", 1, False), ("time", 2, False), ("time", 2, True)])
def test_deferred_stream_equals_one_frame_passes_and_uncached(mode, every, skip):
    """The deferred stream (ring of C + 1 slots, two-frame passes) == one-frame passes (ring of C) ==
    recomputing everything, through three wrap-arounds of the ring (11 frames at C = 4), with a flush
    and a reset while a write is held."""
    model = tiny(mode, every, context=4, context_skip=skip)
    s, ref = sampler(model, 2), sampler(model, 2)
    ref._defer = lambda batch_size: False
    ctx = torch.rand(1, 2, NB, DB) * 2 - 1
    # fixed actions: a policy reading the frames' last bits (as above) could pick different actions on
    # paths that agree to float rounding, over this many frames
    run = dict(context=ctx, context_action=torch.tensor([[3, 7]]), actions=torch.arange(11)[None] * 5 % 17)
    a = s.generate(11, generator=gen(5), **run)
    assert s.stream.pass_.defers and s.cache.ring == 5
    b = ref.generate(11, generator=gen(5), **run)
    assert not ref.stream.pass_.defers and ref.cache.ring == 4
    c = s.generate_uncached(11, generator=gen(5), **run)
    torch.testing.assert_close(a["z"], b["z"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a["z"], c["z"], rtol=1e-4, atol=1e-5)
    # flushing mid-stream (the held write runs alone) changes nothing; reset drops a held write
    g = gen(6)
    s.reset(1, generator=g)
    frames = [s.step(t % 17, g) for t in range(3)]
    s.flush()
    frames += [s.step(t % 17, g) for t in range(3, 7)]
    torch.testing.assert_close(torch.cat(frames, 1), s.generate(7, actions=torch.arange(7)[None] % 17,
                                                                generator=gen(6))["z"], rtol=1e-5, atol=1e-6)
    assert s.stream.pass_.pending
    again = s.generate(7, actions=torch.arange(7)[None] % 17, generator=gen(6))["z"]
    torch.testing.assert_close(again, torch.cat(frames, 1), rtol=1e-5, atol=1e-6)


class Wrapped(torch.nn.Module):
    """A model the fast path does not serve (as the agent's task-conditioned wrapper): streams eagerly."""

    def __init__(self, model):
        super().__init__()
        self.inner = model
        self.k_max, self.context, self.space = model.k_max, model.context, model.space
        self.latent_tokens, self.latent_dim = model.latent_tokens, model.latent_dim

    def init_cache(self, batch_size):
        return self.inner.init_cache(batch_size)

    def forward(self, *args, **kwargs):
        return self.inner(*args, **kwargs)


def test_fast_path_is_the_default_and_eager_an_option():
    from dreamer4.config_load import load_config
    from dreamer4.records import config_hash

    assert SamplingConfig().fast and SamplingConfig().compile
    model = tiny()
    s = sampler(model)
    for B in (1, 2):
        s.reset(B)
        assert s.path == "fused" and isinstance(s.stream, DynamicsStream)
    s = sampler(model, compile=True)
    s.reset(2)
    assert s.path == "fused"  # compiled only at batch 1 (and only when a pass runs)
    s = sampler(model, fast=False)
    s.reset(1)
    assert s.path == "eager" and s.stream is None
    w = InteractiveSampler(Wrapped(model), ObjectiveConfig(), SamplingConfig(compile=False))
    w.reset(1)
    assert w.path == "eager"
    torch.testing.assert_close(w.generate(3, generator=gen(2))["z"], sampler(model).generate(3, generator=gen(2))["z"],
                               rtol=1e-4, atol=1e-5)
    # how frames are computed is not part of a result's identity
    assert config_hash(load_config("smoke", overrides=["sampling.fast=false", "sampling.compile=true"])) == \
        config_hash(load_config("smoke"))


def test_fast_decoder_equals_eager_with_context():
    from dreamer4.config_load import load_config
    from dreamer4.tokenizer import Tokenizer

    cfg = load_config("smoke").tokenizer
    torch.manual_seed(0)
    tok = Tokenizer(dataclasses.replace(cfg, num_latents=NB, bottleneck_dim=DB)).eval()
    torch.nn.init.normal_(tok.to_pixels.weight, std=0.1)
    model = tiny(context=4)
    ctx = torch.rand(1, 2, NB, DB) * 2 - 1
    out = {}
    for fast in (False, True):
        s = InteractiveSampler(model, ObjectiveConfig(), SamplingConfig(steps=2, fast=fast, compile=False),
                               decode=StreamDecoder(tok))
        out[fast] = s.generate(6, context=ctx, context_action=torch.tensor([[1, 2]]), actions=torch.arange(6)[None],
                               generator=gen(6), decode=True)
        assert s.decode.path == ("fused" if fast else "eager")  # the decoder follows its sampler
    torch.testing.assert_close(out[True]["z"], out[False]["z"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out[True]["pixels"], out[False]["pixels"], rtol=1e-4, atol=1e-5)
    assert out[True]["pixels"].shape == (1, 6, 64, 64, 3)


def test_fast_path_uses_weights_changed_in_place():
    model = tiny()
    fast, eager = sampler(model, 2), sampler(model, 2, fast=False)
    before = fast.generate(4, generator=gen(8))["z"]
    with torch.no_grad():  # an optimizer step or load_state_dict writes parameters in place
        for p in model.parameters():
            p.mul_(1.1)
    after = fast.generate(4, generator=gen(8))["z"]
    torch.testing.assert_close(after, eager.generate(4, generator=gen(8))["z"], rtol=1e-4, atol=1e-5)
    assert not torch.allclose(after, before)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler for inductor")
def test_compiled_stream_equals_uncached():
    """The compiled batch-1 stream == recomputing everything, past the context window (7 frames at
    C = 4: the ring wraps). One dense layer: the fewest kernels to compile (a cold inductor compile is
    tens of seconds on 2 cores, mostly g++); the small model's compiled path is checked against the
    eager one by `benchmarks/test_bench_dynamics.py`."""
    model = tiny("dense", 1, context=4, depth=1)
    s = sampler(model, 2, compile=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a compile failure would warn and fall back
        a = s.generate(7, policy=lambda z, t: t % 17, generator=gen(11))
    assert s.path == "compiled" and stream.compile_seconds() > 0
    b = s.generate_uncached(7, policy=lambda z, t: t % 17, generator=gen(11))
    torch.testing.assert_close(a["z"], b["z"], rtol=1e-4, atol=1e-5)


def test_compile_failure_falls_back_to_the_eager_fast_path_with_one_warning(monkeypatch):
    monkeypatch.setattr(stream, "_COMPILED", {})
    monkeypatch.setattr(stream, "_COMPILE_FAILED", [])

    def broken(fn, **kwargs):
        def run(*args):
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")
        return run

    monkeypatch.setattr(torch, "compile", broken)
    model = tiny()
    s = sampler(model, 2, compile=True)
    with pytest.warns(RuntimeWarning, match=r"torch.compile of the streaming pass failed \(RuntimeError: "
                                            r"InvalidCxxCompiler.*\); streaming eagerly"):
        a = s.generate(3, generator=gen(12))
    assert s.path == "fused"
    torch.testing.assert_close(a["z"], s.generate_uncached(3, generator=gen(12))["z"], rtol=1e-4, atol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # once per process: later streams do not retry
        sampler(tiny(seed=1), 2, compile=True).generate(2, generator=gen(13))
