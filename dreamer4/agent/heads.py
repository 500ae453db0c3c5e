"""Agent tokens and heads on the world model (paper §3.3 "Imagination Training", `eq:bcrm`).

- `TaskEmbedding`: the agent tokens' input. One-hot task over the loader's task ids (`task_names`:
  `envs.tasks.AGENT_TASKS` for Crafter, the paper's 20 tasks for VPT imports) → linear → A tokens of
  width D (the paper uses one-hot indicators and notes text embeddings would do).
  `task_input="none"` (the no-task variants) zeroes the one-hot, so the tokens get only the
  linear layer's bias: one learned constant, the same for every task.
- The agent tokens sit in the dynamics model's agent slot (`DynamicsModel(agent_tokens=A)`): they
  attend to every group in space and time, nothing attends back, so the world model's predictions
  cannot depend on the task (tested: bit-identical predictions under different tasks).
- `MTPHead`: a small MLP trunk (RMSNorm → [Linear → SiLU] × layers) shared by L output layers,
  one per MTP distance (`agent.losses.policy_distances` / `reward_distances` define what each
  predicts). `PolicyHead` outputs logits of a categorical (Crafter) or vectorized binary
  (keyboard keys) distribution per action component; `reward` and `value` output symexp twohot
  logits over `agent.bins` bins (zero-initialised output layers, so both start at exactly 0).
  `continuation` (with `agent.continuation`; a departure, docs/departures.md `continuation_head`):
  one Bernoulli logit "the episode continues at frame t" (distance 0), the c_t of `eq:val`.
- `AgentModel` = dynamics model + heads: one forward gives the world model's prediction and the
  agent features h (B, T, A·D) (the A agent-token outputs concatenated).

Dimension letters: B batch, T frames, A agent tokens, D model width, F = A·D head input,
L MTP distances, O policy logits, K twohot bins.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import Tensor, nn

from dreamer4.actions import ActionSpace, ActionValue
from dreamer4.agent import losses as L
from dreamer4.config import AgentConfig, Config, DynamicsConfig
from dreamer4.errors import ConfigError
from dreamer4.dynamics import DynamicsModel, DynamicsOutput
from dreamer4.envs.tasks import AGENT_TASKS, PAPER_TASKS
from dreamer4.nn.norms import RMSNorm


# --------------------------------------------------------------------------- building blocks


class TaskError(ConfigError):
    """A task id the agent's task input does not know (one line at the CLI, exit 2)."""


class TaskEmbedding(nn.Module):
    """Task ids (B,) → agent-token inputs (B, A, D); see the module docstring."""

    def __init__(self, num_tasks: int, tokens: int, width: int, task_input: str = "onehot"):
        super().__init__()
        if task_input not in ("onehot", "none"):
            raise ConfigError(f"agent.task_input={task_input!r} is not one of 'onehot', 'none'")
        self.num_tasks, self.tokens, self.width, self.task_input = num_tasks, tokens, width, task_input
        self.proj = nn.Linear(num_tasks, tokens * width)
        nn.init.normal_(self.proj.weight, std=0.02)
        nn.init.normal_(self.proj.bias, std=0.02)

    def forward(self, task: Tensor) -> Tensor:
        task = task.long()
        bad = (task < 0) | (task >= self.num_tasks)
        if bool(bad.any()):
            raise TaskError(f"task id {int(task[bad][0])} outside [0, {self.num_tasks - 1}]: the agent's task "
                            f"input knows {self.num_tasks} tasks (heads.task_names: envs.tasks.AGENT_TASKS for "
                            f"Crafter, the paper's 20 for VPT), and loader.tasks / the prompt ladder must index them")
        onehot = nn.functional.one_hot(task, self.num_tasks).to(self.proj.weight.dtype)
        if self.task_input == "none":
            onehot = torch.zeros_like(onehot)
        return self.proj(onehot).view(*task.shape, self.tokens, self.width)


def mlp(in_dim: int, hidden: int, layers: int) -> tuple[nn.Module, int]:
    """RMSNorm → [Linear → SiLU] × layers; returns the trunk and its output width."""
    mods: list[nn.Module] = [RMSNorm(in_dim)]
    dim = in_dim
    for _ in range(layers):
        mods += [nn.Linear(dim, hidden), nn.SiLU()]
        dim = hidden
    return nn.Sequential(*mods), dim


class MTPHead(nn.Module):
    """Features (..., F) → outputs (..., L, out): a shared trunk, one output layer per distance."""

    def __init__(self, in_dim: int, hidden: int, layers: int, out_dim: int, distances: tuple[int, ...],
                 zero_init: bool = False):
        super().__init__()
        self.distances = tuple(distances)
        self.trunk, dim = mlp(in_dim, hidden, layers)
        self.out = nn.ModuleList(nn.Linear(dim, out_dim) for _ in self.distances)
        if zero_init:  # reward/value start at exactly 0 (DreamerV3)
            for lin in self.out:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, h: Tensor, index: int | None = None) -> Tensor:
        """All distances (..., L, out), or only output layer `index` (..., out)."""
        x = self.trunk(h)
        if index is not None:
            return self.out[index](x)
        return torch.stack([lin(x) for lin in self.out], dim=-2)


class PolicyHead(MTPHead):
    """MTP policy over an action space: per component a categorical (n logits) or a vector of
    n independent binaries (n logits). Logits of all components are concatenated (..., O)."""

    def __init__(self, space: ActionSpace, in_dim: int, hidden: int, layers: int, distances: tuple[int, ...]):
        for c in space.components:
            if c.kind == "continuous":
                raise ConfigError(f"action space {space.name!r}: the policy head supports categorical and "
                                  f"binary components, not continuous {c.name!r}")
        self.space = space
        self.splits = tuple(c.size for c in space.components)
        super().__init__(in_dim, hidden, layers, sum(self.splits), distances)

    # distribution math over concatenated logits (..., O); actions in the space's value format

    def _parts(self, logits: Tensor):
        return zip(self.space.components, logits.split(self.splits, dim=-1))

    def log_prob(self, logits: Tensor, action: ActionValue) -> Tensor:
        values = self.space.normalize(action)
        total = 0.0
        for c, lg in self._parts(logits):
            v = values[c.name]
            total = total + (L.categorical_log_prob(lg, v) if c.kind == "categorical" else L.bernoulli_log_prob(lg, v))
        return total

    def kl(self, logits_p: Tensor, logits_q: Tensor) -> Tensor:
        """KL[p ‖ q], summed over components (independent given the state)."""
        total = 0.0
        for (c, lp), (_, lq) in zip(self._parts(logits_p), self._parts(logits_q)):
            total = total + (L.categorical_kl(lp, lq) if c.kind == "categorical" else L.bernoulli_kl(lp, lq))
        return total

    def entropy(self, logits: Tensor) -> Tensor:
        total = 0.0
        for c, lg in self._parts(logits):
            total = total + (L.categorical_entropy(lg) if c.kind == "categorical" else L.bernoulli_entropy(lg))
        return total

    def sample(self, logits: Tensor, generator: torch.Generator | None = None, greedy: bool = False) -> ActionValue:
        """Draw an action (leading dims of logits); `greedy`: the most likely one."""
        out = {}
        for c, lg in self._parts(logits.float()):
            lead = lg.shape[:-1]
            if c.kind == "categorical":
                if greedy:
                    out[c.name] = lg.argmax(-1)
                else:
                    probs = torch.softmax(lg.reshape(-1, c.size), -1)
                    out[c.name] = torch.multinomial(probs, 1, generator=generator).view(lead)
            else:
                p = torch.sigmoid(lg)
                if greedy:
                    out[c.name] = (p > 0.5).long()
                else:
                    u = torch.rand(p.shape, generator=generator, device=p.device)
                    out[c.name] = (u < p).long()
        return out if len(out) > 1 else out[self.space.components[0].name]


class ContinuationHead(nn.Module):
    """Features (..., F) → the logit of "the episode continues at this frame" (...)."""

    # Starts at P(continue) = σ(5) ≈ 0.993 (deaths are rare: ~3e-4 per step in the small data), so an
    # untrained head neither ends imagined rollouts nor dominates the first updates.
    INIT_LOGIT = 5.0

    def __init__(self, in_dim: int, hidden: int, layers: int):
        super().__init__()
        self.trunk, dim = mlp(in_dim, hidden, layers)
        self.out = nn.Linear(dim, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.constant_(self.out.bias, self.INIT_LOGIT)

    def forward(self, h: Tensor) -> Tensor:
        return self.out(self.trunk(h))[..., 0]


class AgentHeads(nn.Module):
    """Task embedding + policy (MTP), reward (MTP, twohot), value (twohot) and, with
    `agent.continuation`, continuation (Bernoulli) heads."""

    def __init__(self, space: ActionSpace, width: int, cfg: AgentConfig, num_tasks: int):
        super().__init__()
        self.cfg = cfg
        F = cfg.tokens * width
        self.task = TaskEmbedding(num_tasks, cfg.tokens, width, cfg.task_input)
        self.policy = PolicyHead(space, F, cfg.head_hidden, cfg.head_layers, L.policy_distances(cfg.mtp))
        self.reward = MTPHead(F, cfg.head_hidden, cfg.head_layers, cfg.bins, L.reward_distances(cfg.mtp),
                              zero_init=True)
        self.value = MTPHead(F, cfg.head_hidden, cfg.head_layers, cfg.bins, (0,), zero_init=True)
        self.continuation = ContinuationHead(F, cfg.head_hidden, cfg.head_layers) if cfg.continuation else None
        self.register_buffer("bins", L.twohot_bins(cfg.bins, cfg.bin_range), persistent=False)

    # the quantities imagination and acting need (distance 1 policy, distance 0 reward)

    def act_logits(self, h: Tensor) -> Tensor:
        """Logits of the action to take now (distance 1) (..., O)."""
        return self.policy(h, index=0)

    def reward_now(self, h: Tensor) -> Tensor:
        """Expected reward of entering the current frame (distance 0) (...)."""
        return L.twohot_decode(self.reward(h, index=0), self.bins)

    def value_logits(self, h: Tensor) -> Tensor:
        return self.value(h, index=0)

    def continue_prob(self, h: Tensor) -> Tensor:
        """P(the episode continues at the current frame) (...); 1 without a continuation head (c_t ≡ 1)."""
        if self.continuation is None:
            return torch.ones(h.shape[:-1], device=h.device)
        return torch.sigmoid(self.continuation(h).float())


# --------------------------------------------------------------------------- world model + agent


def task_names(action_space: str) -> tuple[str, ...]:
    """The tasks whose positions are the loader's task ids (docs/data.md "Tasks"): Crafter datasets
    use `envs.tasks.AGENT_TASKS` (22 achievements), keyboard/mouse (VPT) imports the paper's 20 tasks."""
    return AGENT_TASKS if action_space == "crafter" else PAPER_TASKS


def agent_dynamics_config(cfg: Config) -> DynamicsConfig:
    """`cfg.dynamics` with the agent slot the agent phases need (`agent.tokens` tokens)."""
    A = cfg.agent.tokens
    if cfg.dynamics.agent_tokens not in (0, A):
        raise ConfigError(f"dynamics.agent_tokens={cfg.dynamics.agent_tokens} disagrees with agent.tokens={A}; "
                          f"leave dynamics.agent_tokens at 0 (the agent phases set it to agent.tokens)")
    return dataclasses.replace(cfg.dynamics, agent_tokens=A)


class AgentModel(nn.Module):
    """The world model with agent tokens and heads (see the module docstring)."""

    def __init__(self, dynamics: DynamicsModel, heads: AgentHeads):
        super().__init__()
        if dynamics.agent_tokens != heads.cfg.tokens:
            raise ValueError(f"dynamics has {dynamics.agent_tokens} agent tokens, heads expect {heads.cfg.tokens}")
        self.dynamics, self.heads = dynamics, heads

    @classmethod
    def from_config(cls, cfg: Config) -> AgentModel:
        dc = agent_dynamics_config(cfg)
        dyn = DynamicsModel.from_config(cfg, dc)
        return cls(dyn, AgentHeads(dyn.space, dyn.width, cfg.agent, len(task_names(dc.action_space))))

    @property
    def space(self) -> ActionSpace:
        return self.dynamics.space

    def task_tokens(self, task: Tensor, T: int) -> Tensor:
        """Task ids (B,) → agent-token inputs for T frames (B, T, A, D)."""
        tok = self.heads.task(task)
        return tok[:, None].expand(-1, T, -1, -1)

    @staticmethod
    def features(agent_out: Tensor) -> Tensor:
        """Agent-token outputs (..., A, D) → head input (..., A·D)."""
        return agent_out.flatten(-2)

    def forward(self, z: Tensor, tau: Tensor, d: Tensor, task: Tensor, action: ActionValue | None = None,
                action_mask: Tensor | None = None, single_image: Tensor | None = None,
                cache=None, write: bool = False) -> tuple[DynamicsOutput, Tensor]:
        """World-model pass with task-conditioned agent tokens → (dynamics output, features (B, T, F))."""
        out = self.dynamics(z, tau, d, action, action_mask, single_image,
                            agent=self.task_tokens(task, z.shape[1]), cache=cache, write=write)
        return out, self.features(out.agent)

    def load_world_model(self, path: str | Path) -> None:
        """Initialise the dynamics part from a pretrained dynamics checkpoint (made without an agent
        slot): only the agent-token embedding may be missing from it."""
        from dreamer4.train.checkpoint import load_checkpoint

        state = load_checkpoint(path)["model"]
        ours = self.dynamics.state_dict()
        missing = [k for k in ours if k not in state and k != "agent_tokens_init"]
        unexpected = [k for k in state if k not in ours]
        shapes = [k for k in state if k in ours and state[k].shape != ours[k].shape]
        if missing or unexpected or shapes:
            raise ValueError(f"{path}: not a dynamics checkpoint of this architecture (missing {missing[:4]}, "
                             f"unexpected {unexpected[:4]}, other shapes {shapes[:4]})")
        self.dynamics.load_state_dict(state, strict=False)


def load_agent(cfg: Config, path: str | Path, device: torch.device | str = "cpu") -> AgentModel:
    """An `AgentModel` per `cfg` with the weights of an agent checkpoint (Phase 2 or 3).

    A continuation head the checkpoint has but `cfg` does not use is dropped (the Phase 3 A/B with
    c_t ≡ 1 starts from a Phase 2 run that trained one); one `cfg` needs but the checkpoint lacks is
    an error."""
    from dreamer4.train.checkpoint import CheckpointError, load_checkpoint, load_weights

    model = AgentModel.from_config(cfg)
    state = load_checkpoint(path, map_location=device)["model"]
    has = any(k.startswith("heads.continuation.") for k in state)
    if cfg.agent.continuation and not has:
        raise CheckpointError(f"agent checkpoint {str(path)!r} has no continuation head (trained with "
                              f"agent.continuation=false); retrain Phase 2 or set agent.continuation=false")
    if has and not cfg.agent.continuation:
        state = {k: v for k, v in state.items() if not k.startswith("heads.continuation.")}
    load_weights(model, state, f"agent checkpoint {str(path)!r}")
    return model.to(device).eval()


def num_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

