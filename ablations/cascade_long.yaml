# The design cascade with longer training per row: 480 s at the small profile (4× cascade.yaml's
# 120 s), with the small profile's own fast-learning recipe (lr 1e-3, batch 8, bootstrap_frac 0.25)
# instead of the recipe cascade.yaml pins for its committed results. Same rows, claims and paper
# numbers (inherited); results in results/ablations_long/<profile>/, shared stages (data,
# tokenizer, BC policy, FVD reference) reused from runs/<profile>/shared/.
#
#   make table-ablations SPEC=ablations/cascade_long.yaml   # ≈ 13 × (480 + ≈ 90) s + shared ≈ 2.2 h at small
#
# Why: at 120 s per row every FVD claim of cascade.yaml is unresolved (docs/cascade.md "FVD against
# training time").
extends: cascade.yaml
experiment: ablations_long
description: >-
  tab:ablations with 4× the training per row (480 s at small) and the small profile's fast recipe.
profiles:
  small:
    train.time_budget_s: 480
    optim.lr: 0.001
    loader.batch_size: 8
    objective.bootstrap_frac: 0.25
