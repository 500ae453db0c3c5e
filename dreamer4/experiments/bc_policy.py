"""The FVD protocol's one fixed BC policy, shared by every row of the cascade (paper §4.4; the
protocol in docs/cascade.md "Measurement").

`bc_policy_stage` (a shared stage of `cascade run`, skipped when its output is current) trains ONE
behavioural-cloning policy: an MLP from a frame's tokenizer latent (and the action that led to it)
to the next action, trained with cross-entropy on the dataset's actions; deterministic given the
seed. `dreamer4.experiments.measure.measure_fvd` samples each next action of the generated videos
from it, from the frame just generated.

The BC policy is written here rather than taken from `dreamer4.agent`: the agent's BC
(`agent.world_model=false`) is a task-conditioned transformer that acts from pixels, so it would
re-encode every decoded frame and need a task; this one reads the generated latent directly.

Shapes: B batch, N_b × D_b the tokenizer bottleneck, A actions.
"""

from __future__ import annotations

import io
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dreamer4.config import Config
from dreamer4.experiments.measure import Protocol, TokenizerArtifacts, _hash, _set_threads, protocol
from dreamer4.io import atomic_write_bytes


class BCPolicy(nn.Module):
    """π(a_{t+1} | z_t, a_t): an MLP over one frame's latent (N_b·D_b) and the one-hot action that led
    to it (slot A = none, for a generated start frame and an episode's reset frame)."""

    def __init__(self, latent_shape: tuple[int, int], num_actions: int, hidden: int):
        super().__init__()
        self.latent_shape, self.num_actions = tuple(latent_shape), num_actions
        n = latent_shape[0] * latent_shape[1]
        self.net = nn.Sequential(nn.Linear(n + num_actions + 1, hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                                 nn.SiLU(), nn.Linear(hidden, num_actions))

    def forward(self, z: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        """z (B, N_b, D_b), prev (B,) in [0, A] (A = none) → logits (B, A)."""
        assert z.shape[1:] == self.latent_shape, f"latents {tuple(z.shape)} ≠ (B, *{self.latent_shape})"
        onehot = nn.functional.one_hot(prev, self.num_actions + 1).to(z.dtype)
        return self.net(torch.cat([z.flatten(1), onehot], dim=1))

    def actor(self, batch_size: int, generator: torch.Generator):
        """A sampler policy callback `(latent (B, N_b, D_b), t) -> action (B,)` for one batch of videos:
        samples from π with `generator`, remembering each chosen action as the next frame's a_t."""
        prev = torch.full((batch_size,), self.num_actions, dtype=torch.long)

        @torch.inference_mode()
        def act(z: torch.Tensor, t: int) -> torch.Tensor:
            nonlocal prev
            probs = self(z.float().cpu(), prev).softmax(-1)
            prev = torch.multinomial(probs, 1, generator=generator)[:, 0]
            return prev.to(z.device)

        return act


def _bc_examples(ds, infos, latents_dir: Path, num_actions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z_t, a_t, a_{t+1}) for every transition of the episodes; a_t = none at the reset frame."""
    from dreamer4.train.dynamics import latent_file

    zs, prevs, nexts = [], [], []
    for info in infos:
        z = np.load(latent_file(latents_dir, info.file))
        action = ds.read(info).action.astype(np.int64)  # action[t] led to frame t; action[0] is the reset
        prev = action[:-1].copy()
        prev[0] = num_actions
        zs.append(z[:-1])
        prevs.append(prev)
        nexts.append(action[1:])
    return np.concatenate(zs), np.concatenate(prevs), np.concatenate(nexts)


def train_bc_policy(z: np.ndarray, prev: np.ndarray, target: np.ndarray, num_actions: int, prot: Protocol,
                    seed: int) -> BCPolicy:
    """Cross-entropy on uniformly drawn transitions; fp32, seeded (same inputs + seed → same weights)."""
    torch.manual_seed(seed)
    policy = BCPolicy(z.shape[1:], num_actions, prot.bc_hidden)
    opt = torch.optim.AdamW(policy.parameters(), lr=prot.bc_lr, weight_decay=0.01)
    rng = np.random.default_rng(seed)
    zt, pt, tt = torch.from_numpy(z).float(), torch.from_numpy(prev), torch.from_numpy(target)
    for step in range(prot.bc_steps):
        idx = torch.from_numpy(rng.integers(len(zt), size=prot.bc_batch))
        for group in opt.param_groups:  # cosine to 10%
            group["lr"] = prot.bc_lr * (0.1 + 0.45 * (1 + math.cos(math.pi * step / prot.bc_steps)))
        loss = nn.functional.cross_entropy(policy(zt[idx], pt[idx]), tt[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return policy.eval().requires_grad_(False)


@torch.no_grad()
def _bc_eval(policy: BCPolicy, z: np.ndarray, prev: np.ndarray, target: np.ndarray) -> dict:
    logits = policy(torch.from_numpy(z).float(), torch.from_numpy(prev))
    t = torch.from_numpy(target)
    counts = np.bincount(target, minlength=policy.num_actions)
    return {"accuracy": float((logits.argmax(-1) == t).float().mean()),
            "nll": float(nn.functional.cross_entropy(logits, t)),
            "majority_accuracy": float(counts.max() / counts.sum()), "transitions": int(len(target))}


def bc_policy_stage(cfg: Config, shared: dict, work_dir: Path) -> BCPolicy:
    """Train (or load) the shared BC policy; `policy.info` holds its provenance and holdout accuracy."""
    from dreamer4.actions import get_action_space
    from dreamer4.data.episodes import Dataset

    _set_threads(cfg)
    space = get_action_space(cfg.dynamics.action_space)
    if len(space.components) != 1 or space.components[0].kind != "categorical":
        raise NotImplementedError(f"the cascade's BC policy acts in one categorical action component; "
                                  f"action space {space.name!r} has {[c.name for c in space.components]}")
    A = space.components[0].size
    tok: TokenizerArtifacts = shared["tokenizer"]
    prot = protocol(cfg)
    ds = Dataset.open(tok.data_dir)
    key = {"tokenizer": tok.config_hash, "checkpoint": tok.summary["checkpoint_sha256"],
           "dataset": ds.manifest["identity_hash"], "episodes": _hash([e.sha256 for e in ds.select("train")]),
           "actions": A, "seed": cfg.seed, "protocol": {k: getattr(prot, k) for k in ("bc_steps", "bc_batch",
                                                                                     "bc_hidden", "bc_lr")}}
    path = Path(work_dir) / f"bc_policy-{_hash(key)}" / "policy.pt"
    shape = (cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim)
    if path.is_file():
        saved = torch.load(path, map_location="cpu", weights_only=True)
        policy = BCPolicy(shape, A, prot.bc_hidden)
        policy.load_state_dict(saved["model"])
        policy.eval().requires_grad_(False)
        policy.info = json.loads(saved["info"])
        return policy
    t0 = time.perf_counter()
    train = _bc_examples(ds, ds.select("train"), tok.latents_dir, A)
    policy = train_bc_policy(*train, A, prot, cfg.seed)
    info = {"key": key, "train_s": time.perf_counter() - t0, "input": "tokenizer latent z_t + one-hot a_t",
            "train": _bc_eval(policy, *train), "holdout": _bc_eval(policy, *_bc_examples(
                ds, ds.select("holdout"), tok.latents_dir, A)), "params": sum(p.numel() for p in policy.parameters())}
    buf = io.BytesIO()
    torch.save({"model": policy.state_dict(), "info": json.dumps(info)}, buf)
    atomic_write_bytes(path, buf.getvalue())
    policy.info = info
    return policy
