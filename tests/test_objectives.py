"""Objectives: loss math vs hand computation of the paper's formulas, (τ, d) distribution."""

import dataclasses
import math

import pytest
import torch

from dreamer4.config import ObjectiveConfig
from dreamer4.errors import ConfigError
from dreamer4.objectives import (
    OBJECTIVES,
    check_steps,
    corrupt,
    diffusion_forcing,
    dynamics_loss,
    ramp_weight,
    sample_tau_d,
    shortcut_forcing,
    step_condition,
)

B, T, N, D = 2, 5, 3, 4
K_MAX = 64


class StandIn:
    """Small deterministic network f(z, τ, d) with a causal temporal term; counts its calls."""

    def __init__(self, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.A = torch.randn(D, D, generator=g) / math.sqrt(D)
        self.b = torch.randn(D, generator=g)
        self.scale = torch.tensor(0.7, requires_grad=True)
        self.calls = []

    def __call__(self, z, tau, d):
        self.calls.append((z.detach().clone(), tau.clone(), d.clone()))
        base = torch.tanh(z @ self.A) * (1 + tau[..., None, None]) + d[..., None, None] * self.b
        csum = z.cumsum(dim=1) - z  # sum over earlier frames: a causal dependence on context
        return self.scale * base + 0.1 * csum


def data(seed=1):
    g = torch.Generator().manual_seed(seed)
    z1 = torch.rand(B, T, N, D, generator=g) * 2 - 1
    z0 = torch.randn(B, T, N, D, generator=g)
    return z1, z0


def mixed_tau_d():
    """Per-frame (τ, d) on the grid, with both flow (d = d_min) and bootstrap frames."""
    d = torch.tensor([[1 / 64, 1 / 4, 1.0, 1 / 8, 1 / 64], [1 / 2, 1 / 64, 1 / 16, 1 / 64, 1 / 32]])
    tau = torch.tensor([[63 / 64, 3 / 4, 0.0, 5 / 8, 0.0], [1 / 2, 17 / 64, 15 / 16, 1 / 64, 31 / 32]])
    return tau, d


def cfg(**kw):
    return dataclasses.replace(ObjectiveConfig(), **kw)


def mse(a, b):
    return float(((a - b) ** 2).mean())


# --------------------------------------------------------------------------- hand computations


def hand_v(out, z, tau, prediction):
    """v̂ from a network output for one frame."""
    return out if prediction == "v" else (out - z) / (1 - tau)


def hand_x(out, z, tau, prediction):
    return z + (1 - tau) * out if prediction == "v" else out


def hand_loss(net, z1, z0, tau, d, prediction, loss_space, shortcut, ramp):
    """The paper's formulas written out frame by frame (networks still see whole sequences)."""
    z_tau = torch.empty_like(z1)
    for b in range(B):
        for t in range(T):
            z_tau[b, t] = (1 - tau[b, t]) * z0[b, t] + tau[b, t] * z1[b, t]
    out = net(z_tau, tau, d).detach()
    if shortcut:
        boot = d > 1 / K_MAX + 1e-9
        half = torch.where(boot, d / 2, d)
        o1 = net(z_tau, tau, half).detach()
        b1 = torch.zeros_like(o1)
        z_mid, tau_mid = z_tau.clone(), tau.clone()
        for b in range(B):
            for t in range(T):
                b1[b, t] = hand_v(o1[b, t], z_tau[b, t], tau[b, t], prediction)
                if boot[b, t]:
                    z_mid[b, t] = z_tau[b, t] + b1[b, t] * d[b, t] / 2
                    tau_mid[b, t] = tau[b, t] + d[b, t] / 2
        o2 = net(z_mid, tau_mid, half).detach()
    total = 0.0
    for b in range(B):
        for t in range(T):
            ta, zt = float(tau[b, t]), z_tau[b, t]
            v_hat = hand_v(out[b, t], zt, ta, prediction)
            x_hat = hand_x(out[b, t], zt, ta, prediction)
            flow_frame = (not shortcut) or float(d[b, t]) <= 1 / K_MAX + 1e-9
            if flow_frame:
                if loss_space == "v":
                    l = mse(v_hat, z1[b, t] - z0[b, t])
                else:
                    l = mse(x_hat, z1[b, t])
            else:
                b2 = hand_v(o2[b, t], z_mid[b, t], float(tau_mid[b, t]), prediction)
                target = (b1[b, t] + b2) / 2
                l = mse(v_hat, target)
                if loss_space == "x":
                    l *= (1 - ta) ** 2
            w = 0.9 * ta + 0.1 if ramp else 1.0
            total += w * l
    return total / (B * T)


VARIANTS = [  # the cascade rows of the objective
    ("v", "v", False, False),  # diffusion forcing transformer
    ("v", "v", True, False),  # + shortcut model
    ("x", "v", True, False),  # + x-prediction
    ("x", "x", True, False),  # + x-loss
    ("x", "x", True, True),  # + ramp weight
    ("x", "x", False, True),  # diffusion forcing with x-loss and ramp (fig:nfe's baseline)
    ("v", "x", True, True),  # v-prediction measured in x-space
]


@pytest.mark.parametrize("prediction,loss_space,shortcut,ramp", VARIANTS)
def test_loss_equals_hand_computation(prediction, loss_space, shortcut, ramp):
    z1, z0 = data()
    tau, d = mixed_tau_d()
    if not shortcut:
        d = torch.full_like(d, 1 / K_MAX)
    c = cfg(prediction=prediction, loss_space=loss_space, shortcut=shortcut, ramp=ramp, k_max=K_MAX)
    out = OBJECTIVES[shortcut](StandIn(), z1, z0, tau, d, c)
    assert set(out.terms) == {"dynamics"}
    expected = hand_loss(StandIn(), z1, z0, tau, d, prediction, loss_space, shortcut, ramp)
    assert float(out.terms["dynamics"].detach()) == pytest.approx(expected, rel=1e-5)


def test_x_loss_at_d_min_is_exactly_the_x_space_flow_loss():
    z1, z0 = data()
    tau, _ = mixed_tau_d()
    d = torch.full_like(tau, 1 / K_MAX)
    net = StandIn()
    out = shortcut_forcing(net, z1, z0, tau, d, cfg(prediction="x", loss_space="x", ramp=False))
    assert len(net.calls) == 1, "no bootstrap frames → no teacher passes"
    z_hat = net(corrupt(z1, z0, tau), tau, d)
    # equal up to float summation order (per-frame means, then the mean over frames)
    torch.testing.assert_close(out.terms["dynamics"], ((z_hat - z1) ** 2).mean(), rtol=1e-6, atol=0)
    # and the x-space / v-space relation of the footnote: ‖ẑ1 − z1‖² = (1 − τ)²‖v̂ − v‖².
    z_tau = corrupt(z1, z0, tau)
    v_hat = (z_hat - z_tau) / (1 - tau)[..., None, None]
    lhs = ((z_hat - z1) ** 2).mean(dim=(-2, -1))
    rhs = (1 - tau) ** 2 * ((v_hat - (z1 - z0)) ** 2).mean(dim=(-2, -1))
    torch.testing.assert_close(lhs, rhs, rtol=1e-4, atol=1e-6)


def test_ramp_weight():
    tau = torch.tensor([0.0, 0.5, 1.0, 63 / 64])
    torch.testing.assert_close(ramp_weight(tau), torch.tensor([0.1, 0.55, 1.0, 0.9 * 63 / 64 + 0.1]))
    # The ramp reweights the per-frame losses of the uniform objective.
    z1, z0 = data()
    tau, d = mixed_tau_d()
    plain = shortcut_forcing(StandIn(), z1, z0, tau, d, cfg(ramp=False))
    ramped = shortcut_forcing(StandIn(), z1, z0, tau, d, cfg(ramp=True))
    assert float(ramped.terms["dynamics"].detach()) < float(plain.terms["dynamics"].detach())


def test_bootstrap_target_has_no_gradient_and_teacher_passes_leave_flow_frames_unchanged():
    z1, z0 = data()
    tau, d = mixed_tau_d()
    net = StandIn()
    out = shortcut_forcing(net, z1, z0, tau, d, cfg(prediction="x", loss_space="x", ramp=True))
    assert len(net.calls) == 3  # student pass + two half-step teacher passes
    (z_s, tau_s, d_s), (z_a, tau_a, d_a), (z_b, tau_b, d_b) = net.calls
    flow = d == 1 / K_MAX
    assert torch.equal(d_a[~flow], d[~flow] / 2) and torch.equal(d_a[flow], d[flow])
    assert torch.equal(tau_b[~flow], tau[~flow] + d[~flow] / 2) and torch.equal(tau_b[flow], tau[flow])
    assert torch.equal(z_b[flow], z_s[flow]) and not torch.equal(z_b[~flow], z_s[~flow])
    # Gradient: d loss / d scale only through the student pass (targets are constants).
    out.terms["dynamics"].backward()
    grad = net.scale.grad.clone()
    z_tau = corrupt(z1, z0, tau)
    scale = torch.tensor(0.7, requires_grad=True)
    with torch.no_grad():
        frozen = StandIn()
        o1 = frozen(z_tau, tau, d_a)
        b1 = (o1 - z_tau) / (1 - tau)[..., None, None]
        z_mid = z_tau + torch.where(flow, 0.0, d / 2)[..., None, None] * b1
        tau_mid = tau + torch.where(flow, 0.0, d / 2)
        b2 = (frozen(z_mid, tau_mid, d_a) - z_mid) / (1 - tau_mid)[..., None, None]
        target = (b1 + b2) / 2
    student = StandIn()
    student.scale = scale
    x_hat = student(z_tau, tau, d)
    v_hat = (x_hat - z_tau) / (1 - tau)[..., None, None]
    per = torch.where(flow, ((x_hat - z1) ** 2).mean((-2, -1)),
                      (1 - tau) ** 2 * ((v_hat - target) ** 2).mean((-2, -1)))
    ((0.9 * tau + 0.1) * per).mean().backward()
    torch.testing.assert_close(grad, scale.grad)


def test_named_metrics_split_flow_and_bootstrap():
    z1, z0 = data()
    tau, d = mixed_tau_d()
    out = shortcut_forcing(StandIn(), z1, z0, tau, d, cfg())
    assert set(out.metrics) == {"flow", "bootstrap", "flow_frac"}
    assert float(out.metrics["flow_frac"]) == pytest.approx(4 / 10)
    df = diffusion_forcing(StandIn(), z1, z0, tau, torch.full_like(d, 1 / 64), cfg(shortcut=False))
    assert set(df.metrics) == set(out.metrics)


def test_frame_mask_restricts_the_loss():
    z1, z0 = data()
    tau, d = mixed_tau_d()
    mask = torch.zeros(B, T, dtype=torch.bool)
    mask[0, 1] = True
    full = shortcut_forcing(StandIn(), z1, z0, tau, d, cfg(ramp=False))
    one = shortcut_forcing(StandIn(), z1, z0, tau, d, cfg(ramp=False), frame_mask=mask)
    z1b = z1.clone()
    z1b[1] += 5.0  # a change outside the mask cannot matter (frame (0, 1) only sees batch item 0)
    other = shortcut_forcing(StandIn(), z1b, z0, tau, d, cfg(ramp=False), frame_mask=mask)
    assert float(one.terms["dynamics"].detach()) == pytest.approx(float(other.terms["dynamics"].detach()), rel=1e-6)
    assert float(one.terms["dynamics"].detach()) != pytest.approx(float(full.terms["dynamics"].detach()))


def test_x_prediction_guards_tau_one():
    z1, z0 = data()
    tau = torch.ones(B, T)
    d = torch.full((B, T), 1 / K_MAX)
    out = diffusion_forcing(StandIn(), z1, z0, tau, d, cfg(prediction="x", loss_space="v", shortcut=False))
    assert torch.isfinite(out.terms["dynamics"].detach())


# --------------------------------------------------------------------------- (τ, d) distribution


def test_tau_d_distribution_shortcut():
    n = 200_000
    tau, d = sample_tau_d((n,), cfg(shortcut=True), generator=torch.Generator().manual_seed(0))
    k = (1 / d).round().long()
    levels = [2 ** i for i in range(7)]
    assert set(k.unique().tolist()) == set(levels)
    for level in levels:
        frac = float((k == level).float().mean())
        assert abs(frac - 1 / 7) < 0.006, f"P(d = 1/{level}) = {frac:.4f}, expected 1/7"
        sel = tau[k == level]
        idx = sel * level
        assert torch.allclose(idx, idx.round(), atol=1e-6), "τ must lie on d's grid"
        idx = idx.round().long()
        assert int(idx.min()) == 0 and int(idx.max()) == level - 1, "τ ∈ {0, d, …, 1 − d}"
        counts = torch.bincount(idx, minlength=level).float()
        expected = sel.numel() / level
        # per-value frequency within 5 sigma of the uniform count
        assert float((counts - expected).abs().max()) < 5 * math.sqrt(expected) + 1
    assert float(tau.max()) <= 1 - 1 / 64 and float(tau.min()) == 0.0


def test_tau_d_distribution_with_a_bootstrap_fraction():
    """objective.bootstrap_frac = β: d = d_min with probability 1 − β, the coarser steps share β."""
    n = 200_000
    tau, d = sample_tau_d((n,), cfg(shortcut=True, bootstrap_frac=0.25), generator=torch.Generator().manual_seed(3))
    k = (1 / d).round().long()
    assert abs(float((k == 64).float().mean()) - 0.75) < 0.005
    for level in [2 ** i for i in range(6)]:
        assert abs(float((k == level).float().mean()) - 0.25 / 6) < 0.003
    idx = tau * k
    assert torch.allclose(idx, idx.round(), atol=1e-6), "τ must lie on d's grid"
    _, d0 = sample_tau_d((1000,), cfg(shortcut=True, bootstrap_frac=0.0), generator=torch.Generator().manual_seed(4))
    assert torch.all(d0 == 1 / 64)


def test_bootstrap_fraction_leaves_older_hashes_alone():
    from dreamer4.config_load import load_config
    from dreamer4.errors import ConfigError
    from dreamer4.records import config_hash

    base = load_config("gpu")  # a profile that keeps the paper's d draw
    assert base.objective.bootstrap_frac is None
    assert config_hash(base) == config_hash(load_config("gpu", overrides=["objective.bootstrap_frac=null"]))
    assert config_hash(base) != config_hash(load_config("gpu", overrides=["objective.bootstrap_frac=0.25"]))
    with pytest.raises(ConfigError, match="bootstrap_frac=1.5"):
        load_config("small", overrides=["objective.bootstrap_frac=1.5"])


def test_tau_d_distribution_diffusion_forcing():
    n = 64_000
    tau, d = sample_tau_d((n,), cfg(shortcut=False), generator=torch.Generator().manual_seed(1))
    assert torch.all(d == 1 / 64)
    counts = torch.bincount((tau * 64).round().long(), minlength=64).float()
    assert counts.numel() == 64
    assert float((counts - 1000).abs().max()) < 5 * math.sqrt(1000)


def test_tau_d_are_per_frame():
    tau, d = sample_tau_d((4, 16), cfg(), generator=torch.Generator().manual_seed(2))
    assert tau.shape == d.shape == (4, 16)
    assert len(set(d[0].tolist())) > 1 and len(set(tau[0].tolist())) > 1


def test_dynamics_loss_is_reproducible_with_a_generator():
    z1, _ = data()
    a = dynamics_loss(StandIn(), z1, cfg(), generator=torch.Generator().manual_seed(3))
    b = dynamics_loss(StandIn(), z1, cfg(), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.terms["dynamics"], b.terms["dynamics"].detach())


# --------------------------------------------------------------------------- validation


def test_steps_must_divide_k_max():
    check_steps(4, 64)
    with pytest.raises(ValueError, match="K=3"):
        check_steps(3, 64)
    with pytest.raises(ValueError, match="K=128"):
        check_steps(128, 64)
    with pytest.raises(ConfigError, match="k_max=48"):
        ObjectiveConfig(k_max=48)


def test_step_condition():
    assert step_condition(cfg(shortcut=True), 0.25) == 0.25
    assert step_condition(cfg(shortcut=False), 0.25) == 1 / 64
