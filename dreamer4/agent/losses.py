"""Agent losses as pure functions (paper §3.3: `eq:bcrm`, `eq:val`, `eq:pol`).

Nothing here owns parameters; every function maps tensors to tensors, so each is tested against a
hand computation (tests/test_agent_losses.py).

- symlog / symexp and the symexp twohot encoding of scalars (DreamerV3): bins are uniform in
  symlog space over [−range, range]; a scalar x becomes two neighbouring weights around symlog(x)
  (clipped to the range); a distribution over bins decodes to symexp(Σ p_k b_k).
- Multi-token prediction targets (`mtp_targets`): output l of a head at step t predicts step
  t + n_l of the sequence, n_l = `distances[l]`; targets past the window are masked.
  Distances (the suite's indexing, `dreamer4.actions` layout: `action[t]` led to frame t and
  `reward[t]` was received on entering frame t; h_t sees frames ≤ t and actions ≤ t):
    policy  n = 1 … L  — n = 1 is the action to take now (the paper's n = 0, whose a_t is taken
                         after seeing x_t); n > 1 are later actions (auxiliary MTP targets).
    reward  n = 0 … L−1 — n = 0 is the reward of entering frame t, which h_t can see (it also saw
                         the action that caused it). Imagination reads rewards at n = 0, so a
                         rollout's reward reflects what the imagined frame actually shows, not
                         an expectation over the dataset policy's next action.
  The paper's sums run over n = 0 … L (L + 1 terms); ours have L terms each (one output layer
  per distance, L = 8).
- λ-returns (`eq:val`) in DreamerV3's indexing over imagined states s_0 … s_H:
  R_t = r_{t+1} + γ c_{t+1} ((1 − λ) v_{t+1} + λ R_{t+1}),  R_H = v_H, where r_{t+1} is the reward
  of entering s_{t+1}. The paper writes r_t, c_t, v_t on the right with its own time index for
  rewards; with `v_t` literally the equation would bootstrap a state from its own value.
- Continuation (c_t of `eq:val`; a departure, the paper does not say how c_t is obtained): a Bernoulli
  head gives p_t = P(s_t is not terminal), trained by `continuation_nll` on the recorded deaths at
  distance 0 (frame t terminal ⇔ the episode ended in death on entering it, which h_t can see).
  `predicted_ends` turns the imagined p_t into the c_t of the returns: c_t = p_t (its expectation)
  until the first predicted end e (the first t ≥ 1 with p_t < ½), c_e = 0, so no return looks past
  it, and only s_0 … s_{e−1} are states that act (a mask for the policy and value losses).
- PMPO (`eq:pol`): states with advantage A ≥ 0 form D+, A < 0 form D−; the loss is
  (1 − α)·mean_{D−} ln π(a|s) − α·mean_{D+} ln π(a|s) + β·mean_all KL[π ‖ π_prior]: separate
  means over the two sets (an empty set contributes 0), the *reverse* KL to the frozen prior.
- Distribution math for the policy heads: categorical and vectorized-binary log-probabilities
  and KL divergences (exact, from logits).

Shapes: leading dims are free (B, T, L, …); K twohot bins; O policy logits.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

# --------------------------------------------------------------------------- symlog, twohot


def symlog(x: Tensor) -> Tensor:
    """sign(x) · ln(1 + |x|)."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    """sign(x) · (exp(|x|) − 1), the inverse of symlog."""
    return torch.sign(x) * torch.expm1(x.abs())


def twohot_bins(bins: int, bin_range: float, device=None) -> Tensor:
    """`bins` values uniform in symlog space over [−bin_range, bin_range] (K,)."""
    if bins < 2:
        raise ValueError(f"twohot needs ≥ 2 bins, got {bins}")
    return torch.linspace(-bin_range, bin_range, bins, device=device)


def twohot_encode(x: Tensor, bins: Tensor) -> Tensor:
    """Scalars x (...) → twohot weights (..., K) around symlog(x), clipped to the bin range.
    The two weights are linear in symlog(x), so `Σ w_k b_k = symlog(x)` exactly inside the range."""
    y = symlog(x.float()).clamp(float(bins[0]), float(bins[-1]))
    K = bins.shape[0]
    lo = (torch.searchsorted(bins, y.contiguous(), right=True) - 1).clamp(0, K - 2)
    b_lo, b_hi = bins[lo], bins[lo + 1]
    w_hi = ((y - b_lo) / (b_hi - b_lo)).clamp(0.0, 1.0)
    out = torch.zeros(*y.shape, K, device=y.device, dtype=torch.float32)
    out.scatter_(-1, lo[..., None], (1.0 - w_hi)[..., None])
    out.scatter_add_(-1, (lo + 1)[..., None], w_hi[..., None])
    return out


def twohot_decode(logits: Tensor, bins: Tensor) -> Tensor:
    """Logits over bins (..., K) → scalar symexp(Σ softmax(logits)_k b_k) (...)."""
    return symexp((torch.softmax(logits.float(), dim=-1) * bins).sum(-1))


def twohot_nll(logits: Tensor, x: Tensor, bins: Tensor) -> Tensor:
    """−ln p(x) under the twohot distribution: cross-entropy to twohot(x), per element (...)."""
    return -(twohot_encode(x, bins) * F.log_softmax(logits.float(), dim=-1)).sum(-1)


# --------------------------------------------------------------------------- MTP alignment


def policy_distances(L: int) -> tuple[int, ...]:
    """Policy MTP distances 1 … L (distance 1 = the action to take after seeing frame t)."""
    return tuple(range(1, L + 1))


def reward_distances(L: int) -> tuple[int, ...]:
    """Reward MTP distances 0 … L − 1 (distance 0 = the reward of entering frame t)."""
    return tuple(range(L))


def mtp_targets(x: Tensor, distances: Sequence[int], valid: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per-step values x (B, T, ...) → targets (B, T, L, ...) with targets[:, t, l] = x[:, t + n_l],
    and mask (B, T, L): t + n_l inside the window and `valid` (B, T) there (e.g. an action label)."""
    B, T = x.shape[:2]
    n = torch.as_tensor(list(distances), device=x.device, dtype=torch.long)
    idx = torch.arange(T, device=x.device)[:, None] + n[None, :]  # (T, L)
    inside = idx < T
    idx = idx.clamp(max=T - 1)
    targets = x[:, idx]  # (B, T, L, ...)
    mask = inside[None].expand(B, -1, -1)
    if valid is not None:
        assert valid.shape == (B, T), f"valid must be (B, T) = {(B, T)}, got {tuple(valid.shape)}"
        mask = mask & valid.bool()[:, idx]
    return targets, mask


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of x over the True entries of mask (0 when there are none, keeping the graph)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def weighted_masked_mean(x: Tensor, mask: Tensor, weight: Tensor) -> Tensor:
    """Σ w·x / Σ w over the True entries of mask, `weight` (≥ 0) broadcast to x; entries outside the
    mask are never read (an infinite weight there is harmless); 0 when nothing weighs."""
    w = torch.where(mask.bool(), weight.float().expand_as(x), 0.0)
    return (x * w).sum() / w.sum().clamp_min(1e-12)


def mtp_nll(log_prob: Tensor, mask: Tensor, weight: Tensor | None = None) -> Tensor:
    """BC / reward term of `eq:bcrm`: −ln p of the MTP targets, mean over the valid (B, T, L); with
    `weight` (broadcastable to them, ≥ 0) the weighted mean over the valid ones (0 when none weigh)."""
    assert log_prob.shape == mask.shape, f"log_prob {tuple(log_prob.shape)} vs mask {tuple(mask.shape)}"
    if weight is None:
        return masked_mean(-log_prob.float(), mask)
    return weighted_masked_mean(-log_prob.float(), mask, weight)


# --------------------------------------------------------------------------- distributions


def categorical_log_prob(logits: Tensor, index: Tensor) -> Tensor:
    """ln softmax(logits)[index]: logits (..., n), index (...) → (...)."""
    return torch.gather(F.log_softmax(logits.float(), -1), -1, index.long()[..., None])[..., 0]


def categorical_kl(logits_p: Tensor, logits_q: Tensor) -> Tensor:
    """KL[p ‖ q] = Σ p (ln p − ln q) of two categoricals given by logits (..., n) → (...)."""
    lp, lq = F.log_softmax(logits_p.float(), -1), F.log_softmax(logits_q.float(), -1)
    return (lp.exp() * (lp - lq)).sum(-1)


def categorical_entropy(logits: Tensor) -> Tensor:
    lp = F.log_softmax(logits.float(), -1)
    return -(lp.exp() * lp).sum(-1)


def bernoulli_log_prob(logits: Tensor, bits: Tensor) -> Tensor:
    """Σ over the n bits of ln p(bit): logits (..., n), bits (..., n) in {0, 1} → (...)."""
    b = bits.float()
    lg = logits.float()
    return (b * F.logsigmoid(lg) + (1 - b) * F.logsigmoid(-lg)).sum(-1)


def bernoulli_kl(logits_p: Tensor, logits_q: Tensor) -> Tensor:
    """Σ over bits of KL[Bern(σ(p)) ‖ Bern(σ(q))] (..., n) → (...)."""
    p, q = logits_p.float(), logits_q.float()
    pp = torch.sigmoid(p)
    return (pp * (F.logsigmoid(p) - F.logsigmoid(q)) + (1 - pp) * (F.logsigmoid(-p) - F.logsigmoid(-q))).sum(-1)


def bernoulli_entropy(logits: Tensor) -> Tensor:
    lg = logits.float()
    p = torch.sigmoid(lg)
    return -(p * F.logsigmoid(lg) + (1 - p) * F.logsigmoid(-lg)).sum(-1)


# --------------------------------------------------------------------------- returns, value, PMPO


def lambda_returns(reward: Tensor, value: Tensor, cont: Tensor, gamma: float, lam: float) -> Tensor:
    """TD(λ) returns over imagined states s_0 … s_H (inputs (B, H + 1); reward[:, t] is received on
    entering s_t, so reward[:, 0] is unused; cont[:, t] = c_t, 0 where s_t is terminal):
        R_t = r_{t+1} + γ c_{t+1} ((1 − λ) v_{t+1} + λ R_{t+1}),   R_H = v_H.
    Returns (B, H): R_0 … R_{H−1}."""
    assert reward.shape == value.shape == cont.shape and reward.ndim == 2, \
        f"reward {tuple(reward.shape)}, value {tuple(value.shape)}, cont {tuple(cont.shape)} must all be (B, H + 1)"
    H = reward.shape[1] - 1
    assert H >= 1, "need at least one imagined step (H + 1 ≥ 2 states)"
    out = []
    ret = value[:, H]
    for t in reversed(range(H)):
        ret = reward[:, t + 1] + gamma * cont[:, t + 1] * ((1 - lam) * value[:, t + 1] + lam * ret)
        out.append(ret)
    return torch.stack(out[::-1], dim=1)


def continuation_nll(logits: Tensor, terminal: Tensor, mask: Tensor, weight: Tensor | None = None) -> Tensor:
    """−ln p(continues_t) with target 1 − terminal_t: binary cross-entropy of the continuation logits
    (..., ) at the frames where `mask` holds, mean over them (0 when there are none); with `weight`
    (same shape, > 0) the weighted mean (`agent.continuation_weight: step`)."""
    assert logits.shape == terminal.shape == mask.shape, \
        f"logits {tuple(logits.shape)}, terminal {tuple(terminal.shape)}, mask {tuple(mask.shape)} must match"
    nll = F.binary_cross_entropy_with_logits(logits.float(), 1.0 - terminal.float(), reduction="none")
    if weight is None:
        return masked_mean(nll, mask.bool())
    return weighted_masked_mean(nll, mask, weight)


def predicted_ends(cont_prob: Tensor, threshold: float = 0.5) -> tuple[Tensor, Tensor]:
    """Imagined continuation probabilities p (B, H + 1) of s_0 … s_H → (c, acts):
    c (B, H + 1) the c_t of `lambda_returns` — p_t before the first predicted end e (first t ≥ 1 with
    p_t < threshold), 0 at e and after it; acts (B, H) True for the states s_0 … s_{H−1} that come
    before e (they take an action and enter the policy and value losses). Entry 0 of p is the last
    context frame, a real one: c_0 is unused and s_0 always acts."""
    assert cont_prob.ndim == 2 and cont_prob.shape[1] >= 2, f"cont_prob must be (B, H + 1 ≥ 2), got {tuple(cont_prob.shape)}"
    p = cont_prob.float()
    end = p < threshold
    end[:, 0] = False
    ended = torch.cumsum(end.long(), dim=1) > 0  # (B, H + 1): at or after the first end
    c = torch.where(ended, torch.zeros_like(p), p)
    before = torch.cumsum(ended.long(), dim=1) == 0  # strictly before the first end
    return c, before[:, :-1]


def value_loss(value_logits: Tensor, returns: Tensor, bins: Tensor, mask: Tensor | None = None) -> Tensor:
    """`eq:val`: −ln p_θ(R^λ_t | s_t) under the symexp twohot value head, mean over states.
    The returns are targets (detached)."""
    nll = twohot_nll(value_logits, returns.detach(), bins)
    return masked_mean(nll, torch.ones_like(nll, dtype=torch.bool) if mask is None else mask)


def pmpo_loss(log_prob: Tensor, advantage: Tensor, kl: Tensor, alpha: float, beta: float,
              mask: Tensor | None = None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """`eq:pol` over all imagined states (any shape; `mask` selects valid ones).

    log_prob: ln π_θ(a_i|s_i) of the rollout's actions; advantage: A_i = R^λ_i − v_i (only its sign
    is used); kl: KL[π_θ(·|s_i) ‖ π_prior(·|s_i)] (the reverse direction).
    Returns (terms, metrics): terms `pmpo_neg` = (1 − α)/|D−| Σ_{D−} ln π, `pmpo_pos` =
    −α/|D+| Σ_{D+} ln π, `prior_kl` = β/N Σ KL — the policy loss is their sum."""
    assert log_prob.shape == advantage.shape == kl.shape, \
        f"log_prob {tuple(log_prob.shape)}, advantage {tuple(advantage.shape)}, kl {tuple(kl.shape)} must match"
    valid = torch.ones_like(log_prob, dtype=torch.bool) if mask is None else mask.bool()
    adv = advantage.detach()
    pos, neg = (adv >= 0) & valid, (adv < 0) & valid
    lp = log_prob.float()
    terms = {
        "pmpo_neg": (1 - alpha) * masked_mean(lp, neg),
        "pmpo_pos": -alpha * masked_mean(lp, pos),
        "prior_kl": beta * masked_mean(kl.float(), valid),
    }
    n = valid.sum().clamp_min(1)
    metrics = {"pos_frac": pos.sum() / n, "adv_mean": masked_mean(adv.float(), valid),
               "adv_abs": masked_mean(adv.float().abs(), valid)}
    return terms, {k: v.detach() for k, v in metrics.items()}
