"""Imagination training (paper §3.3 "Reinforcement learning", `eq:val`, `eq:pol`).

One rollout per dataset context: the frozen world model continues each context for H frames with
`dreamer4.sampling.InteractiveSampler` (K shortcut steps per frame, KV cache, past frames
re-noised to τ_ctx), the action of every step drawn from the current policy head; the reward head
annotates rewards and the value head values; λ-returns give targets for the value head and
advantage signs for PMPO, whose prior is a frozen copy of the BC policy head.

Rollout bookkeeping (imagined states s_0 … s_H, features h_t = agent-token outputs):
    s_0        the last context frame (h_0 from the context prefill pass)
    a_{t+1}    ~ π(·|h_t), distance-1 policy head; conditions frame t + 1
    s_{t+1}    generated frame; h_{t+1} from its cache-write pass (the pass that also commits it,
               at τ_ctx — exactly what the acting policy sees in the real env, `agent.policy`)
    r_{t+1}    reward head distance 0 at h_{t+1} (the reward of entering s_{t+1})
    v_t        value head at h_t
    c_t        with `agent.continuation`: the continuation head's P(s_t not terminal) at h_t, until
               the first predicted end (P < ½), where c = 0 and the rollout stops counting
               (`losses.predicted_ends`); without it 1 (imagined states never end)
Policy loss over s_0 … s_{H−1} with the actions a_1 … a_H; value loss on the same states — only
those before a predicted end (a terminal state takes no action).

Notable choices
- The transformer, task embedding and reward head are frozen (the paper's footnote: finetuning
  the transformer too needs the dynamics/BC/reward losses kept on); only policy and value heads
  learn. Rollouts run without gradients; the heads are re-applied to the detached features, so
  the update costs two small MLPs.
- `TaskConditioned` adapts an `AgentModel` to the sampler's model interface: it feeds the task
  tokens into every pass and keeps the agent outputs of the last cache-write pass. The sampler
  runs under `torch.inference_mode`; features are cloned out of it before the update.
- Returns bootstrap from the current value head (no slow target network), advantages use its
  estimate at the same state; PMPO only needs their sign.

Dimension letters: B rollouts (= contexts), Tc context frames, H horizon, F feature width.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dreamer4.agent import losses as L
from dreamer4.agent.heads import AgentModel, PolicyHead
from dreamer4.config import AgentConfig, ObjectiveConfig, SamplingConfig
from dreamer4.objectives import LossOutput
from dreamer4.sampling import InteractiveSampler


class TaskConditioned(nn.Module):
    """An `AgentModel` seen as a plain dynamics model by `InteractiveSampler` (see module doc)."""

    def __init__(self, agent: AgentModel):
        super().__init__()
        self.agent = agent
        self.tokens: Tensor | None = None  # (B, A, D) task tokens of the current stream
        self.last_agent: Tensor | None = None  # (B, T, A, D) agent outputs of the last write pass

    # the attributes the sampler reads
    @property
    def k_max(self) -> int:
        return self.agent.dynamics.k_max

    @property
    def context(self) -> int:
        return self.agent.dynamics.context

    @property
    def latent_tokens(self) -> int:
        return self.agent.dynamics.latent_tokens

    @property
    def latent_dim(self) -> int:
        return self.agent.dynamics.latent_dim

    @property
    def space(self):
        return self.agent.dynamics.space

    def init_cache(self, batch_size: int):
        return self.agent.dynamics.init_cache(batch_size)

    def set_task(self, task: Tensor) -> None:
        with torch.no_grad():
            self.tokens = self.agent.heads.task(task)
        self.last_agent = None

    def forward(self, z, tau, d, action=None, action_mask=None, single_image=None, agent=None, cache=None,
                write: bool = False):
        if self.tokens is None:
            raise RuntimeError("call set_task(task) before streaming")
        B, T = z.shape[:2]
        if self.tokens.shape[0] != B:
            raise ValueError(f"task tokens are for {self.tokens.shape[0]} streams, the pass has {B}")
        tokens = self.tokens[:, None].expand(B, T, -1, -1)
        out = self.agent.dynamics(z, tau, d, action, action_mask, single_image, agent=tokens, cache=cache,
                                  write=write)
        if write:
            self.last_agent = out.agent
        return out

    def features(self) -> Tensor:
        """Features of the last committed frame (B, F), as a normal (non-inference) tensor."""
        return AgentModel.features(self.last_agent[:, -1]).clone()


def rollout(agent: AgentModel, objective: ObjectiveConfig, sampling: SamplingConfig, context: Tensor, task: Tensor,
            horizon: int, context_action=None, context_mask: Tensor | None = None,
            generator: torch.Generator | None = None, greedy: bool = False) -> dict:
    """Imagine `horizon` frames after each context (B, Tc, N_b, D_b) under its task (B,), actions from
    the agent's current policy head. Returns features (B, H + 1, F) of s_0 … s_H, the actions
    a_1 … a_H (the space's value format with leading (B, H)) and the latents z (B, H, N_b, D_b)."""
    model = TaskConditioned(agent)
    sampler = InteractiveSampler(model, objective, sampling)
    B = context.shape[0]
    model.set_task(task)
    sampler.reset(B, context=context, context_action=context_action, context_mask=context_mask,
                  generator=generator, device=context.device)
    feats, acts, zs = [model.features()], [], []
    with torch.inference_mode():
        for _ in range(horizon):
            a = agent.heads.policy.sample(agent.heads.act_logits(feats[-1]), generator=generator, greedy=greedy)
            zs.append(sampler.step(a, generator=generator))
            acts.append(a)
            feats.append(model.features())
    space = agent.space
    if len(space.components) == 1:
        actions = torch.stack(acts, dim=1).clone()
    else:
        actions = {c.name: torch.stack([a[c.name] for a in acts], dim=1).clone() for c in space.components}
    return {"features": torch.stack(feats, dim=1).clone(), "action": actions,
            "z": torch.cat(zs, dim=1).clone()}


@torch.no_grad()
def annotate(agent: AgentModel, h: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The frozen heads' reading of rollout features h (B, H + 1, F): rewards r_t (B, H + 1; r_0
    unused), P(continues) (B, H + 1; ones without a continuation head), c_t until the first predicted
    end, and which states s_0 … s_{H−1} act (B, H)."""
    heads = agent.heads
    B, H = h.shape[0], h.shape[1] - 1
    reward = heads.reward_now(h)
    p_cont = heads.continue_prob(h)
    if heads.continuation is not None:
        cont, acts = L.predicted_ends(p_cont)
    else:
        cont, acts = p_cont, torch.ones(B, H, dtype=torch.bool, device=h.device)
    return reward, p_cont, cont, acts


def fit_value(agent: AgentModel, features: Tensor, cfg: AgentConfig, steps: int, lr: float) -> dict[str, float]:
    """Value warm-up (`imagine.value_warmup`, a departure): `steps` TD updates of the value head alone
    on fixed rollouts (features (N, H + 1, F) of the BC prior's play), each against λ-returns from
    its current estimate, with its own Adam (the run's optimizer is untouched). A value head that
    starts at 0 needs ~1/(1 − γλ) TD sweeps to reach returns that bootstrap from it; until then
    R^λ > v almost everywhere, and PMPO's advantage signs say "positive" regardless of the action.
    Returns the mean advantage and positive share before and after."""
    heads = agent.heads
    h = features.detach()
    reward, _, cont, acts = annotate(agent, h)
    H = h.shape[1] - 1
    opt = torch.optim.Adam(heads.value.parameters(), lr=lr)

    @torch.no_grad()
    def td_targets() -> tuple[Tensor, Tensor]:
        """(λ-returns, advantages) from the value head's current estimate, as `imagination_loss` has them."""
        value = L.twohot_decode(heads.value_logits(h), heads.bins)
        returns = L.lambda_returns(reward, value, cont, cfg.gamma, cfg.lam)
        return returns, returns - value[:, :H]

    before = td_targets()[1][acts]
    for _ in range(steps):
        loss = L.value_loss(heads.value_logits(h[:, :H]), td_targets()[0], heads.bins, mask=acts)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    after = td_targets()[1][acts]
    return {"adv_mean_before": float(before.mean()), "pos_frac_before": float((before >= 0).float().mean()),
            "adv_mean_after": float(after.mean()), "pos_frac_after": float((after >= 0).float().mean()),
            "steps": steps, "rollouts": int(h.shape[0])}


def imagination_loss(agent: AgentModel, prior: PolicyHead, features: Tensor, actions, cfg: AgentConfig,
                     policy_scale: float = 1.0, value_scale: float = 1.0) -> LossOutput:
    """PMPO policy loss + twohot value loss on one batch of rollouts (features (B, H + 1, F)).

    Terms: `policy` (= pmpo_neg + pmpo_pos + prior_kl, in nats) and `value`, already scaled."""
    heads = agent.heads
    H = features.shape[1] - 1
    h = features.detach()
    with torch.no_grad():
        reward, p_cont, cont, acts = annotate(agent, h)
        value = L.twohot_decode(heads.value_logits(h), heads.bins)  # (B, H + 1)
        returns = L.lambda_returns(reward, value, cont, cfg.gamma, cfg.lam)  # (B, H)
        advantage = returns - value[:, :H]
        prior_logits = prior(h[:, :H], index=0)
    logits = heads.act_logits(h[:, :H])  # (B, H, O)
    log_prob = heads.policy.log_prob(logits, actions)
    kl = heads.policy.kl(logits, prior_logits)
    pmpo, pm = L.pmpo_loss(log_prob, advantage, kl, cfg.pmpo_alpha, cfg.pmpo_beta, mask=acts)
    policy = sum(pmpo.values())
    value_loss = L.value_loss(heads.value_logits(h[:, :H]), returns, heads.bins, mask=acts)
    metrics = {**{k: v.detach() for k, v in pmpo.items()}, **pm,
               "return": L.masked_mean(returns, acts), "reward": reward[:, 1:].mean(), "value": value.mean(),
               "term_rate": (1 - p_cont[:, 1:]).mean(), "ended": (p_cont[:, 1:] < 0.5).any(1).float().mean(),  # share of rollouts with a predicted end
               
               "entropy": heads.policy.entropy(logits).mean().detach(), "kl": kl.mean().detach()}
    return LossOutput(terms={"policy": policy_scale * policy, "value": value_scale * value_loss}, metrics=metrics)
