# smoke: every code path end to end in seconds on 2 CPU cores; numbers are not meaningful.
env: {length: 10000}
collect: {episodes: 6, length: 64, workers: 2}
loader: {batch_size: 4, seq_len: 4, long_seq_len: 8, long_every: 4}
tokenizer:
  image_size: 64
  patch: 16
  num_latents: 8
  bottleneck_dim: 8
  encoder: {width: 32, depth: 1, heads: 2, kv_heads: 2, context: 4}
  decoder: {width: 32, depth: 1, heads: 2, kv_heads: 2, context: 4}
  batch_size: 2
  seq_len: 3
  eval_clips: 4
train: {steps: 4, eval_every: 2, ckpt_every: 2, log_every: 1}
optim: {warmup_steps: 2}
# dynamics (docs/dynamics.md): N_b·D_b = 64 values → 4 spatial tokens × 16 channels.
dynamics:
  spatial_tokens: 4
  registers: 1
  transformer: {width: 32, depth: 2, heads: 2, kv_heads: 1, temporal_every: 2, temporal_mode: time, context: 4}
sampling: {steps: 2, eval_rollouts: 1, eval_context: 2, eval_frames: 3, compile: false}  # no torch.compile in tests
# agent (docs/agent.md): tiny heads, 3-frame imagination, 2 diamond episodes of 30 steps.
agent: {head_hidden: 32, bins: 31}
imagine: {context: 2, horizon: 3, batch_size: 2}
diamond: {episodes: 2, steps: 30, envs: 2}
