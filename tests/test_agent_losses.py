"""Agent loss math vs hand computation: symlog/symexp, twohot, MTP alignment, λ-returns, PMPO."""

import math

import pytest
import torch

from dreamer4.agent import losses as L


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models on shared cores: one intra-op thread avoids spin-wait contention (10-30× faster)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_symlog_symexp_values_and_inverse():
    x = torch.tensor([-1e4, -20.0, -1.0, 0.0, 0.5, 3.0, 1e6], dtype=torch.float64)
    expected = torch.tensor([-math.log(1e4 + 1), -math.log(21), -math.log(2), 0.0, math.log(1.5), math.log(4),
                             math.log(1e6 + 1)], dtype=torch.float64)
    torch.testing.assert_close(L.symlog(x), expected)
    torch.testing.assert_close(L.symexp(L.symlog(x)), x)


def test_twohot_encode_by_hand():
    bins = L.twohot_bins(5, 2.0)  # symlog space: -2, -1, 0, 1, 2
    torch.testing.assert_close(bins, torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0]))
    x = L.symexp(torch.tensor([0.25, -1.5, 1.0, 5.0, -9.0]))  # symlog values 0.25, -1.5, 1, clip 2, clip -2
    w = L.twohot_encode(x, bins)
    expected = torch.tensor([[0, 0, 0.75, 0.25, 0], [0.5, 0.5, 0, 0, 0], [0, 0, 0, 1.0, 0],
                             [0, 0, 0, 0, 1.0], [1.0, 0, 0, 0, 0]])
    torch.testing.assert_close(w, expected)
    assert torch.allclose(w.sum(-1), torch.ones(5))


def test_twohot_round_trip_inside_the_range():
    bins = L.twohot_bins(255, 20.0)
    x = torch.cat([torch.linspace(-1000, 1000, 101), torch.tensor([0.0, 1e-3, -0.7, 12345.0])])
    w = L.twohot_encode(x, bins)
    # a distribution that puts exactly those weights on the bins decodes back to x
    logits = torch.log(w.clamp_min(1e-30))
    torch.testing.assert_close(L.twohot_decode(logits, bins), x, rtol=1e-4, atol=1e-4)
    # Σ w_k b_k = symlog(x)
    torch.testing.assert_close((w * bins).sum(-1), L.symlog(x), rtol=1e-5, atol=1e-6)


def test_twohot_nll_is_cross_entropy_to_twohot():
    bins = L.twohot_bins(5, 2.0)
    logits = torch.tensor([[0.1, -0.3, 2.0, 0.5, -1.0]])
    x = L.symexp(torch.tensor([0.25]))
    logp = torch.log_softmax(logits, -1)[0]
    expected = -(0.75 * logp[2] + 0.25 * logp[3])
    torch.testing.assert_close(L.twohot_nll(logits, x, bins), expected[None])


def test_mtp_targets_align_distance_n_with_step_t_plus_n():
    B, T = 2, 6
    x = torch.arange(B * T).view(B, T) * 10  # value = 10·(b·T + t)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 4] = False
    for distances in (L.policy_distances(3), L.reward_distances(3)):
        tgt, mask = L.mtp_targets(x, distances, valid)
        assert tgt.shape == mask.shape == (B, T, 3)
        for b in range(B):
            for t in range(T):
                for l, n in enumerate(distances):
                    inside = t + n < T
                    assert bool(mask[b, t, l]) == (inside and bool(valid[b, t + n])), (b, t, n)
                    if inside:
                        assert int(tgt[b, t, l]) == 10 * (b * T + t + n)
    assert L.policy_distances(8) == tuple(range(1, 9)) and L.reward_distances(8) == tuple(range(8))


def test_mtp_nll_masked_mean():
    logp = torch.tensor([[[-1.0, -2.0], [-3.0, -4.0]]])
    mask = torch.tensor([[[True, False], [True, True]]])
    torch.testing.assert_close(L.mtp_nll(logp, mask), torch.tensor((1 + 3 + 4) / 3))
    assert float(L.mtp_nll(logp, torch.zeros_like(mask))) == 0.0


def test_mtp_nll_weighted_mean_by_hand():
    """`reward_items: weighted`: per-item weights, masked entries never read (an infinite weight there is harmless)."""
    logp = torch.tensor([[[-1.0, -2.0]], [[-3.0, -4.0]]])  # (B=2, T=1, L=2)
    mask = torch.tensor([[[True, False]], [[True, True]]])
    weight = torch.tensor([0.5, 2.0])[:, None, None]
    torch.testing.assert_close(L.mtp_nll(logp, mask, weight), torch.tensor((0.5 * 1 + 2 * 3 + 2 * 4) / (0.5 + 2 + 2)))
    torch.testing.assert_close(L.mtp_nll(logp, mask, torch.ones(2, 1, 1)), L.mtp_nll(logp, mask))
    inf_where_masked = torch.tensor([[[1.0, float("inf")]], [[1.0, 1.0]]])
    torch.testing.assert_close(L.mtp_nll(logp, mask, inf_where_masked), torch.tensor(8 / 3))
    assert float(L.mtp_nll(logp, torch.zeros_like(mask), weight)) == 0.0


def test_lambda_returns_by_hand():
    g, lam = 0.9, 0.5
    r = torch.tensor([[9.0, 1.0, 2.0, 3.0]])  # r[0] is never used
    v = torch.tensor([[0.5, 1.5, 2.5, 4.0]])
    c = torch.tensor([[1.0, 1.0, 0.0, 1.0]])  # s_2 terminal
    R3 = 4.0
    R2 = 3.0 + g * 1.0 * ((1 - lam) * 4.0 + lam * R3)
    R1 = 2.0 + g * 0.0 * ((1 - lam) * 2.5 + lam * R2)
    R0 = 1.0 + g * 1.0 * ((1 - lam) * 1.5 + lam * R1)
    torch.testing.assert_close(L.lambda_returns(r, v, c, g, lam), torch.tensor([[R0, R1, R2]]))
    # λ = 1: discounted reward sum + bootstrap; λ = 0: one-step TD targets
    ones = torch.ones_like(c)
    torch.testing.assert_close(L.lambda_returns(r, v, ones, g, 1.0)[:, 0],
                               torch.tensor([1 + g * 2 + g ** 2 * 3 + g ** 3 * 4.0]))
    torch.testing.assert_close(L.lambda_returns(r, v, ones, g, 0.0), r[:, 1:] + g * v[:, 1:])


def test_pmpo_sets_means_and_reverse_kl_by_hand():
    logp = torch.tensor([-1.0, -2.0, -3.0, -4.0, -5.0], requires_grad=True)
    adv = torch.tensor([0.5, -0.1, 0.0, -2.0, -3.0])  # A ≥ 0 → D+: {0, 2}; D−: {1, 3, 4}
    kl = torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5])
    terms, metrics = L.pmpo_loss(logp, adv, kl, alpha=0.5, beta=0.3)
    torch.testing.assert_close(terms["pmpo_neg"], torch.tensor(0.5 * (-2 - 4 - 5) / 3))
    torch.testing.assert_close(terms["pmpo_pos"], torch.tensor(-0.5 * (-1 - 3) / 2))
    torch.testing.assert_close(terms["prior_kl"], torch.tensor(0.3 * 1.5 / 5))
    torch.testing.assert_close(metrics["pos_frac"], torch.tensor(0.4))
    sum(terms.values()).backward()
    # separate means: each positive state gets −α/|D+|, each negative +(1 − α)/|D−|, magnitudes ignored
    torch.testing.assert_close(logp.grad, torch.tensor([-0.25, 0.5 / 3, -0.25, 0.5 / 3, 0.5 / 3]))
    # an empty set contributes 0 (and no NaN)
    terms, _ = L.pmpo_loss(logp.detach(), torch.ones(5), kl, 0.5, 0.3)
    assert float(terms["pmpo_neg"]) == 0.0 and math.isfinite(float(terms["pmpo_pos"]))


def test_distribution_math():
    lp, lq = torch.tensor([1.0, 0.0, -1.0]), torch.tensor([0.0, 0.5, 0.0])
    p, q = torch.softmax(lp, -1), torch.softmax(lq, -1)
    torch.testing.assert_close(L.categorical_kl(lp, lq), (p * (p / q).log()).sum())
    torch.testing.assert_close(L.categorical_log_prob(lp, torch.tensor(2)), p[2].log())
    # vectorized binary: a sum over independent bits
    a, b = torch.tensor([0.3, -1.2]), torch.tensor([1.0, 0.0])
    pa, pb = torch.sigmoid(a), torch.sigmoid(b)
    kl = (pa * (pa / pb).log() + (1 - pa) * ((1 - pa) / (1 - pb)).log()).sum()
    torch.testing.assert_close(L.bernoulli_kl(a, b), kl)
    torch.testing.assert_close(L.bernoulli_log_prob(a, torch.tensor([1, 0])), pa[0].log() + (1 - pa[1]).log())
    # the reverse KL is asymmetric: KL[π ‖ prior] ≠ KL[prior ‖ π]
    assert not torch.allclose(L.categorical_kl(lp, lq), L.categorical_kl(lq, lp))


def test_value_loss_targets_are_detached():
    bins = L.twohot_bins(11, 5.0)
    logits = torch.zeros(2, 3, 11, requires_grad=True)
    ret = torch.randn(2, 3, requires_grad=True)
    L.value_loss(logits, ret, bins).backward()
    assert ret.grad is None and logits.grad is not None


@pytest.mark.parametrize("bad", [1, 0])
def test_twohot_bins_need_two(bad):
    with pytest.raises(ValueError):
        L.twohot_bins(bad, 1.0)


def test_predicted_ends_and_returns_with_continuation_by_hand():
    """c_t from a continuation head: its probability until the first predicted end (p < ½), 0 there;
    the λ-returns then stop at the end, and only the states before it act."""
    g, lam = 0.9, 0.5
    p = torch.tensor([[0.2, 0.9, 0.8, 0.3, 0.95],   # s_0 is real (its p is ignored); end at t = 3
                      [1.0, 1.0, 1.0, 1.0, 1.0]])   # never ends
    c, acts = L.predicted_ends(p)
    torch.testing.assert_close(c, torch.tensor([[0.2, 0.9, 0.8, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0]]))
    assert acts.tolist() == [[True, True, True, False], [True, True, True, True]]
    r = torch.tensor([[0.0, 1.0, 0.0, 5.0, 7.0], [0.0, 1.0, 0.0, 5.0, 7.0]])
    v = torch.tensor([[2.0, 3.0, 4.0, 6.0, 8.0], [2.0, 3.0, 4.0, 6.0, 8.0]])
    R = L.lambda_returns(r, v, c, g, lam)
    # row 0 by hand: s_3 is the predicted end (c_3 = 0): nothing after entering it counts
    R3 = 7.0 + g * 0.0 * ((1 - lam) * 8.0 + lam * 8.0)  # computed, but s_3 does not act
    R2 = 5.0 + g * 0.0 * ((1 - lam) * 6.0 + lam * R3)  # = 5: the reward of entering s_3, no bootstrap
    R1 = 0.0 + g * 0.8 * ((1 - lam) * 4.0 + lam * R2)
    R0 = 1.0 + g * 0.9 * ((1 - lam) * 3.0 + lam * R1)
    torch.testing.assert_close(R[0], torch.tensor([R0, R1, R2, R3]))
    assert float(R[0, 2]) == 5.0
    # row 1: c ≡ 1, the plain returns
    torch.testing.assert_close(R[1], L.lambda_returns(r[1:], v[1:], torch.ones(1, 5), g, lam)[0])


def test_continuation_nll_is_bce_on_continues():
    logits = torch.tensor([[2.0, -1.0, 0.5]])
    terminal = torch.tensor([[False, True, False]])
    mask = torch.tensor([[True, True, False]])
    want = (-torch.log(torch.sigmoid(torch.tensor(2.0))) - torch.log(1 - torch.sigmoid(torch.tensor(-1.0)))) / 2
    torch.testing.assert_close(L.continuation_nll(logits, terminal, mask), want)
    assert float(L.continuation_nll(logits, terminal, torch.zeros_like(mask))) == 0.0
    torch.testing.assert_close(L.continuation_nll(logits, terminal, mask, torch.tensor([[3.0, 1.0, 7.0]])),
                               (3 * -torch.log(torch.sigmoid(torch.tensor(2.0)))
                                - torch.log(1 - torch.sigmoid(torch.tensor(-1.0)))) / 4)


@pytest.mark.parametrize("weighted", [False, True])
def test_step_weighting_makes_the_continuation_optimum_the_per_step_death_rate(weighted):
    # Every window of T frames of one n-frame episode that ends in death (its last frame terminal), as the
    # uniform sampler draws them. The constant logit that minimises the loss is the (weighted) mean target:
    # 1 / n with the `step` weights T / coverage, 1 / (T (n − T + 1)) without.
    from dreamer4.data.loader import window_coverage

    n, T = 12, 4
    starts = torch.arange(n - T + 1)
    frame = starts[:, None] + torch.arange(T)
    terminal, mask = frame == n - 1, torch.ones(frame.shape, dtype=torch.bool)
    weight = T / torch.from_numpy(window_coverage(frame.numpy(), torch.full(frame.shape, n).numpy(), T)).float() \
        if weighted else None
    p_star = 1 / n if weighted else 1 / (T * (n - T + 1))
    loss = lambda p: float(L.continuation_nll(torch.full(frame.shape, math.log((1 - p) / p)), terminal, mask, weight))
    assert loss(p_star) < min(loss(p_star * 1.05), loss(p_star / 1.05))


def test_value_warmup_fits_the_value_head_alone_until_advantages_centre():
    """`imagine.value_warmup`: a value head at its zero init under a constant imagined reward gives
    R^λ > v everywhere (all advantages positive); TD steps on the same rollouts bring the mean advantage
    near 0, and nothing but the value head moves."""
    from dreamer4.agent.heads import AgentModel
    from dreamer4.agent.imagination import fit_value
    from dreamer4.config_load import load_config

    cfg = load_config("smoke", overrides=["agent.gamma=0.9"])
    torch.manual_seed(0)
    agent = AgentModel.from_config(cfg)
    agent.heads.reward_now = lambda h: torch.full(h.shape[:2], 0.05)
    features = torch.randn(8, 9, agent.heads.value.trunk[0].weight.shape[0])  # the trunk opens with a norm over F
    frozen = {k: v.clone() for k, v in agent.state_dict().items() if not k.startswith("heads.value.")}
    stats = fit_value(agent, features, cfg.agent, steps=300, lr=1e-2)
    assert stats["pos_frac_before"] == 1.0 and stats["adv_mean_before"] > 0.04
    assert abs(stats["adv_mean_after"]) < 0.1 * stats["adv_mean_before"]
    assert all(torch.equal(v, agent.state_dict()[k]) for k, v in frozen.items())
