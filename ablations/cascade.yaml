# The design cascade of the paper's tab:ablations (§4.4 "Model Design"), as data.
#
# Read by `dreamer4.experiments.spec` (format: docs/cascade.md). Resolution, per profile:
#   profile config → `base` → `profiles.<profile>` → row 1 → row 2 → … (each row on top of the
#   previous one: the cascade is cumulative, exactly as the table reads).
# Keys are dotted leaves of the typed config (dreamer4/config.py). A value is either a literal,
# or a relative operator evaluated against the previous row ("parent"):
#   {times: n} / {div: n}      parent's value × n / ÷ n (integers must divide exactly)
#   {from: profile}            this key's value in the profile config (the final design at that scale)
#   {from: profile, div: 4}    the profile's value ÷ 4
#   {from: a.b}                the parent's value of another key
# Profiles hold the *final* Dreamer 4 design at their scale, so the cascade starts by undoing it
# (`base`) and its rows restore it step by step: the last row resolves to the profile config
# (tested), and relative steps (N_z ×2 then ×2 again) are the same at every profile.
#
# Bump `version` when the measurement protocol changes (what is measured, how, on which data):
# result files of another version are re-measured. Config changes need no bump: every result
# is keyed by its row's config hash too.
version: 2
experiment: ablations
description: >-
  Cascade of model design choices (tab:ablations): from a naive diffusion forcing transformer
  (K=64, v-prediction, v-loss, dense attention in every layer, N_z = final/4) to Dreamer 4.
metrics: [train_step_s, fps, fvd, kvd]

# The naive diffusion forcing transformer. "Single batch length": every batch is long (T2 > C),
# as the paper's baseline trains on full-length sequences; alternating many short T1 batches with
# occasional long T2 ones is what makes the "+ Alternating batch lengths" row 6.5× cheaper per step
# (9.8 → 1.5 s). (Training only on short T1 batches would instead make the baseline the cheapest.)
base:
  objective.shortcut: false
  objective.prediction: v
  objective.loss_space: v
  objective.ramp: false
  sampling.steps: 64
  loader.length_schedule: long
  dynamics.transformer.temporal_every: 1
  dynamics.transformer.temporal_mode: dense
  dynamics.transformer.kv_heads: {from: dynamics.transformer.heads}
  dynamics.registers: 0
  # The paper's baseline has N_z = 64 of its final 256: a quarter of the profile's (final) N_z.
  # channels stay derived (DynamicsConfig.channels = None): N_z · channels = N_b · D_b, so fewer
  # tokens carry more channels each (paper profile: 64 × 128 → 128 × 64 → 256 × 32).
  dynamics.spatial_tokens: {from: profile, div: 4}

# Seeds per row: every row runs at each seed, and rows at one seed share their random draws (init,
# data order, generation noise) so comparisons are paired (docs/cascade.md "Seeds and verdicts").
# Fixed before the run; never raised after seeing results.
seeds:
  smoke: [0, 1]
  small: [0, 1]
  gpu: [0, 1, 2]
  paper: [0]

# Equal training compute per row, the machine-independent form of the paper's 48 hours per row:
# train.steps = budget / the row's FLOPs per step (`dreamer4.train.budget`), so cheaper designs train
# longer. small: ≈ 70 steps of the final design, ≈ 170 of the first row (docs/cascade.md "Budget").
budget:
  smoke: 1.2e+8
  small: 4.0e+12

# Per-profile additions to `base` (sizes and training settings only, never design steps).
profiles:
  small:
    # A short budget: warm up over the first 20 steps (the profile's 100 would be most of a row).
    optim.warmup_steps: 20

rows:
  - id: df
    name: Diffusion Forcing Transformer
    overrides: {}
    paper: {train_step_s: 9.8, fps: 0.8, fvd: 306}

  - id: k4
    name: + Fewer sampling steps (K=4)
    overrides:
      sampling.steps: 4
    paper: {train_step_s: 9.8, fps: 9.1, fvd: 875}

  - id: shortcut
    name: + Shortcut model
    overrides:
      objective.shortcut: true
    paper: {train_step_s: 9.8, fps: 9.1, fvd: 329}

  - id: x_pred
    name: + X-Prediction
    overrides:
      objective.prediction: x
    paper: {train_step_s: 9.8, fps: 9.1, fvd: 326}

  - id: x_loss
    name: + X-Loss
    overrides:
      objective.loss_space: x
    paper: {train_step_s: 9.8, fps: 9.1, fvd: 151}

  - id: ramp
    name: + Ramp weight
    overrides:
      objective.ramp: true
    paper: {train_step_s: 9.8, fps: 9.1, fvd: 102}

  - id: alt_lengths
    name: + Alternating batch lengths
    overrides:
      loader.length_schedule: alternating  # every `loader.long_every`-th batch long (profile's value)
    paper: {train_step_s: 1.5, fps: 9.1, fvd: 80}

  - id: temporal_every
    name: + Long context every 4 layers
    # The profile's interleave: 4 at gpu/paper; 2 at small (depth 6) and smoke, whose 2 layers cannot hold a
    # group of 4 (the transformer refuses temporal_every > depth).
    overrides:
      dynamics.transformer.temporal_every: {from: profile}
    paper: {train_step_s: 0.6, fps: 18.9, fvd: 70}

  - id: gqa
    name: + GQA
    overrides:
      dynamics.transformer.kv_heads: {from: profile}
    paper: {train_step_s: 0.5, fps: 23.2, fvd: 71}

  - id: time_factorized
    name: + Time factorized long context
    overrides:
      dynamics.transformer.temporal_mode: time
    paper: {train_step_s: 0.4, fps: 30.1, fvd: 91}

  - id: registers
    name: + Register tokens
    overrides:
      dynamics.registers: {from: profile}
    paper: {train_step_s: 0.5, fps: 28.9, fvd: 91}

  - id: nz128
    name: + More spatial tokens (N_z=128)
    overrides:
      dynamics.spatial_tokens: {times: 2}
    paper: {train_step_s: 0.8, fps: 25.7, fvd: 66}

  - id: nz256
    name: + More spatial tokens (N_z=256)
    overrides:
      dynamics.spatial_tokens: {times: 2}
    paper: {train_step_s: 1.7, fps: 21.4, fvd: 57}

# The claims of §4.4 about this table, as rules fixed before the run. Each check compares `metric`
# of `row` with the same metric of `vs` (ratio = row / vs) and expects it to `increase` (by more than
# `tolerance`), `decrease`, `no_increase` (not by more than the tolerance), `no_decrease`, or
# `no_change` (within ± tolerance: two one-sided tests). The verdict is read off the ratio's 95%
# interval over the seeds (`level`): reproduced when it lies wholly on the paper's side of the
# tolerance, contradicted when wholly on the other, inconclusive otherwise (dreamer4/report/claims.py).
# `dreamer4 cascade table` writes claims.md; on the paper's own numbers every claim holds (tested).
claims:
  - id: fewer_steps_degrade
    claim: K=4 without shortcut degrades FVD
    checks:
      - {metric: fvd, row: k4, vs: df, expect: increase, tolerance: 0.1}
  - id: shortcut_recovers
    claim: shortcut at K=4 recovers the quality of K=64
    checks:
      - {metric: fvd, row: shortcut, vs: df, expect: no_increase, tolerance: 0.25}
      - {metric: fvd, row: shortcut, vs: k4, expect: decrease, tolerance: 0.1}
  - id: x_loss
    claim: x-loss improves FVD
    checks:
      - {metric: fvd, row: x_loss, vs: x_pred, expect: decrease, tolerance: 0.05}
  - id: ramp
    claim: ramp improves FVD
    checks:
      - {metric: fvd, row: ramp, vs: x_loss, expect: decrease, tolerance: 0.05}
  - id: alt_lengths
    claim: alternating lengths cut train-step time
    checks:
      - {metric: train_step_s, row: alt_lengths, vs: ramp, expect: decrease, tolerance: 0.1}
  - id: temporal_every
    claim: long context every 4 layers speeds inference
    checks:
      - {metric: fps, row: temporal_every, vs: alt_lengths, expect: increase, tolerance: 0.05}
  - id: gqa
    claim: GQA speeds inference without hurting FVD
    checks:
      - {metric: fps, row: gqa, vs: temporal_every, expect: increase, tolerance: 0.05}
      - {metric: fvd, row: gqa, vs: temporal_every, expect: no_increase, tolerance: 0.1}
  - id: time_factorized
    claim: time-factorized long context speeds inference
    checks:
      - {metric: fps, row: time_factorized, vs: gqa, expect: increase, tolerance: 0.05}
  - id: registers
    claim: register tokens do not change FVD measurably
    checks:
      - {metric: fvd, row: registers, vs: time_factorized, expect: no_change, tolerance: 0.1}
  - id: spatial_tokens
    claim: more spatial tokens improve FVD and cost speed
    checks:
      - {metric: fvd, row: nz128, vs: registers, expect: decrease, tolerance: 0.05}
      - {metric: fvd, row: nz256, vs: nz128, expect: decrease, tolerance: 0.05}
      - {metric: fps, row: nz128, vs: registers, expect: decrease, tolerance: 0.05}
      - {metric: fps, row: nz256, vs: nz128, expect: decrease, tolerance: 0.05}
