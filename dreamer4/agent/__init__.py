"""The agent (paper §3.3, DESIGN §7): agent tokens and heads on the world model, the behaviour-
cloning / reward losses, imagination training with PMPO, and a pixels-only acting policy.

    losses.py       pure functions: symlog/symexp twohot, MTP targets, λ-returns, value loss, PMPO
    heads.py        TaskEmbedding, MTP policy/reward heads, value head, AgentModel (world model + heads)
    imagination.py  rollouts from dataset contexts with the frozen world model, the PMPO/value update
    policy.py       PixelPolicy: frames → tokenizer → world-model agent tokens → action, batched over envs

Training entry points live in `dreamer4.train.agent` (`train_agent`, `train_imagine`); the offline
diamond evaluation in `dreamer4.experiments.diamond`. See docs/agent.md.
"""

from dreamer4.agent import losses
from dreamer4.agent.heads import AgentHeads, AgentModel, MTPHead, PolicyHead, TaskEmbedding, load_agent

__all__ = ["AgentHeads", "AgentModel", "MTPHead", "PolicyHead", "TaskEmbedding", "load_agent", "losses"]
