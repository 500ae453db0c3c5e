# gpu: one GPU, hours; closer to the paper's quality regime.
# Real Minecraft (VPT) at 144×256: add `--config dreamer4/profiles/vpt_gpu.yaml` (docs/vpt.md).
collect: {episodes: 1024, length: 2000, workers: 8}
loader: {batch_size: 32, seq_len: 32, long_seq_len: 96, long_every: 10}
tokenizer:
  image_size: 64
  patch: 8
  num_latents: 64
  bottleneck_dim: 16
  encoder: {width: 512, depth: 8, heads: 8, kv_heads: 8, context: 32}
  decoder: {width: 512, depth: 8, heads: 8, kv_heads: 8, context: 32}
train: {steps: 100000}
# dynamics (docs/dynamics.md): N_b·D_b = 1024 values → 64 spatial tokens × 16 channels.
dynamics:
  spatial_tokens: 64
  registers: 8
  transformer: {width: 512, depth: 12, heads: 8, kv_heads: 2, temporal_every: 4, temporal_mode: time, context: 32}
sampling: {steps: 4, eval_rollouts: 8, eval_context: 8, eval_frames: 32}
# agent (docs/agent.md)
agent: {head_hidden: 512}
imagine: {context: 8, horizon: 32, batch_size: 64}
diamond: {episodes: 256, steps: 10000, envs: 128}
