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
