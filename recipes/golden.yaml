# The golden small world model (issue 18): what `make golden-model` trains and checkpoints/small ships.
# docs/dynamics.md "The golden model" has the runs that chose it. Every stage is resumable; budgets are
# steps (never the clock), precision auto (fp32 on AVX2, bf16 on AMX). The tokenizer trains at one thread;
# the dynamics at two (≈ 3× faster per step than one on the 2-core AVX2 machine, docs/dynamics.md), so give
# them the machine alone. The thread count is part of each stage's config hash (it changes the last bits).
#
# Stages, each a dotted-override list applied to `profile` (+ `base`, + `seed=S` for the dynamics):
#   data       both domains into one folder (play switches domains; the overworld is the cascade's data)
#   tokenizer  one tokenizer on both domains, shared by every dynamics seed; 8,000 steps (v3): its holdout
#              ceiling rose 32.4 → 38.2 dB and every gain over copy with it (docs/dynamics.md, recipe v3)
#   pretrain   diffusion forcing (no teacher passes: ≈ 1.6× the steps of shortcut forcing per FLOP),
#              with the context skip — the recipe that beat copy-last-frame in 4 of 4 seeds (session 5)
#   finetune   shortcut forcing from the pretrained weights, so that K = 4 samples work
#   eval       per domain, sampled at the play settings and as a mean prediction
version: 3
profile: small
base:
  - data_dir=data/{profile}-golden
  - runs_dir=runs/{profile}/golden
  - dynamics.context_skip=true
  - train.threads=1
domains: [overworld, nether]
tokenizer: [train.steps=8000]
pretrain: [objective.shortcut=false, train.steps=10000, train.compile=true, train.threads=2]
finetune: [objective.shortcut=true, train.steps=1000, train.threads=2]
# What play uses (K = 4 at the profile's context signal) and the MSE-optimal one-pass continuation.
eval:
  sampled: [sampling.steps=4]
  mean: [sampling.mean=true, sampling.steps=1, sampling.context_signal=0.984375]
# evaluate_dynamics's holdout protocol per domain (the defaults: docs/dynamics.md "Quality").
protocol: {windows: 128, context: 8, horizon: 16, long_windows: 8, long_frames: 128}
seeds: [0, 1, 2]
# The same seed with more overrides on both dynamics stages (`--control NAME`; never exported): every
# action hidden, the "actions matter" control (scored unlabeled on the same windows and noise seeds).
controls:
  no_actions: [loader.action_label_frac=0.0]
# Departures from the paper this model carries (ids of docs/departures.yaml; the card lists their text).
departures: [crafter_for_minecraft, scripted_contractor, nether_reskin, scaled_sizes, small_interleave,
             training_budgets, patch_aligned_latents, lpips_random_trunk, bootstrap_frac, tau_grid,
             context_skip, df_recipe_vs_copy, spatial_slot_embedding, context_signal, mean_prediction]
