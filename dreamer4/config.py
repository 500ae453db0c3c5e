"""Typed configuration: one dataclass tree, its named profiles and its cross-field checks.

Choices are `Literal` fields, never sentinel values. Resolving a config from a profile, YAML files
and dotted overrides (`load_config`) lives in `dreamer4/config_load.py`.

A config's identity (`config_hash`, `canonical`) and a result's provenance live in
`dreamer4/records.py`.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from dreamer4.errors import ConfigError

PROFILES = ("smoke", "small", "gpu", "paper")
PROFILE_DIR = Path(__file__).parent / "profiles"
REPO_ROOT = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- sections


@dataclass
class EnvConfig:
    """Deterministic Crafter (`dreamer4.envs.crafter`)."""

    domain: Literal["overworld", "nether"] = "overworld"
    # Nether only: shift world generation toward stone/lava. Off → same world as overworld.
    worldgen_shift: bool = True
    size: int = 64  # frame height = width in pixels
    length: int = 10000  # episode step limit (Crafter's default)


@dataclass
class ContractorConfig:
    """Scripted demonstrator (`dreamer4.data.contractor`)."""

    noise: float = 0.05  # probability of replacing the planned action by a random one
    explore_prob: float = 0.002  # per-step probability of starting an exploratory segment
    explore_steps: int = 40  # maximum length of one exploratory segment
    # Optional: cap on milestone progress, for diverse/imperfect data. None = go for diamonds.
    max_milestone: str | None = None


@dataclass
class CollectConfig:
    """Dataset collection (`dreamer4 data collect`, `dreamer4.data.collect`)."""

    episodes: int = 64  # per domain; raising it later extends a dataset (resumable)
    length: int = 1000  # steps per recorded episode (≤ env.length); an episode ends early at death
    holdout_frac: float = 0.1  # fraction of episodes in the holdout split (by episode, periodic)
    seed: int = 0  # base world seed; episode i uses seed + i
    workers: int = 2  # spawned worker processes; ≤ 1 records in the calling process
    policy: Literal["contractor", "random"] = "contractor"  # who plays the recorded episodes

    def __post_init__(self):
        for key, low in (("episodes", 0), ("length", 1), ("workers", 0)):
            if getattr(self, key) < low:
                raise ConfigError(f"collect.{key}={getattr(self, key)} must be ≥ {low}")


@dataclass
class LoaderConfig:
    """Sequence sampling (`dreamer4.data.loader`); see docs/data.md."""

    batch_size: int = 16
    seq_len: int = 16  # T1: short batches
    long_seq_len: int = 32  # T2: occasional long batches (> context)
    long_every: int = 0  # every n-th batch is long; 0 = never
    length_schedule: Literal["alternating", "long"] = "alternating"  # "long": only T2 (finetuning)
    single_image_frac: float = 0.3  # share of uniform items flagged as single images (no time)
    relevant_frac: float = 0.0  # share of items drawn to contain a task event
    # Share of the uniform (non-single-image) items drawn as the last T frames of a random episode, where
    # its end (a death, if it died) lies; `coverage` then gives each frame's inclusion rate under the
    # mixture, so `agent.continuation_weight: step` stays unbiased. 0 = uniform windows only.
    end_frac: float = 0.0
    tasks: list[str] | None = None  # events that define relevance / task ids; None = envs.tasks.AGENT_TASKS
    action_label_frac: float = 1.0  # share of train frames (first episodes in order) keeping action labels
    action_label_domains: list[Literal["overworld", "nether"]] | None = None  # None = every domain
    seed: int = 0

    def __post_init__(self):
        for key in ("batch_size", "seq_len", "long_seq_len"):
            if getattr(self, key) < 1:
                raise ConfigError(f"loader.{key}={getattr(self, key)} must be ≥ 1")
        if self.long_every < 0:
            raise ConfigError(f"loader.long_every={self.long_every} must be ≥ 0 (0 = never)")


@dataclass
class TransformerConfig:
    """Block-causal space/time transformer (`dreamer4.nn.transformer`)."""

    width: int = 256
    depth: int = 4
    heads: int = 4
    kv_heads: int = 4  # GQA: must divide heads
    mlp_ratio: float = 4.0
    qk_norm: bool = True
    softcap: float | None = 50.0  # attention-logit soft cap; None = off
    temporal_every: int = 1  # long-context attention every n-th layer; others space-only
    temporal_mode: Literal["dense", "time"] = "dense"
    context: int = 16  # sliding context C in frames
    dropout: float = 0.0  # residual dropout on the attention and MLP branches
    rope_base: float = 10000.0  # RoPE frequency base (time and grid axes)


@dataclass
class TokenizerConfig:
    """Causal tokenizer (`dreamer4.tokenizer`), paper §3.1 `eq:tok`; trained by
    `dreamer4.train.tokenizer` (docs/tokenizer.md)."""

    image_size: int = 64  # frame width in pixels (= height unless image_height is set)
    image_height: int | None = None  # height of non-square frames (paper: 360); None = square
    # Zero (rows, cols) added below / right of each frame before patchifying, cropped after
    # decoding (paper: (24, 0) pads 360×640 to 384×640). Lets `patch` follow the content's grid.
    pad: tuple[int, int] = (0, 0)
    patch: int = 8
    num_latents: int = 32  # N_b
    bottleneck_dim: int = 16  # D_b
    # How latent tokens relate to patches (a ladder of locality priors; docs/tokenizer.md):
    # "free" = learned tokens without a grid position (RoPE (0, 0)), the paper's literal reading;
    # "patch_grid" = latent i sits at patch i's (row, col) for the 2D RoPE (num_latents == patches);
    # "patch_aligned" = patch_grid, and latent i's input also adds patch i's (MAE-masked) embedding,
    #   read-out i's input adds latent i's up-projection. Attend rules are unchanged.
    latent_layout: Literal["free", "patch_grid", "patch_aligned"] = "free"
    encoder: TransformerConfig = field(default_factory=TransformerConfig)
    decoder: TransformerConfig = field(default_factory=TransformerConfig)
    mask_prob_max: float = 0.9  # MAE: per image p ~ U(0, mask_prob_max); 0 = no masking
    lpips_weight: float = 0.2  # eq:tok; 0 = MSE only (LPIPS is then not computed at all)
    lpips_backbone: Literal["auto", "pretrained", "random"] = "auto"  # auto: pretrained iff cached
    loss_rms_rate: float = 0.01  # EMA rate of each loss term's running RMS (≈ 1/rate steps)
    # Training. `lr`: the tokenizer run's peak learning rate (the rest of `optim.*` is shared with
    # the other trainers); None = optim.lr. Batches: (batch_size, seq_len) clips from the train
    # split — the tokenizer draws its own short clips; `loader.*` shapes the dynamics' batches.
    lr: float | None = None
    batch_size: int = 16
    seq_len: int = 4
    eval_clips: int = 32  # fixed holdout clips of seq_len frames for the periodic PSNR/SSIM

    def __post_init__(self):
        height = (self.image_height or self.image_size) + self.pad[0]
        width = self.image_size + self.pad[1]
        if height % self.patch or width % self.patch or min(self.pad) < 0:
            raise ConfigError(f"tokenizer.patch={self.patch} must divide the padded frame {height}×{width} "
                              f"(image_height + pad[0] × image_size + pad[1]; pad ≥ 0)")
        if not 0.0 <= self.mask_prob_max < 1.0:
            raise ConfigError(f"tokenizer.mask_prob_max={self.mask_prob_max} must lie in [0, 1)")
        if not 0.0 < self.loss_rms_rate <= 1.0:
            raise ConfigError(f"tokenizer.loss_rms_rate={self.loss_rms_rate} must lie in (0, 1]")
        for key in ("batch_size", "seq_len", "eval_clips", "num_latents", "bottleneck_dim"):
            if getattr(self, key) < 1:
                raise ConfigError(f"tokenizer.{key}={getattr(self, key)} must be ≥ 1")


@dataclass
class DynamicsConfig:
    """Interactive dynamics model (`dreamer4.dynamics`), paper §3.2; see docs/dynamics.md.

    Per frame the transformer sees `action_tokens` action tokens, one shortcut token (τ, d),
    `registers` register tokens, `spatial_tokens` latent tokens and `agent_tokens` agent tokens."""

    spatial_tokens: int = 32  # N_z: the tokenizer's N_b·D_b values per frame are reshaped to N_z tokens
    channels: int | None = None  # values per spatial token; None = N_b·D_b / N_z (checked when built)
    # How the N_b latents become N_z tokens: "packed" = the flat reshape (the paper's; tokens have no
    # grid position); "grid" = each token holds one block of the tokenizer's latent grid (needs a
    # patch-grid latent layout) and space attention gets 2D RoPE on the block grid (docs/dynamics.md).
    spatial_layout: Literal["packed", "grid"] = "packed"
    registers: int = 4  # S_r learned register tokens per frame (0 = the cascade rows before registers)
    action_tokens: int = 1  # S_a tokens per frame; every action component is encoded into all S_a
    agent_tokens: int = 0  # agent-token slot (agent phases); nothing else attends to it; 0 = no slot
    action_space: Literal["crafter", "keyboard_mouse", "continuous7"] = "crafter"  # `dreamer4.actions`
    # Not in the paper: the network predicts the residual from the least-squares estimate of the clean
    # frame from its noised input and the previous frame's, so an untrained model is the best linear
    # copy of the last frame (x-prediction only; `dreamer4.dynamics`, docs/dynamics.md).
    context_skip: bool = False
    # Default: the final architecture (GQA, long context every 4 layers, time-factorized).
    transformer: TransformerConfig = field(default_factory=lambda: TransformerConfig(
        kv_heads=1, temporal_every=4, temporal_mode="time"))


@dataclass
class ObjectiveConfig:
    """Dynamics objective (`dreamer4.objectives`), paper §2 and `eq:dyn`. Each field is a cascade row
    of `tab:ablations`; the defaults are the final Dreamer 4 objective (shortcut forcing, x-prediction,
    x-loss, ramp weight)."""

    shortcut: bool = True  # shortcut model (d-conditioning + bootstrap loss); False = diffusion forcing
    prediction: Literal["v", "x"] = "x"  # the network predicts velocity v or clean latents ẑ1
    loss_space: Literal["v", "x"] = "x"  # flow/bootstrap terms measured in v-space or x-space
    ramp: bool = True  # per-frame weight w(τ) = 0.9τ + 0.1; False = uniform weight
    k_max: int = 64  # finest step d_min = 1/k_max (power of two); grid of τ and of d
    # Share of shortcut frames trained with the bootstrap term (d > d_min). None = the paper's
    # d ~ 1/U{1, 2, 4, …, K_max}, so only 1/(log2 K_max + 1) of frames (1/7) get the flow term;
    # the shortcut-models paper (Frans et al.) uses 0.25, i.e. 75% flow frames (docs/dynamics.md).
    bootstrap_frac: float | None = None
    loss_rms_rate: float = 0.01  # EMA rate of the loss terms' running RMS (paper §3 loss normalization)

    def __post_init__(self):
        if self.k_max < 1 or self.k_max & (self.k_max - 1):
            raise ConfigError(f"objective.k_max={self.k_max} must be a power of two")
        if not 0.0 < self.loss_rms_rate <= 1.0:
            raise ConfigError(f"objective.loss_rms_rate={self.loss_rms_rate} must lie in (0, 1]")
        if self.bootstrap_frac is not None and not 0.0 <= self.bootstrap_frac <= 1.0:
            raise ConfigError(f"objective.bootstrap_frac={self.bootstrap_frac} must lie in [0, 1] (or be null)")


@dataclass
class SamplingConfig:
    """Interactive generation (`dreamer4.sampling`), paper §3.2 "At inference time"."""

    steps: int = 4  # K network passes per frame with step d = 1/K; must divide objective.k_max
    # τ_ctx: signal level past frames are re-noised to before they enter the context. τ = 1 is
    # clean, so 0.9 means 10% noise. The paper writes "τ_ctx = 0.1", which under its own convention
    # would be 90% noise; the intent is slight corruption (DESIGN §6). Snapped to the K_max grid of
    # the discrete τ embedding (0.9 → 58/64 ≈ 0.906 at K_max = 64).
    context_signal: float = 0.9
    # Not a sample: one pass per frame at τ = 0 conditioned on d_min, whose clean-latent estimate is
    # the posterior mean E[z_t | context, action] (the flow term's target) — the MSE-optimal
    # continuation, which PSNR rewards and copy-last-frame is judged against (docs/dynamics.md).
    mean: bool = False
    # Stream on the fast path (`DynamicsStream` / `DecodeStream`: ring-buffer KV cache, fused one-frame
    # passes); false = the eager reference path. The same frames up to float rounding (tested).
    fast: bool = True
    # torch.compile the fast path's batch-1 streams (interactive play, FPS measurement): a one-off
    # compile per architecture and process (tens of seconds on 2 CPU cores), falling back to the eager
    # fast path with a warning where compiling fails. Batched streams stay eager (per-op overhead is
    # amortized over the batch and their rollouts are short).
    compile: bool = True
    eval_rollouts: int = 2  # holdout rollouts per evaluation during dynamics training
    eval_context: int = 4  # holdout context frames given to each rollout (≤ transformer context)
    eval_frames: int = 8  # frames generated per rollout

    def __post_init__(self):
        if self.steps < 1:
            raise ConfigError(f"sampling.steps={self.steps} must be ≥ 1")
        if not 0.0 <= self.context_signal <= 1.0:
            raise ConfigError(f"sampling.context_signal={self.context_signal} must lie in [0, 1] (1 = clean)")
        if self.mean and self.steps != 1:
            raise ConfigError(f"sampling.mean=true is one pass per frame; set sampling.steps=1 (got {self.steps})")


@dataclass
class OptimConfig:
    """AdamW with linear warmup then cosine decay (`dreamer4.train.loop`)."""

    lr: float = 3e-4
    weight_decay: float = 0.01  # on matrices only; norm gains and biases are not decayed
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    warmup_steps: int = 100
    schedule: Literal["cosine", "constant"] = "cosine"  # after warmup
    min_lr_ratio: float = 0.1  # cosine ends at lr * min_lr_ratio
    grad_clip: float = 1.0  # max global gradient norm


@dataclass
class TrainConfig:
    """One training run's loop settings (shared by every `dreamer4 train` command)."""

    # Training length, fixed before training starts: a result depends on config, seed and code only,
    # never on the clock (specs derive it from an equal-compute budget: `dreamer4.train.budget`).
    steps: int = 1000
    # auto = bf16 autocast where the device runs bf16 natively (CUDA, CPUs with AMX / AVX-512 BF16),
    # fp32 elsewhere (AVX2 emulates bf16 matmuls ~100× slower); `dreamer4.train.precision`.
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto = cuda if available
    # torch.compile (inductor) the training forward: fuses the many small elementwise ops
    # (norms, RoPE, soft cap) that dominate on CPU; costs a one-off compile of minutes on 2 cores.
    compile: bool = False
    eval_every: int = 200
    ckpt_every: int = 200
    log_every: int = 10
    threads: int | None = None  # torch intra-op threads; None = torch's default
    # Multi-process training under torchrun (dreamer4.train.distributed, docs/scaling.md): "auto" =
    # none for one process, else fsdp at the gpu/paper profiles and ddp below them. The global
    # batch stays the configured one whatever the world size (each rank trains on B/N rows).
    parallel: Literal["auto", "none", "ddp", "fsdp"] = "auto"


@dataclass
class AgentConfig:
    """Agent tokens, heads and the behaviour-cloning / reward phase (`dreamer4.agent`, paper §3.3
    `eq:bcrm`), plus the RL constants of imagination training (`eq:val`, `eq:pol`); docs/agent.md.

    The agent phases build the world model with `dynamics.agent_tokens = agent.tokens` (an agent slot
    that attends to everything while nothing attends back)."""

    tokens: int = 1  # A agent tokens per frame; their outputs are concatenated into the heads' input
    # Task input of the agent tokens: one-hot over `envs.tasks.AGENT_TASKS` → linear (the paper's;
    # text embeddings would do as well). "none": the no-task variants — the one-hot is zeroed, so
    # the agent tokens get one learned constant and the policy is not steerable.
    task_input: Literal["onehot", "none"] = "onehot"
    # True: finetune the pretrained world model (WM+BC). False: the "BC from scratch" baseline — the
    # same network randomly initialised, clean inputs (τ = 1), BC + reward losses only.
    world_model: bool = True
    head_hidden: int = 256  # width of the MLP heads' hidden layers
    head_layers: int = 1  # hidden layers of each MLP head (shared by its MTP output layers)
    mtp: int = 8  # L: multi-token prediction distances (one output layer each)
    bins: int = 255  # symexp twohot bins of the reward and value heads
    bin_range: float = 20.0  # bins span [−bin_range, bin_range] in symlog space
    relevant_frac: float = 0.5  # share of batch items drawn to contain a task event (paper: 50%)
    # Items the reward loss covers: "uniform" (the uniform half: its reward rate is the data's; a departure,
    # docs/departures.md `reward_uniform_items`), "all" (paper §4.1 "Data mixture": the 50/50 mixture, whose
    # relevant half holds one task event per window and so teaches the head ×8 the data's reward rate at
    # small: imagined reward ×6 of the data's, ×0.5 with "uniform"; docs/agent.md, sitting 12) or
    # "relevant" (the relevant half only), or "weighted" (the whole mixture, each item weighted by
    # p_uniform / p_mixture of its window and task, `SequenceLoader.mixture_weight`: the uniform half's
    # expected loss, so the data's reward rate, with every relevant item's reward event seen — a
    # departure, docs/departures.md `reward_weighted_items`). Needs uniform items (relevant_frac < 1)
    # unless "relevant".
    reward_items: Literal["uniform", "all", "relevant", "weighted"] = "uniform"
    # Reward per health point gained or lost (the loader's `health_change`) added to the task reward the
    # reward head learns, and so to imagination's rewards: Crafter's own reward uses 0.1. 0: the paper's
    # sparse task reward only. A departure where non-zero (docs/departures.md `health_reward`).
    health_reward: float = 0.0
    # Continuation head (a departure: the paper does not say how c_t of eq:val is obtained): a Bernoulli
    # "episode continues" head on the agent tokens, trained on the recorded terminations (death:
    # discount 0), giving c_t in the λ-returns and stopping returns after a predicted end. False: c_t ≡ 1.
    continuation: bool = False
    # Labelled extra source of episodes for the continuation head only (deaths are scarce in the
    # contractor's data): "random" = uniform-random play recorded into `<data_dir>-extra-random`
    # (world seeds collect.seed + 100000 + i), `extra_items` of its windows appended to every Phase 2
    # batch; BC, reward and dynamics losses never see them. "none": the contractor's data only.
    extra_source: Literal["none", "random"] = "none"
    extra_episodes: int = 64  # episodes of the extra source (collected when missing)
    extra_length: int = 1000  # their step limit (random play dies after ~170 steps in Crafter)
    extra_items: int = 2  # extra-source windows appended to each Phase 2 batch
    # Share of those windows that end at an episode's last frame (`loader.end_frac` of the extra sampler):
    # with uniform starts an episode's death is in ≈ 1 of its n − T + 1 windows, so a Phase 2 run of 800
    # steps drew 10–50 terminal frames and the head underfit them (docs/agent.md, session 11). At 0.5 the
    # extra source's teacher-forced termination rate went from ×0.078 of the recorded one to ×0.98 (seed 0).
    extra_end_frac: float = 0.5
    bc_scale: float = 1.0
    reward_scale: float = 1.0
    dynamics_scale: float = 1.0  # video-prediction loss on the uniform half (world_model only)
    continuation_scale: float = 1.0
    # How the continuation loss counts frames. "window": each frame of each sampled window once; windows
    # start uniformly, so a frame counts in proportion to the windows that cover it and an episode's last
    # frame (its only terminal one) counts 1/T of an interior frame. "step": each frame weighted by
    # T / (windows covering it), so every recorded step counts once in expectation (exact for uniform
    # windows, which the extra source's all are) and the head's base rate is the per-step death rate.
    # Default "step" since 2026-12-24 (its probe: termination rate ×0.23 of the data's, "window" ×0.03).
    continuation_weight: Literal["window", "step"] = "step"
    gamma: float = 0.997  # discount γ (eq:val)
    lam: float = 0.95  # λ of the λ-returns; the paper does not state it: DreamerV3's 0.95
    pmpo_alpha: float = 0.5  # α: weight of the positive-advantage set (eq:pol)
    pmpo_beta: float = 0.3  # β: scale of the reverse KL to the frozen BC prior (eq:pol)

    def __post_init__(self):
        for key in ("tokens", "head_hidden", "mtp"):
            if getattr(self, key) < 1:
                raise ConfigError(f"agent.{key}={getattr(self, key)} must be ≥ 1")
        if self.head_layers < 0:
            raise ConfigError(f"agent.head_layers={self.head_layers} must be ≥ 0")
        if self.bins < 2 or self.bin_range <= 0:
            raise ConfigError(f"agent.bins={self.bins} must be ≥ 2 and agent.bin_range={self.bin_range} > 0")
        for key in ("relevant_frac", "pmpo_alpha", "lam"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ConfigError(f"agent.{key}={getattr(self, key)} must lie in [0, 1]")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"agent.gamma={self.gamma} must lie in (0, 1]")
        for key in ("bc_scale", "reward_scale", "dynamics_scale", "continuation_scale", "pmpo_beta", "health_reward"):
            if getattr(self, key) < 0:
                raise ConfigError(f"agent.{key}={getattr(self, key)} must be ≥ 0")
        for key in ("extra_episodes", "extra_items", "extra_length"):
            if getattr(self, key) < 1:
                raise ConfigError(f"agent.{key}={getattr(self, key)} must be ≥ 1")
        if not 0.0 <= self.extra_end_frac <= 1.0:
            raise ConfigError(f"agent.extra_end_frac={self.extra_end_frac} must lie in [0, 1]")
        if self.reward_items in ("uniform", "weighted") and self.relevant_frac >= 1.0:
            raise ConfigError(f"agent.reward_items={self.reward_items!r} needs the uniform items' rates, but "
                              f"agent.relevant_frac={self.relevant_frac} leaves none; set agent.reward_items=all")
        if self.extra_source != "none" and not self.continuation:
            raise ConfigError(f"agent.extra_source={self.extra_source!r} feeds only the continuation head; "
                              f"set agent.continuation=true or agent.extra_source=none")


@dataclass
class ImagineConfig:
    """Imagination training (`dreamer4.agent.imagination`, paper §3.3 "Reinforcement learning"):
    one rollout per dataset context, the transformer frozen, policy and value heads trained."""

    context: int = 4  # dataset frames that start each rollout (≤ dynamics context C − 1)
    horizon: int = 16  # imagined frames per rollout (the paper does not state it; DreamerV3: 15)
    batch_size: int = 16  # contexts = rollouts per update
    relevant_frac: float = 0.5  # share of contexts drawn around a task event (the agent mixture)
    policy_scale: float = 1.0
    value_scale: float = 1.0
    # Value warm-up (a departure, docs/departures.md `value_warmup`): before the first update, this many
    # TD steps of the value head alone on `value_warmup_rollouts` batches of the BC prior's imagined
    # rollouts (`dreamer4.agent.imagination.fit_value`), so PMPO's first advantage signs compare actions
    # rather than a value head still climbing from 0. 0 = off (the paper: "We initialize a value head").
    # Dreamer 4 seed 0 at small: positive advantages 0.92 without, 0.60 with 500 steps (docs/agent.md).
    value_warmup: int = 500
    value_warmup_rollouts: int = 4

    def __post_init__(self):
        for key in ("context", "horizon", "batch_size", "value_warmup_rollouts"):
            if getattr(self, key) < 1:
                raise ConfigError(f"imagine.{key}={getattr(self, key)} must be ≥ 1")
        if self.value_warmup < 0:
            raise ConfigError(f"imagine.value_warmup={self.value_warmup} must be ≥ 0")
        if not 0.0 <= self.relevant_frac <= 1.0:
            raise ConfigError(f"imagine.relevant_frac={self.relevant_frac} must lie in [0, 1]")


@dataclass
class DiamondConfig:
    """Offline diamond evaluation (`dreamer4.experiments.diamond`, paper §4.1, `tab:rl_success`)."""

    episodes: int = 64  # evaluation episodes per agent (paper: 1000)
    steps: int = 1000  # env steps per episode (paper: 60 minutes of Minecraft)
    # World seeds of the evaluation episodes: seed, seed + 1, …, seed + episodes − 1. They must not
    # meet the dataset's seeds (collect.seed + i, checked against the manifest): unseen worlds.
    seed: int = 1_000_000
    envs: int = 64  # episodes played in lockstep with one batched policy call per step
    sample: bool = True  # sample actions from the policy; False = its most likely action
    min_success: float = 0.005  # timings of milestones below this success rate are omitted (paper)
    # World model the agent rows start from: "runs" = `<runs_dir>/dynamics` (trained when missing),
    # "golden" = the shipped bundle `checkpoints/<profile>/` (`dreamer4.world_model`), else a bundle folder.
    world_model: str = "runs"
    # Holdout windows (context + horizon frames each) of the calibration report (reward per step and
    # termination rate, predicted vs recorded, teacher-forced and imagined). 256 since sitting 16: at 64 the
    # small holdout held 5 recorded rewards, too few to decide the ×2 goal either way (37 at 256).
    calibration_windows: int = 256

    def __post_init__(self):
        if not self.world_model:
            raise ConfigError("diamond.world_model must be 'runs', 'golden' or a bundle folder")
        if self.calibration_windows < 1:
            raise ConfigError(f"diamond.calibration_windows={self.calibration_windows} must be ≥ 1")
        for key in ("episodes", "steps", "envs"):
            if getattr(self, key) < 1:
                raise ConfigError(f"diamond.{key}={getattr(self, key)} must be ≥ 1")
        if self.seed < 0:
            raise ConfigError(f"diamond.seed={self.seed} must be ≥ 0")
        if not 0.0 <= self.min_success <= 1.0:
            raise ConfigError(f"diamond.min_success={self.min_success} must lie in [0, 1]")


VPTSubset = Literal[6, 7, 8, 9, 10]  # VPT's contractor subsets (data/6.xx … data/10.xx folders)


@dataclass
class VPTConfig:
    """Import of the OpenAI VPT contractor recordings (`dreamer4 data import-vpt`,
    `dreamer4.data.vpt_import`), paper appendix A "Minecraft VPT"; docs/vpt.md."""

    # Stored frame size (VPT's native 360×640 by default); smaller sizes are resized with INTER_AREA.
    # Must be the tokenizer's frame when training on it (`validate`: keyboard_mouse configs).
    height: int = 360
    width: int = 640
    holdout_frac: float = 0.1  # share of 5-minute chunks in the holdout split (hash of the chunk id)
    # Subsets to import (by the data/<major>.<minor>/ folder). None = everything found, also
    # recordings outside such folders. Overworld/Nether experiments: [8, 9, 10].
    subsets: list[VPTSubset] | None = None
    draw_cursor: bool = True  # draw the mouse cursor on frames with a GUI open (VPT does)
    fix_stuck_attack: bool = True  # drop an attack button held from the first tick (VPT does)
    max_recordings: int | None = None  # import only the first n eligible recordings (by id); None = all
    # A corrupt file or a frames/ticks disagreement: "skip" lists it in the report; "error" stops.
    on_error: Literal["skip", "error"] = "skip"
    workers: int = 1  # spawned import processes; ≤ 1 imports in the calling process

    def __post_init__(self):
        # Also checked here (not only by the loader's type check): `import_vpt` takes a VPTConfig
        # built directly in Python.
        for key in ("height", "width"):
            if getattr(self, key) < 1:
                raise ConfigError(f"vpt.{key}={getattr(self, key)} must be ≥ 1")
        if not 0.0 <= self.holdout_frac <= 1.0:
            raise ConfigError(f"vpt.holdout_frac={self.holdout_frac} must lie in [0, 1]")
        valid = typing.get_args(VPTSubset)
        if self.subsets is not None and not set(self.subsets) <= set(valid):
            raise ConfigError(f"vpt.subsets={self.subsets} must be a subset of {list(valid)}")
        if self.max_recordings is not None and self.max_recordings < 0:
            raise ConfigError(f"vpt.max_recordings={self.max_recordings} must be ≥ 0 (None = all)")
        if self.on_error not in ("skip", "error"):
            raise ConfigError(f"vpt.on_error={self.on_error!r} is not one of 'skip', 'error'")


@dataclass
class Config:
    profile: str = "small"
    seed: int = 0
    data_dir: str = "data/{profile}"  # `{profile}` and `{domain}` are substituted
    runs_dir: str = "runs/{profile}"
    env: EnvConfig = field(default_factory=EnvConfig)
    contractor: ContractorConfig = field(default_factory=ContractorConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    imagine: ImagineConfig = field(default_factory=ImagineConfig)
    diamond: DiamondConfig = field(default_factory=DiamondConfig)
    vpt: VPTConfig = field(default_factory=VPTConfig)

    def path(self, template: str) -> Path:
        return Path(template.format(profile=self.profile, domain=self.env.domain))


# --------------------------------------------------------------------------- cross-field checks


def validate(cfg: Config) -> None:
    """Cross-field checks that a single type cannot express."""
    for name in ("encoder", "decoder"):
        _validate_transformer(getattr(cfg.tokenizer, name), f"tokenizer.{name}")
    # tokenizer.patch vs the (padded) frame is checked by TokenizerConfig.__post_init__.
    if cfg.collect.length > cfg.env.length:
        raise ConfigError(f"collect.length={cfg.collect.length} exceeds env.length={cfg.env.length}")
    for key in ("single_image_frac", "relevant_frac", "action_label_frac", "end_frac"):
        value = getattr(cfg.loader, key)
        if not 0.0 <= value <= 1.0:
            raise ConfigError(f"loader.{key}={value} must lie in [0, 1]")
    if not 0.0 <= cfg.collect.holdout_frac < 1.0:
        raise ConfigError(f"collect.holdout_frac={cfg.collect.holdout_frac} must lie in [0, 1)")
    if cfg.dynamics.action_space == "keyboard_mouse":
        # The VPT data path: the frames `data import-vpt` stores under this config must be the
        # frames this config's tokenizer reads (a mismatch would only surface at the first batch).
        tok = cfg.tokenizer
        for key, have, want in (("height", cfg.vpt.height, tok.image_height or tok.image_size),
                                ("width", cfg.vpt.width, tok.image_size)):
            if have != want:
                raise ConfigError(
                    f"vpt.{key}={have} but the tokenizer's frame {key} is {want} "
                    f"(tokenizer.image_height={tok.image_height}, tokenizer.image_size={tok.image_size}); "
                    f"with dynamics.action_space=keyboard_mouse the imported VPT frames must be the "
                    f"tokenizer's frames (see dreamer4/profiles/vpt_gpu.yaml)")
    check_sampling_steps(cfg.sampling.steps, cfg.objective.k_max)
    check_context_lengths(cfg)
    # What building the dynamics model checks (`spec show` / `check_config` build it on the meta device):
    # rejected here too, so `config show` and every command fail on the value, with one line, up front.
    _validate_transformer(cfg.dynamics.transformer, "dynamics.transformer")
    check_spatial_tokens(cfg)


def check_spatial_tokens(cfg: Config) -> None:
    """N_z · channels must be the tokenizer's N_b · D_b values per frame (`dynamics.resolve_channels`)."""
    d, total = cfg.dynamics, cfg.tokenizer.num_latents * cfg.tokenizer.bottleneck_dim
    if d.spatial_tokens < 1:
        raise ConfigError(f"dynamics.spatial_tokens={d.spatial_tokens} must be ≥ 1")
    if d.channels is None and total % d.spatial_tokens:
        raise ConfigError(f"dynamics.spatial_tokens={d.spatial_tokens} must divide the tokenizer's N_b·D_b = "
                          f"{cfg.tokenizer.num_latents}·{cfg.tokenizer.bottleneck_dim} = {total} (the "
                          f"representation is reshaped to N_z tokens)")
    if d.channels is not None and d.spatial_tokens * d.channels != total:
        raise ConfigError(f"dynamics.spatial_tokens·channels = {d.spatial_tokens}·{d.channels} must equal the "
                          f"tokenizer's N_b·D_b = {total}")


def check_sampling_steps(steps: int, k_max: int) -> None:
    """K sampling steps need d = 1/K on the d grid and τ = i/K on the K_max grid: K must divide K_max
    (`objectives.check_steps` also checks K_max itself, for samplers built without a config)."""
    if steps < 1 or k_max % steps:
        valid = [str(k) for k in (2 ** i for i in range(max(k_max, 1).bit_length())) if k_max % k == 0]
        raise ConfigError(f"sampling steps K={steps} must divide objective.k_max={k_max} "
                          f"(valid: {', '.join(valid)})")


def check_context_lengths(cfg: Config) -> None:
    """T2 > C whenever long batches are drawn (paper §3.4: long batches exist so the model does not
    always see a start frame inside its window), and the evaluation context fits the window."""
    lc, C = cfg.loader, cfg.dynamics.transformer.context
    long_used = lc.length_schedule == "long" or lc.long_every > 0
    if long_used and lc.long_seq_len <= C:
        raise ConfigError(f"loader.long_seq_len={lc.long_seq_len} must exceed the dynamics context "
                          f"dynamics.transformer.context={C} (long batches exist so the model does not always "
                          f"see a start frame inside its window)")
    sc = cfg.sampling
    if sc.eval_context > C - 1:
        raise ConfigError(f"sampling.eval_context={sc.eval_context} must be ≤ C − 1 = {C - 1}")


def _validate_transformer(t: TransformerConfig, where: str) -> None:
    if t.width % t.heads:
        raise ConfigError(f"{where}.heads={t.heads} must divide {where}.width={t.width}")
    if t.heads % t.kv_heads:
        raise ConfigError(f"{where}.kv_heads={t.kv_heads} must divide {where}.heads={t.heads}")
    if t.temporal_every < 1:
        raise ConfigError(f"{where}.temporal_every={t.temporal_every} must be ≥ 1")
    if t.context < 1:
        raise ConfigError(f"{where}.context={t.context} must be ≥ 1")
    if t.temporal_every > t.depth:
        raise ConfigError(f"{where}.temporal_every={t.temporal_every} > {where}.depth={t.depth}: no layer "
                          f"would attend over time")
    if t.temporal_mode == "time" and t.temporal_every < 2:
        raise ConfigError(f"{where}.temporal_mode='time' needs temporal_every ≥ 2 (with 1 no layer would mix "
                          f"the tokens of a frame)")
    head_dim = t.width // t.heads
    if head_dim % 2 or head_dim < 8:
        raise ConfigError(f"{where}: head size width/heads = {t.width}/{t.heads} = {head_dim} must be even and "
                          f"≥ 8 (RoPE rotates pairs over time, row and column)")
