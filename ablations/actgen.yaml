# Action generalization (the paper's §4.3, fig:actgen), as data.
#
# Read by `dreamer4.experiments.actgen` (format: docs/actgen.md). The generic part has the shape of
# every spec (docs/cascade.md): `version`, `experiment`, `base`, `profiles` and an ordered list of
# `rows`, each row's overrides applied on top of the previous row (cumulative). Resolution, per
# profile: profile config → `base` → `profiles.<profile>` → row 1 → row 2 → …
# Four keys are this experiment's own:
#   tokenizer  `train.*` overrides for the one shared tokenizer (its own budget; rows' `train.*`
#              is the dynamics models' budget)
#   protocol   how every model is evaluated (per-profile values under `protocol.profiles`)
#   panels     the two halves of fig:actgen: which rows, evaluated on which holdout domain,
#              normalised between which zero (no actions) and full (all actions) rows
#   claims     the rules the verdicts are read by, fixed here before any run (docs/actgen.md "Verdicts")
#
# Every model trains on the same videos (both domains, the same tokenizer, the same latents); rows
# may change only `loader.action_label_frac` and `loader.action_label_domains` (checked), so a
# difference between two rows is a difference in action labels alone. Labels go to the *first*
# episodes in dataset order (`dreamer4.data.loader`: the paper's "first in sequential order of the
# dataset"), never a random subset. Hours are frames: a fraction f of the 2541 hours is the prefix
# of episodes holding the nearest to f of the train frames; what was realised is recorded per row.
#
# Bump `version` when the measurement protocol or a verdict rule changes in a way `protocol` does
# not capture. v2: three-way verdicts from the `level` bootstrap interval (was: a gap below `sigma`
# standard errors is "not resolved"), and `claims`. v3: `golden` — at small, every row trains the
# golden recipe's dynamics stages on the shipped golden tokenizer (was: 450 steps of the profile's
# recipe on a tokenizer trained here).
version: 3
experiment: actgen
description: >-
  Action generalization (fig:actgen): PSNR/SSIM of 16-step action-conditioned generations from
  holdout contexts, for models trained on all videos with action labels for the first 0, 10, 100,
  1000 or 2541 of 2541 "hours", and for a model with actions only in the overworld evaluated on the
  nether; normalised between the no-action (0%) and all-action (100%) models.
metrics: [psnr, ssim]

base:
  # Its own dataset: videos of both domains (the cascade's data/<profile> holds overworld only, and
  # its tokenizer must not change because this experiment adds nether episodes).
  data_dir: data/{profile}-actgen

# The world-model issue's recipe: at the recipe's profile (small) each row trains the recipe's
# dynamics stages — diffusion-forcing pretraining with the context skip, then shortcut finetuning
# from its weights (recipes/golden.yaml) — on the golden bundle's tokenizer, shared by every row and
# never trained here. Only the tokenizer is reused: no row starts from dynamics weights that saw an
# action label (the overworld-only row never sees a nether action). Other profiles train one stage
# on a tokenizer of their own.
golden:
  recipe: recipes/golden.yaml
  bundle: checkpoints/small

profiles:
  # small: 2 × 80 episodes of 400 steps (≈ 64k frames, the cascade's data size) → 144 train
  # episodes, so the 10-hour point (0.39%) still labels one episode (a prefix needs > 127 equal
  # episodes to be non-empty at 10/2541). Six dynamics models, each the recipe's 10,000 + 1,000
  # steps at one thread, so that `actgen run --jobs 2` trains two rows at once on a 2-core machine
  # (measured: 63 min per row per process on a 2-core AVX-512 BF16 CPU, two rows at once; docs/actgen.md).
  small:
    collect.episodes: 80
    collect.length: 400
    train.threads: 1

tokenizer:
  profiles: {}  # small: the golden bundle's tokenizer (`golden`); smoke/gpu/paper: the profile's budget

protocol:
  horizon: 16     # generated frames per window (paper: 16-step generations)
  context: null   # context frames; null = the dynamics context C − 1 (paper: 320 frames)
  windows: 64     # N holdout windows per evaluation domain, evenly spread over the holdout episodes
  batch: 64       # windows generated at once
  seed: 0         # generation noise; the same noise for every model (paired comparison)
  bootstrap: 2000 # paired bootstrap resamples over windows (table time)
  level: 0.95     # coverage of the percentile intervals every verdict is read from (table time)
  profiles:
    smoke: {windows: 4, bootstrap: 200}
    gpu: {windows: 256}
    paper: {windows: 1024}

rows:
  # paper: the paper's own numbers. `hours` = hours of labelled video of the 2541 (null where the
  # experiment is not an amount); `psnr_rel` / `ssim_rel` = % of the way from the no-action to the
  # all-action model, as the text of §4.3 states them. The figure's values are not in the LaTeX
  # source (its image is empty there), so only the numbers the text states are stored; the
  # 1000-hour point is stated nowhere in the text (null). 0 and 100 are the references' values by
  # definition of the normalisation.
  - id: actions_0h
    name: No actions (0 h)
    overrides:
      loader.action_label_frac: 0.0
    paper: {hours: 0, psnr_rel: 0, ssim_rel: 0}
    note: "the normalisation's zero (paper: 0% by definition)"

  - id: actions_10h
    name: 10 of 2541 h of actions
    overrides:
      loader.action_label_frac: 0.003935458480913026  # = 10/2541
    paper: {hours: 10, psnr_rel: 53, ssim_rel: 75}
    note: '§4.3: "With only 10 hours of actions, Dreamer 4 achieves 53% PSNR and 75% SSIM"'

  - id: actions_100h
    name: 100 of 2541 h of actions
    overrides:
      loader.action_label_frac: 0.03935458480913026  # = 100/2541
    paper: {hours: 100, psnr_rel: 85, ssim_rel: 100}
    note: '§4.3: "With 100 hours of actions, the performance increases further to 85% PSNR and 100% SSIM"'

  - id: actions_1000h
    name: 1000 of 2541 h of actions
    overrides:
      loader.action_label_frac: 0.3935458480913026  # = 1000/2541
    paper: {hours: 1000, psnr_rel: null, ssim_rel: null}
    note: "the paper's value is only in fig:actgen, whose numbers are not in the LaTeX source"

  - id: actions_all
    name: All actions (2541 h)
    overrides:
      loader.action_label_frac: 1.0
    paper: {hours: 2541, psnr_rel: 100, ssim_rel: 100}
    note: "the normalisation's 100% (paper: 100% by definition); both domains labelled"

  - id: overworld_only
    name: Overworld actions only
    overrides:
      loader.action_label_domains: [overworld]  # action_label_frac stays 1.0: every overworld episode
    paper: {hours: null, psnr_rel: 76, ssim_rel: 80}
    note: '§4.3: "76% of the PSNR and 80% of the SSIM"; the paper evaluates on the Nether and End, we on the nether'

panels:
  - id: amount
    name: Amount of actions
    figure: fig:actgen (left)
    eval_domains: [overworld, nether]  # the whole holdout set, as the paper's
    zero: actions_0h
    full: actions_all
    rows: [actions_0h, actions_10h, actions_100h, actions_1000h, actions_all]

  - id: extrapolation
    name: Overworld actions, evaluated on the nether
    figure: fig:actgen (right)
    eval_domains: [nether]
    zero: actions_0h
    full: actions_all
    rows: [actions_0h, overworld_only, actions_all]

# Claims: each is decided by the `protocol.level` paired-bootstrap interval over the panel's windows
# (percentile), never by a point value: reproduced when the interval lies wholly above `threshold`,
# contradicted when wholly below, inconclusive otherwise.
#   gain_above  m(row) − m(zero) > threshold, in the metric's units (dB for PSNR). On the full row
#               with threshold 0 it is the gap claim "action labels help" (the table's gap verdict).
#   rel_above   rel(row) = (m − m_zero)/(m_full − m_zero) > threshold. rel is undefined where the gap
#               may be ≤ 0, so the claim is "not evaluated" unless the panel's gap is reproduced.
# The rel claims: every row whose paper value the text of §4.3 states above 50% (10 h: 53% / 75%,
# 100 h: 85% / 100%, overworld only on the Nether and End: 76% / 80%) "recovers more than half of the
# all-action gain". One training seed per row: the intervals cover evaluation noise only.
claims:
  - {id: amount_gap_psnr, name: "action labels improve PSNR (all vs no actions)",
     panel: amount, row: actions_all, metric: psnr, expect: gain_above, threshold: 0}
  - {id: amount_gap_ssim, name: "action labels improve SSIM (all vs no actions)",
     panel: amount, row: actions_all, metric: ssim, expect: gain_above, threshold: 0}
  - {id: extrapolation_gap_psnr, name: "action labels improve nether PSNR (all vs no actions)",
     panel: extrapolation, row: actions_all, metric: psnr, expect: gain_above, threshold: 0}
  - {id: extrapolation_gap_ssim, name: "action labels improve nether SSIM (all vs no actions)",
     panel: extrapolation, row: actions_all, metric: ssim, expect: gain_above, threshold: 0}
  - {id: h10_half_psnr, name: "10 h of actions recover more than half of the all-action PSNR gain",
     panel: amount, row: actions_10h, metric: psnr, expect: rel_above, threshold: 0.5}
  - {id: h10_half_ssim, name: "10 h of actions recover more than half of the all-action SSIM gain",
     panel: amount, row: actions_10h, metric: ssim, expect: rel_above, threshold: 0.5}
  - {id: h100_half_psnr, name: "100 h of actions recover more than half of the all-action PSNR gain",
     panel: amount, row: actions_100h, metric: psnr, expect: rel_above, threshold: 0.5}
  - {id: h100_half_ssim, name: "100 h of actions recover more than half of the all-action SSIM gain",
     panel: amount, row: actions_100h, metric: ssim, expect: rel_above, threshold: 0.5}
  - {id: overworld_half_psnr, name: "overworld actions recover more than half of the all-action PSNR gain on the nether",
     panel: extrapolation, row: overworld_only, metric: psnr, expect: rel_above, threshold: 0.5}
  - {id: overworld_half_ssim, name: "overworld actions recover more than half of the all-action SSIM gain on the nether",
     panel: extrapolation, row: overworld_only, metric: ssim, expect: rel_above, threshold: 0.5}
