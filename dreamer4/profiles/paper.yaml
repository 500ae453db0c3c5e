# paper: the paper's sizes (400M tokenizer, 1.6B dynamics, N_z=256, C=192, T1/T2=64/256).
# Instantiates on the meta device here; trains only on a cluster (torchrun + FSDP).
collect: {episodes: 4096, length: 10000, workers: 16}
loader: {batch_size: 1, seq_len: 64, long_seq_len: 256, long_every: 10}
# tokenizer (paper §3.1, appendix A): 360×640 frames zero-padded to 384×640, patch 16 → 960
# patch tokens, N_b=512 latents × D_b=16. Width/depth are not in the paper: 2×16 layers at width
# 1024 give its ≈400M parameters (docs/tokenizer.md). Heads and context are our choice.
tokenizer:
  image_size: 640
  image_height: 360
  pad: [24, 0]
  patch: 16
  num_latents: 512
  bottleneck_dim: 16
  encoder: {width: 1024, depth: 16, heads: 16, kv_heads: 16, context: 192}
  decoder: {width: 1024, depth: 16, heads: 16, kv_heads: 16, context: 192}
train: {steps: 1000000}
# dynamics (paper appendix A): the 512×16 bottleneck reshaped to N_z = 256 tokens × 32 channels,
# context C = 192, ~1.6B parameters (width 2048, 36 layers, GQA 16/4, long context every 4 layers).
# Registers: the paper does not give S_r; 8 here. The paper's Minecraft action space is
# `keyboard_mouse`; the suite's data is Crafter, so the profile keeps `crafter`. For the VPT
# data add `--config dreamer4/profiles/vpt_paper.yaml` (docs/vpt.md).
dynamics:
  spatial_tokens: 256
  registers: 8
  transformer: {width: 2048, depth: 36, heads: 16, kv_heads: 4, temporal_every: 4, temporal_mode: time, context: 192}
sampling: {steps: 4, eval_rollouts: 16, eval_context: 32, eval_frames: 64}
# agent (paper §3.3, §4.1): MTP L=8, 1000 evaluation episodes. Head width is not in the paper.
agent: {head_hidden: 1024}
imagine: {context: 32, horizon: 64, batch_size: 256}
diamond: {episodes: 1000, steps: 10000, envs: 250}
