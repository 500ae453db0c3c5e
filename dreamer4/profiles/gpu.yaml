# gpu: one GPU, hours; closer to the paper's quality regime.
collect: {episodes: 1024, length: 2000, workers: 8}
loader: {batch_size: 32, seq_len: 32, long_seq_len: 96, long_every: 10}
tokenizer:
  image_size: 64
  patch: 8
  num_latents: 64
  bottleneck_dim: 16
  encoder: {width: 512, depth: 8, heads: 8, kv_heads: 8, context: 32}
  decoder: {width: 512, depth: 8, heads: 8, kv_heads: 8, context: 32}
train: {steps: 100000, precision: bf16}
