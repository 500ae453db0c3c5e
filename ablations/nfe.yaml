# Generation quality versus sampling steps (the paper's fig:nfe): shortcut forcing against
# diffusion forcing, both with the x-space loss and the ramp weight, on the profile's final
# architecture. Two trained models (rows, cumulative as in every spec); the number of sampling
# steps K is swept at evaluation only (`sweep`: one training per row, one FVD per K).
#
# A diffusion forcing model is always conditioned on d = d_min, whatever K (it never saw another
# step size; `dreamer4.objectives.step_condition`), so its K < 64 points are plain Euler steps of
# a model trained for K = 64. The paper's figure gives no numbers in its source, only the claim
# of its caption, so there are no `paper` blocks here.
version: 2
experiment: nfe
description: >-
  FVD versus sampling steps K for shortcut forcing and diffusion forcing (fig:nfe), both x-loss
  with ramp weight.
metrics: [fvd]

base:
  objective.shortcut: true
  objective.prediction: x
  objective.loss_space: x
  objective.ramp: true

# Two trained models, each with twice a cascade row's compute (`ablations/cascade.yaml` budget).
seeds:
  smoke: [0, 1]
  small: [0, 1]
budget:
  smoke: 2.4e+8
  small: 8.0e+12

profiles:
  small:
    optim.warmup_steps: 20

sweep:
  key: sampling.steps
  values: [1, 2, 4, 8, 16, 32, 64]

rows:
  - id: shortcut_forcing
    name: Shortcut forcing
    overrides: {}
  - id: diffusion_forcing
    name: Diffusion forcing
    overrides:
      objective.shortcut: false

# fig:nfe caption: "Shortcut forcing with only 4 sampling steps approaches the quality of
# diffusion forcing with 64 steps". `row@K` names one point of the sweep.
claims:
  - id: shortcut_k4_approaches_df_k64
    claim: shortcut forcing at K=4 approaches diffusion forcing at K=64
    checks:
      - {metric: fvd, row: shortcut_forcing@4, vs: diffusion_forcing@64, expect: no_increase, tolerance: 0.25}
  - id: shortcut_beats_df_at_k4
    claim: at K=4 shortcut forcing beats diffusion forcing
    checks:
      - {metric: fvd, row: shortcut_forcing@4, vs: diffusion_forcing@4, expect: decrease, tolerance: 0.1}
