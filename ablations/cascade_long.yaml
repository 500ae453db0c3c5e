# The design cascade with 4× the training compute per row and 3 seeds. Same rows, claims and paper
# numbers (inherited); results in results/ablations_long/<profile>/, shared stages (data,
# tokenizer, BC policy, FVD reference) reused from runs/<profile>/shared/. Several hours at small on
# both cores: resumable, one result file per finished (row, seed).
#
#   make table-ablations SPEC=ablations/cascade_long.yaml
#
# Why: at cascade.yaml's budget most FVD claims stay inconclusive (docs/cascade.md).
extends: cascade.yaml
experiment: ablations_long
description: >-
  tab:ablations with 4× the training compute per row and 3 seeds.
seeds:
  small: [0, 1, 2]
# 4× cascade.yaml's compute per row.
budget:
  smoke: 4.8e+8
  small: 1.6e+13
profiles:
  small:
    optim.warmup_steps: 50
