"""Deterministic Crafter (`crafter`) and the paper's tasks/milestones/prompt ladder (`tasks`)."""

from dreamer4.envs.crafter import (
    ACHIEVEMENTS,
    ACTION_NAMES,
    DOMAINS,
    INVENTORY_ITEMS,
    MATERIALS,
    NETHER_WORLDGEN,
    OVERWORLD_WORLDGEN,
    CrafterEnv,
    WorldgenParams,
    world_seed,
)
from dreamer4.envs.tasks import (
    AGENT_TASKS,
    MILESTONE_NAMES,
    MILESTONES,
    PAPER_LADDER,
    PAPER_TASKS,
    PROMPT_LADDER,
    TASKS,
    Milestone,
    PromptLadder,
    Rung,
    Task,
    milestone_steps,
    task_id,
    task_reward,
    task_rewards,
)

__all__ = [
    "ACHIEVEMENTS", "ACTION_NAMES", "AGENT_TASKS", "DOMAINS", "INVENTORY_ITEMS", "MATERIALS",
    "MILESTONES", "MILESTONE_NAMES", "NETHER_WORLDGEN", "OVERWORLD_WORLDGEN", "PAPER_LADDER",
    "PAPER_TASKS", "PROMPT_LADDER", "TASKS", "CrafterEnv", "Milestone", "PromptLadder", "Rung",
    "Task", "WorldgenParams", "milestone_steps", "task_id", "task_reward", "task_rewards",
    "world_seed",
]
