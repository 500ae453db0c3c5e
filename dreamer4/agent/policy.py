"""Acting from pixels only (paper §4.1 "raw pixel inputs"): a batched policy over many envs.

Per env step, for N environments at once:

    frame_t (N, H, W, 3) uint8 ──Tokenizer.encode_step──▶ z_t (N, N_b, D_b)        (tokenizer KV cache)
    z_t, corrupted to the signal level τ_obs, action a_t (the one that led to frame t; unlabeled
    at the first frame), task tokens of each env's current prompt
        ──DynamicsModel write pass──▶ agent outputs h_t                               (dynamics KV cache)
    h_t ──policy head, distance 1──▶ a_{t+1}

Nothing but the rendered frame enters: no inventory, no world state. The tokenizer and the dynamics
model stream with their KV caches (sliding windows of their contexts), so an episode may be far
longer than either context.

τ_obs: the world-model agents read frames at the sampler's context level (`sampling.context_signal`
snapped to the K_max grid, 10% noise), the level their imagination rollouts and the sampler's
context frames use (the model never trains at τ = 1: the shortcut grid stops at 1 − d_min). The BC-
from-scratch baseline trains on clean inputs and reads them clean (τ = 1). Context frames enter at
d = d_min, as in the sampler. The corruption noise and the action sampling use the policy's own
seeded generator, so (seed, frames) → actions is deterministic. Precision: `train.precision` (bf16
autocast halves the small profile's acting cost, dominated by the tokenizer encoder; one stream
keeps one precision, as the KV cache requires).

Tasks may change between steps (the prompt ladder); the agent tokens of past frames in the cache keep
the task they were written with, the current frame gets the current one.
"""

from __future__ import annotations

import numpy as np
import torch

from dreamer4.agent.heads import AgentModel
from dreamer4.objectives import corrupt
from dreamer4.sampling import snap_signal
from dreamer4.train.loop import autocast


def observation_signal(cfg) -> float:
    """τ_obs at which an agent of `cfg` reads real frames (see the module docstring)."""
    if cfg.agent.world_model:
        return snap_signal(cfg.sampling.context_signal, cfg.objective.k_max)
    return 1.0


class PixelPolicy:
    """`act(frames, tasks) -> actions` for N envs in lockstep; `reset(N)` at the episodes' start."""

    def __init__(self, tokenizer, agent: AgentModel, signal: float, seed: int = 0, greedy: bool = False,
                 device: torch.device | str = "cpu", precision: str = "fp32"):
        self.tokenizer, self.agent = tokenizer.eval(), agent.eval()
        self.signal, self.seed, self.greedy, self.precision = float(signal), int(seed), greedy, precision
        self.device = torch.device(device)
        self.d_min = 1.0 / agent.dynamics.k_max
        agent.dynamics.tau_index(torch.tensor([self.signal]))  # must be on the K_max grid
        self.n = 0

    @classmethod
    def from_config(cls, cfg, tokenizer, agent: AgentModel, seed: int = 0, device="cpu") -> PixelPolicy:
        return cls(tokenizer, agent, observation_signal(cfg), seed=seed, greedy=not cfg.diamond.sample,
                   device=device, precision=cfg.train.precision)

    def reset(self, n: int, seed: int | None = None) -> None:
        """Start n new episodes (empty caches, no previous action)."""
        self.n = n
        self.tok_cache = self.tokenizer.init_cache(n)
        self.dyn_cache = self.agent.dynamics.init_cache(n)
        self.prev = None
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed if seed is None else int(seed))

    @torch.inference_mode()
    def features(self, frames: np.ndarray, tasks: np.ndarray) -> torch.Tensor:
        """Observe one frame per env (N, H, W, 3) uint8 under tasks (N,) → features h_t (N, F)."""
        if frames.shape[0] != self.n or len(tasks) != self.n:
            raise ValueError(f"policy was reset for {self.n} envs, got {frames.shape[0]} frames / {len(tasks)} tasks")
        x = torch.as_tensor(np.ascontiguousarray(frames), device=self.device)
        z = self.tokenizer.encode_step(x, self.tok_cache)[:, None].float()  # (N, 1, N_b, D_b)
        tau = torch.full((self.n, 1), self.signal, device=self.device)
        if self.signal < 1.0:
            z = corrupt(z, torch.randn(z.shape, generator=self.generator, device=self.device), tau)
        d = torch.full((self.n, 1), self.d_min, device=self.device)
        task = torch.as_tensor(np.asarray(tasks), device=self.device, dtype=torch.long)
        action, mask = None, None
        if self.prev is not None:
            action, mask = self._as_step(self.prev), torch.ones(self.n, 1, dtype=torch.bool, device=self.device)
        _, h = self.agent(z, tau, d, task, action, mask, cache=self.dyn_cache, write=True)
        return h[:, 0]

    def _as_step(self, action):
        if isinstance(action, dict):
            return {k: v[:, None] for k, v in action.items()}
        return action[:, None]

    @torch.inference_mode()
    def act(self, frames: np.ndarray, tasks: np.ndarray):
        """Frames (N, H, W, 3) uint8 and task ids (N,) → actions (N,) int64 numpy (Crafter) or a dict
        of numpy arrays per component."""
        with autocast(self.precision, self.device):
            h = self.features(frames, tasks).float()
        action = self.agent.heads.policy.sample(self.agent.heads.act_logits(h), generator=self.generator,
                                                greedy=self.greedy)
        self.prev = action
        if isinstance(action, dict):
            return {k: v.cpu().numpy() for k, v in action.items()}
        return action.cpu().numpy()
