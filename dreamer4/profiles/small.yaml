# small (default): a 2-core CPU; the whole cascade from a fresh clone in <= 90 minutes.
collect: {episodes: 64, length: 1000, workers: 2}
loader: {batch_size: 16, seq_len: 16, long_seq_len: 32, long_every: 10}
tokenizer:
  image_size: 64
  patch: 8
  num_latents: 32
  bottleneck_dim: 16
  encoder: {width: 192, depth: 4, heads: 4, kv_heads: 4, context: 16}
  decoder: {width: 192, depth: 4, heads: 4, kv_heads: 4, context: 16}
train: {steps: 3000, time_budget_s: 1200, precision: bf16}
# dynamics (docs/dynamics.md): N_b·D_b = 512 values → 32 spatial tokens × 16 channels (the
# cascade's first rows use 8 × 64, as the paper's 64 → 256); sized for ≥ 20 FPS with decode on 2 cores.
dynamics:
  spatial_tokens: 32
  registers: 4
  transformer: {width: 128, depth: 4, heads: 4, kv_heads: 1, temporal_every: 4, temporal_mode: time, context: 16}
sampling: {steps: 4, eval_rollouts: 4, eval_context: 4, eval_frames: 12}
# agent (docs/agent.md): 2-core CPU. Acting costs ~40 ms per env frame (the tokenizer encoder
# dominates), so the evaluation is 16 episodes × 500 steps per row (stock Crafter's episodes: 10000).
agent: {head_hidden: 256}
imagine: {context: 4, horizon: 16, batch_size: 16}
diamond: {episodes: 16, steps: 500, envs: 16}
