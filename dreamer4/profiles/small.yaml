# small (default): a 2-core CPU; the whole cascade from a fresh clone in <= 90 minutes.
collect: {episodes: 64, length: 1000, workers: 2}
# batch 8 at lr 1e-3 (and bootstrap_frac below): the recipe that learns within a 20-minute budget
# (docs/dynamics.md "Quality"); lr 3e-4 / batch 16 left the dynamics near the data mean after 20 min.
loader: {batch_size: 8, seq_len: 16, long_seq_len: 32, long_every: 10}
optim: {lr: 0.001}
# tokenizer (docs/tokenizer.md): Crafter draws a 9×9 grid of 7-pixel tiles from pixel 0, so patch 7
# on frames padded to 70×70 makes each patch one tile; one latent per patch ("patch_aligned"), 100×8 =
# 800 values per frame. Space + time layers (the efficient transformer), trained on 2-frame clips
# with a 2-frame context. The paper's MAE (p ~ U(0, 0.9)) and MSE + 0.2·LPIPS loss are kept.
tokenizer:
  image_size: 64
  patch: 7
  pad: [6, 6]
  num_latents: 100
  bottleneck_dim: 8
  latent_layout: patch_aligned
  encoder: {width: 128, depth: 2, heads: 2, kv_heads: 2, temporal_every: 2, temporal_mode: time, context: 2}
  decoder: {width: 128, depth: 2, heads: 2, kv_heads: 2, temporal_every: 2, temporal_mode: time, context: 2}
  lr: 0.001
  batch_size: 8
  seq_len: 2
  eval_clips: 48
# threads 1: on the shared 2-core machine two threads stall in OpenMP barriers whenever a core is
# taken (measured 5-10x slower per step at load 8-12); one thread is also the benchmarks' setting.
train: {steps: 3000, threads: 1}
# dynamics (docs/dynamics.md): N_b·D_b = 800 values → 32 spatial tokens × 25 channels (the
# cascade's first rows use 8 × 100, as the paper's 64 → 256); sized for ≥ 20 FPS with decode on 2 cores.
# Depth 6 with a time layer every 2 (S T S T S T): at this depth "every 4" would leave one time layer,
# last, after which no layer could move what it brought from the past across space.
dynamics:
  spatial_tokens: 32
  registers: 4
  transformer: {width: 128, depth: 6, heads: 4, kv_heads: 1, temporal_every: 2, temporal_mode: time, context: 16}
# 25% of shortcut frames get the bootstrap term (Frans et al.), 75% the flow term: the paper's
# d ~ 1/U{1, …, 64} gives the flow term to 1/7 of frames and learns too slowly on a CPU.
objective: {bootstrap_frac: 0.25}
sampling: {steps: 4, eval_rollouts: 4, eval_context: 4, eval_frames: 12}
# agent (docs/agent.md): 2-core CPU; 16 episodes × 500 steps, 16 in lockstep (stock Crafter's episodes:
# 10000). ablations/diamond.yaml raises the episodes for the committed tables (`profiles.small`).
agent: {head_hidden: 256}
imagine: {context: 4, horizon: 16, batch_size: 16}
diamond: {episodes: 16, steps: 500, envs: 16}
