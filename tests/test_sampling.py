"""Interactive sampling: pass counts, cache vs recompute, policy loop, context rules, errors."""

import dataclasses

import pytest
import torch

from dreamer4.config import ConfigError, ObjectiveConfig, SamplingConfig, TransformerConfig
from dreamer4.dynamics import DynamicsModel
from dreamer4.sampling import InteractiveSampler, snap_signal

NB, DB = 8, 8


def tiny(mode="time", every=2, context=4, space="crafter", seed=0, context_skip=False):
    torch.manual_seed(seed)
    tc = TransformerConfig(width=32, depth=2, heads=2, kv_heads=1, temporal_every=every, temporal_mode=mode,
                           context=context)
    model = DynamicsModel(latent_tokens=NB, latent_dim=DB, k_max=64, spatial_tokens=4, registers=1,
                          action_space=space, transformer=tc, context_skip=context_skip).eval()
    with torch.no_grad():  # random, non-trivial weights (the head is zero-initialised)
        for p in model.parameters():
            p.normal_(0, 0.3)
    return model


def sampler(model, steps=4, mean=False, **objective):
    return InteractiveSampler(model, dataclasses.replace(ObjectiveConfig(), **objective),
                              SamplingConfig(steps=steps, mean=mean))


class PassCounter:
    """Counts transformer passes and whether each wrote to the cache."""

    def __init__(self, model):
        self.writes = []
        self.inputs = []
        model.transformer.register_forward_pre_hook(self.hook, with_kwargs=True)
        model.register_forward_pre_hook(self.model_hook, with_kwargs=True)

    def hook(self, module, args, kwargs):
        self.writes.append(bool(kwargs.get("write", False)))

    def model_hook(self, module, args, kwargs):
        self.inputs.append((args[1].clone(), args[2].clone()))


def gen(seed=1):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_exactly_k_passes_plus_one_cache_write_per_frame(steps):
    model = tiny()
    count = PassCounter(model)
    s = sampler(model, steps)
    s.generate(5, policy=lambda z, t: t % 17, generator=gen())
    assert len(count.writes) == 5 * (steps + 1)
    per_frame = [count.writes[i:i + steps + 1] for i in range(0, len(count.writes), steps + 1)]
    assert all(f == [False] * steps + [True] for f in per_frame)
    # with context: one prefill write pass for all context frames, then K + 1 per frame
    count.writes.clear()
    s.generate(3, context=torch.zeros(1, 2, NB, DB), generator=gen())
    assert count.writes == [True] + ([False] * steps + [True]) * 3


def test_signal_levels_and_step_sizes_fed_to_the_model():
    model = tiny()
    count = PassCounter(model)
    sampler(model, 4).generate(1, generator=gen())
    taus = [float(t) for t, _ in count.inputs]
    ds = [float(d) for _, d in count.inputs]
    assert taus == [0.0, 0.25, 0.5, 0.75, 58 / 64]  # K steps from noise, then the context write
    assert ds == [0.25] * 4 + [1 / 64]
    # diffusion forcing never saw d ≠ d_min: it is told d_min whatever K
    count.inputs.clear()
    sampler(model, 4, shortcut=False).generate(1, generator=gen())
    assert [float(d) for _, d in count.inputs] == [1 / 64] * 5


@pytest.mark.parametrize("prediction", ["x", "v"])
def test_mean_prediction_is_one_pass_at_d_min_returning_the_clean_estimate(prediction):
    model = tiny()
    count = PassCounter(model)
    s = sampler(model, 1, mean=True, prediction=prediction)
    out = s.generate(1, generator=gen(2))["z"]
    assert [(float(t), float(d)) for t, d in count.inputs] == [(0.0, 1 / 64), (58 / 64, 1 / 64)]
    noise = torch.randn(1, 1, NB, DB, generator=gen(2))  # the sampler's first draw
    pred = model(noise, torch.zeros(1, 1), torch.full((1, 1), 1 / 64)).pred
    want = pred if prediction == "x" else noise + pred  # ẑ1 = z0 + v̂ at τ = 0
    torch.testing.assert_close(out, want)
    with pytest.raises(ConfigError, match="sampling.mean=true is one pass per frame; set sampling.steps=1"):
        SamplingConfig(steps=4, mean=True)


@pytest.mark.parametrize("mode,every,skip", [("dense", 1, False), ("time", 2, False), ("dense", 2, False),
                                             ("time", 2, True)])
@pytest.mark.parametrize("prediction", ["x", "v"])
def test_cached_generation_equals_uncached(mode, every, skip, prediction):
    model = tiny(mode, every, context=4, context_skip=skip)
    s = sampler(model, 2, prediction=prediction)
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


def test_keyboard_mouse_generation_with_a_policy():
    model = tiny(space="keyboard_mouse")
    s = sampler(model, 2)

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

    s = InteractiveSampler(model, ObjectiveConfig(), SamplingConfig(steps=2), decode=decode)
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
    assert InteractiveSampler(tiny(), ObjectiveConfig(), SamplingConfig(), context_signal=1.0).context_signal == 1.0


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
