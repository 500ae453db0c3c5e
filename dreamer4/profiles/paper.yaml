# paper: the paper's sizes (400M tokenizer, 1.6B dynamics, N_z=256, C=192, T1/T2=64/256).
# Instantiates on the meta device here; trains only on a cluster (torchrun + FSDP).
collect: {episodes: 4096, length: 10000, workers: 16}
loader: {batch_size: 1, seq_len: 64, long_seq_len: 256, long_every: 10}
tokenizer:
  image_size: 640
  patch: 16
  num_latents: 512
  bottleneck_dim: 16
  encoder: {width: 1024, depth: 16, heads: 16, kv_heads: 16, context: 192}
  decoder: {width: 1024, depth: 16, heads: 16, kv_heads: 16, context: 192}
train: {steps: 1000000, precision: bf16}
