# Every place the suite departs from the paper (../shared/paper/dreamer4.tex), as data.
#
# Rendered into docs/departures.md by `make departures` (dreamer4/report/departures.py); checked by
# `make departures-check` and tests/test_departures.py. Edit this file, never the .md.
#
# Per entry:
#   id        lower-case identifier, unique
#   what      the departure in one line
#   paper     what the paper says or does, with its section / equation label where it has one
#   ours      what the suite does and why
#   switch    dotted key(s) of dreamer4/config.py that turn it on/off or set it; null where no
#             config field does. The default shown in the table is read from
#             `load_config("small")`, never stored here.
#   evidence  optional list of {file, note}: a file under results/ or docs/ holding a measured A/B,
#             and what it showed, with the numbers as that file states them.
departures:
  # ------------------------------------------------------------------ environment and data
  - id: crafter_for_minecraft
    what: Crafter (2D, 64×64 frames, 17 discrete actions) stands in for Minecraft.
    paper: >-
      Minecraft with the VPT contractor dataset: 360×640 frames at 20 FPS, 23 binary keys and a
      121-class mouse (sec:control, appendix "Minecraft VPT").
    ours: >-
      The VPT data cannot be had offline, so the experiments run on Crafter 1.8.3 (same mechanics
      ladder), made deterministic for (seed, actions) → frames (DESIGN §5, docs/tasks.md). The VPT
      importer and its profiles exist for when the data is present (`dreamer4 data import-vpt`,
      dreamer4/profiles/vpt_*.yaml, docs/vpt.md); the paper profile keeps the `crafter` action space.
    switch: null

  - id: scripted_contractor
    what: A scripted demonstrator records the dataset in place of human VPT contractors.
    paper: The VPT contractor dataset, 2.5K hours of human play (sec:control "Offline setting").
    ours: >-
      `dreamer4.data.contractor` plans over the env's internal world state, with action noise and
      exploratory segments so the data is diverse and imperfect; its per-milestone success rates are
      reported like the agents' (results/data/contractor.md). Learned agents see only pixels and
      actions, never the internal state.
    switch: [collect.policy, contractor.noise, contractor.explore_prob, contractor.explore_steps]

  - id: tasks_and_ladder
    what: The paper's tasks and prompt ladder mapped onto Crafter achievements.
    paper: 20 Minecraft tasks (tab:mc_tasks) and a linear prompt sequence toward diamonds (tab:mc_ladder).
    ours: >-
      22 agent tasks (`envs.tasks.AGENT_TASKS`: the ladder's achievements plus survival and combat).
      The ladder drops the planks, stick and iron-ingot rungs (no Crafter counterpart), gathers all
      its wood up front and adds a `collect_coal` rung because Crafter's iron pickaxe needs coal
      (docs/tasks.md §7).
    switch: loader.tasks

  - id: nether_reskin
    what: The held-out "Nether" is a re-skinned Crafter world, and it is the only held-out domain.
    paper: >-
      Overworld vs Nether + End split of the VPT recordings by item events; extrapolation is
      evaluated on the Nether and End (sec:actgen, appendix "Minecraft Overworld and Nether split").
    ours: >-
      `env.domain: nether` recolours the textures and, with `env.worldgen_shift`, shifts world
      generation toward stone and lava; actions and mechanics are unchanged (DESIGN §5, docs/actgen.md
      "Not done").
    switch: [env.domain, env.worldgen_shift]

  - id: action_labels_by_episode
    what: Action labels are kept for whole episodes, so the realised label fraction differs from the nominal hours.
    paper: >-
      0, 10, 100, 1000 and 2541 hours of actions, "the first in sequential order of the dataset"
      (sec:actgen "Amount of actions").
    ours: >-
      The loader labels the prefix of episodes in dataset order whose frame count is nearest to
      `loader.action_label_frac` of the eligible frames; each result records the fraction realised
      (at small the 10-hour point labels 1 of 144 episodes: 0.70% instead of 0.39%; docs/actgen.md).
    switch: [loader.action_label_frac, loader.action_label_domains]

  # ------------------------------------------------------------------ sizes and budgets
  - id: scaled_sizes
    what: Model, data and context sizes are scaled per named profile.
    paper: >-
      400M tokenizer + 1.6B dynamics, N_z = 256, C = 192, T1/T2 = 64/256, 360×640 frames, 256–1024
      TPU-v5p (§4 "Experiments" introduction, appendix "Minecraft VPT").
    ours: >-
      Profiles smoke / small / gpu / paper keep the structure and scale sizes by consistent factors
      (DESIGN §2); the paper profile builds on the meta device at the paper's parameter counts
      (docs/transformer.md). Where the paper gives no value (tokenizer width, depth, heads and
      context; S_r = 8 registers; head widths) the numbers are ours (dreamer4/profiles/paper.yaml,
      docs/tokenizer.md).
    switch: profile

  - id: small_interleave
    what: The small profile puts a long-context (time) layer every 2 layers, not every 4.
    paper: Temporal attention only once every 4 layers (§3.4 "Efficient Transformer", "Efficiency").
    ours: >-
      At depth 6, "every 4" would leave one time layer, the last, after which no layer could move
      what it read from the past across space; small is S T S T S T. The gpu and paper profiles use
      4, and the cascade's "+ Long context every 4 layers" row takes the profile's value
      (docs/dynamics.md, docs/cascade.md).
    switch: dynamics.transformer.temporal_every
    evidence:
      - file: results/ablations/small/claims.md
        note: '"long context every 4 layers speeds inference" at small (every 2 vs every layer; 4e12 FLOPs/row, S = 2): fps ×1.06 [0.94, 1.19], inconclusive'
      - file: results/ablations_long/small/claims.md
        note: 'same claim at 1.6e13 FLOPs/row, S = 3 (bf16; FPS re-timed in 4 rounds by `cascade retime`): fps ×1.11 [0.99, 1.24], inconclusive'

  - id: training_budgets
    what: Each experiment row trains for a small fixed budget on the CPU instead of 48 hours.
    paper: >-
      Each cascade model is trained for 48 hours, then evaluated (sec:modeldesign); models train on
      256–1024 TPU-v5p.
    ours: >-
      Training length is `train.steps`, fixed before training, so a result depends on config, seed and
      code only (DESIGN §8). The cascade and nfe specs derive each row's steps from an equal-compute
      FLOP budget (`budget:` in ablations/cascade.yaml, `dreamer4.train.budget`: cheaper designs train
      longer), the machine-independent form of the paper's 48 hours per row; the other specs and the
      profiles state steps. The results committed before that change were trained under per-row
      wall-time budgets (120 s per row at small, 480 s in cascade_long; docs/cascade.md).
    switch: train.steps
    evidence:
      - file: results/ablations/small/claims.md
        note: 'equal FLOP budget 4e12 per row, S = 2 seeds (2026-12-17): 2 reproduced, 1 contradicted, 7 inconclusive of 10 claims (the 120 s wall-clock rows before it: 2 / 5 / 2 of 9)'
      - file: results/ablations_long/small/claims.md
        note: 'cascade_long, 1.6e13 FLOPs per row (4×), S = 3 seeds (2026-12-24, bf16): 2 reproduced, 1 contradicted, 7 inconclusive of 10 claims (its 480 s wall-clock predecessor, one seed per row: 4 reproduced, 3 not, 2 inconclusive of 9; docs/cascade.md)'
      - file: docs/cascade.md
        note: 'two rows at 480 s with the old recipe: x_loss 1,912 ± 95 → 2,120 ± 57, ramp 12,334 ± 610 → 3,180 ± 64 (FVD); with the fast recipe 763 ± 38 and 838 ± 26 — the recipe, not the 4× budget alone'

  # ------------------------------------------------------------------ tokenizer
  - id: patch_aligned_latents
    what: At small, one tokenizer latent per patch, patches aligned to Crafter's 7-pixel tiles.
    paper: >-
      Learned latent tokens with no stated position; patch 16 on 360×640 frames padded to 384×640
      (sec:tokenizer, appendix "Minecraft VPT").
    ours: >-
      `tokenizer.latent_layout` is a ladder of locality priors: `free` (the paper's literal reading,
      the config default), `patch_grid` (latent i at patch i's 2D RoPE position), `patch_aligned`
      (also adds patch i's embedding to latent i and latent i's to read-out i). Small uses
      `patch_aligned` with patch 7 on frames padded to 70×70, one patch per tile. Attend rules and
      the tanh bottleneck are the paper's (docs/tokenizer.md).
    switch: [tokenizer.latent_layout, tokenizer.patch, tokenizer.pad]
    evidence:
      - file: docs/tokenizer.md
        note: 'contractor data, 1,000 steps: patch_grid (dense, 4 heads) 20.39 dB / 0.688 vs patch_aligned (space + time, 2 heads) 39.01 dB / 0.948'
      - file: docs/tokenizer.md
        note: 'random-policy frames, 1,500 steps, free latents: patch 8 21.03 / 0.658 vs patch 7 + pad 21.79 / 0.763; patch 7 + pad with patch_grid 28.92 / 0.939'

  - id: lpips_random_trunk
    what: LPIPS runs on a randomly initialised AlexNet trunk when the ImageNet weights are absent.
    paper: Tokenizer loss MSE + 0.2·LPIPS (eq:tok), LPIPS with its pretrained network.
    ours: >-
      torchvision's ImageNet weights cannot be downloaded offline: `auto` uses them when present in
      the torch hub cache, otherwise a fixed-seed random trunk with a warning, recorded as
      `lpips_backbone` in every tokenizer result. The committed small results used the random trunk
      (docs/tokenizer.md "LPIPS offline").
    switch: tokenizer.lpips_backbone
    evidence:
      - file: docs/tokenizer.md
        note: 'no pretrained-vs-random A/B (no weights here); with the random trunk, patch_aligned at 1,000 steps: + LPIPS 0.2 37.57 dB / 0.943 vs 39.01 / 0.948 without (the random-trunk LPIPS costs ~1.4 dB)'

  # ------------------------------------------------------------------ dynamics objective
  - id: bootstrap_frac
    what: The share of shortcut frames trained by the bootstrap term is set directly (0.25 at small).
    paper: >-
      d ~ 1/U({1, 2, 4, …, K_max}) (sec:background "Shortcut models"), so only 1/(log2 K_max + 1) =
      1/7 of frames get the flow term (d = d_min), the only term that carries the data.
    ours: >-
      β = `objective.bootstrap_frac`: d = d_min with probability 1 − β, else k ~ U{1, 2, …, K_max/2};
      null = the paper's draw (the config default). Small uses 0.25 (Frans et al.'s shortcut-models
      recipe) with lr 1e-3 and batch 8, because the paper's draw learned too slowly in 20 CPU minutes;
      the 120-s cascade and nfe results in results/ were measured with null, lr 3e-4 and batch 16
      (docs/dynamics.md, docs/cascade.md).
    switch: objective.bootstrap_frac
    evidence:
      - file: docs/dynamics.md
        note: '20-minute runs: lr 3e-4, batch 16, the paper''s draw — latent rollout MSE 0.69 (> an unrelated frame''s 0.53); lr 1e-3, batch 8 — 14.84 / 18.45 dB model / copy (16 windows); + bootstrap_frac 0.25 — 18.96 / 19.82 dB (128 windows, 1,782 steps)'
      - file: docs/LOG.md
        note: 'static-video copy test: shortcut forcing x-prediction MSE 0.17 at τ = 0 after 300 steps vs diffusion forcing 0.04 after 150 (variance 0.33)'

  - id: tau_grid
    what: The shortcut draw's τ grid is read as {0, d, …, 1 − d}.
    paper: Writes τ ~ U({0, 1/d, …, 1 − 1/d}) (sec:background "Shortcut models"), a typo for d's grid.
    ours: >-
      τ is uniform on the grid reached by the step d (DESIGN §6); tested over 200k draws
      (docs/dynamics.md).
    switch: null

  - id: context_skip
    what: Optional dynamics output as a residual on the least-squares estimate from the current and previous noised frames.
    paper: Not in the paper; the network predicts ẑ1 directly (eq:dyn).
    ours: >-
      x-prediction only: ẑ_t = net + w_cur ⊙ z̃_t + w_prev ⊙ z̃_{t−1}, gains from the latents' second
      moments measured on the first 8 training batches, so an untrained model is the best linear copy
      of the last frame. Off in every profile; used by `make dynamics-vs-copy` (docs/dynamics.md).
    switch: dynamics.context_skip
    evidence:
      - file: results/dynamics/small/mean/rollouts.md
        note: 'without the skip, mean prediction, 1,782 steps in 20 min: +0.04 dB over copy-last-frame [−0.65, +0.57], 92/128 windows'
      - file: results/dynamics/small/context_skip/rollouts.md
        note: 'with the skip, same protocol, 1,920 steps: +0.18 dB [−0.51, +0.71], 88/128 windows'
      - file: results/dynamics/small/context_skip_seed1/rollouts.md
        note: 'with the skip, seed 1, 1,874 steps: +0.09 dB [−0.65, +0.66], 96/128 windows'

  - id: df_recipe_vs_copy
    what: The model that beats copy-last-frame is trained by diffusion forcing, not shortcut forcing.
    paper: The dynamics model is trained by shortcut forcing (sec:dynamics, eq:dyn).
    ours: >-
      `make dynamics-vs-copy` sets `objective.shortcut=false` (with the context skip, compile, 2
      threads): without the teacher passes a step is cheaper, so 20 minutes give more steps. The small
      profile itself keeps shortcut forcing; the cascade's first rows and nfe.yaml's diffusion-forcing
      line are the paper's own baselines, not departures (docs/dynamics.md).
    switch: objective.shortcut
    evidence:
      - file: results/dynamics/small/context_skip_df_compile_seed0/rollouts.md
        note: 'diffusion forcing + skip, compiled, mean prediction, 6,633 steps: +1.03 dB [+0.35, +1.58], 104/128 windows, beats copy (seeds 1–3 in the sibling folders: +1.17, +0.93, +0.82, all beat copy)'
      - file: results/dynamics/small/context_skip_compile/rollouts.md
        note: 'shortcut forcing + skip, compiled, same protocol, 3,180 steps: +0.27 dB [−0.40, +0.78], 96/128 windows, does not beat copy'

  - id: spatial_slot_embedding
    what: The dynamics' spatial tokens get a learned per-slot embedding.
    paper: The representations are linearly projected into S_z spatial tokens (sec:dynamics "Architecture").
    ours: >-
      The paper's latents have no grid position and RoPE gives grid-less tokens no spatial rotation,
      so without a slot embedding space attention could not tell the N_z tokens apart
      (docs/dynamics.md).
    switch: null

  - id: spatial_layout_grid
    what: Optional grid-aligned spatial tokens with 2D RoPE in space.
    paper: >-
      The N_b × D_b bottleneck is reshaped to N_z tokens (512 × 16 → 256 × 32, appendix "Minecraft
      VPT").
    ours: >-
      `packed` (the default in every profile) is the paper's flat reshape; `grid` makes token j one
      block of the tokenizer's patch grid (needs a patch-grid latent layout) with 2D RoPE on the block
      grid (docs/dynamics.md).
    switch: dynamics.spatial_layout
    evidence:
      - file: docs/dynamics.md
        note: '20 minutes: grid N_z = 25 holdout loss 0.0153 at 1,975 steps vs packed 0.0198 at 1,782; PSNR gain over copy −1.05 dB [−1.85, −0.41] vs −0.86 [−1.50, −0.31] (128 windows); same failure on moves, so small keeps packed'

  # ------------------------------------------------------------------ sampling and evaluation
  - id: context_signal
    what: Context frames are re-noised to τ_ctx = 0.9 (10% noise).
    paper: >-
      "τ_ctx = 0.1" (sec:dynamics, "At inference time"), which under the paper's own convention
      (τ = 1 clean) would be 90% noise; the stated intent is slight corruption.
    ours: >-
      0.9, snapped to the K_max grid of the discrete τ embedding (58/64 ≈ 0.906). The
      mean-prediction evaluations use 63/64 = 0.984375, the cleanest level training shows; τ = 1
      never occurs in training (docs/dynamics.md).
    switch: sampling.context_signal
    evidence:
      - file: docs/LOG.md
        note: 'context signal 0.75 / 0.9 / 0.97 at evaluation: 18.75 / 18.86 / 18.84 dB — not the lever'
      - file: docs/dynamics.md
        note: 'τ = 1 (clean) context scores −2.9 dB on the holdout'

  - id: mean_prediction
    what: The copy-last-frame check scores the posterior-mean prediction (one pass at τ = 0, d_min), not a sample.
    paper: Each frame is sampled with the shortcut model in K = 4 steps (sec:dynamics).
    ours: >-
      `sampling.mean` (needs `sampling.steps: 1`) returns the flow term's regression target
      E[z_t | context, action], the MSE-optimal continuation that PSNR rewards; blurry where the
      future is uncertain, so not used for FVD, FPS or play (docs/dynamics.md).
    switch: [sampling.mean, sampling.steps]
    evidence:
      - file: results/dynamics/small/rollouts.md
        note: 'the profile model, K = 4 samples: −0.86 dB vs copy [−1.50, −0.31], 63/128 windows'
      - file: results/dynamics/small/mean/rollouts.md
        note: 'same model, mean prediction (context signal 0.984375): +0.04 dB [−0.65, +0.57], 92/128 windows'

  - id: fvd_protocol
    what: FVD at small N, with a small latent-space BC policy choosing the actions.
    paper: >-
      1024 videos of 384 frames generated without context, actions from a fixed behavioural-cloning
      policy, cut into 16-frame chunks and compared to the holdout (sec:modeldesign).
    ours: >-
      Per-profile sizes in `experiments/measure.py` `PROTOCOLS` (small: 32 videos of 2·C = 32 frames
      → 64 chunks, 128 holdout chunks); N and the extractor are reported with every FVD, KVD beside
      it. The shared
      BC policy is an MLP from a generated frame's tokenizer latent (and the action that led to it) to
      the next action, trained once and shared by every row — not the agent's task-conditioned BC,
      which acts from pixels (measure.py docstring).
    switch: null

  - id: cascade_baseline_long_batches
    what: The cascade's baseline rows train on long batches only.
    paper: >-
      The "+ Alternating batch lengths" row cuts the train step from 9.8 to 1.5 s (tab:ablations);
      the baseline's batch length is not stated.
    ours: >-
      The spec's base sets `loader.length_schedule: long` (every batch T2 > C); the row switches to
      `alternating`. Training the baseline on short batches only would make it the cheapest row and
      the claim untestable (docs/cascade.md).
    switch: loader.length_schedule
    evidence:
      - file: results/ablations/small/claims.md
        note: 'alternating lengths cut train-step time: ×0.41 [0.19, 0.87], reproduced (4e12 FLOPs/row, S = 2)'
      - file: results/ablations_long/small/claims.md
        note: 'same claim at 1.6e13 FLOPs/row, S = 3: ×0.32 [0.17, 0.60], reproduced'

  # ------------------------------------------------------------------ agent
  - id: lambda_095
    what: λ = 0.95 for the λ-returns.
    paper: λ-returns with γ = 0.997 (eq:val); λ is not stated.
    ours: DreamerV3's value (docs/agent.md).
    switch: agent.lam

  - id: imagine_horizon
    what: Imagined rollouts of 16 frames at small.
    paper: The imagination horizon is not stated (§3.3 "Reinforcement learning").
    ours: >-
      `imagine.horizon` per profile (smoke 3, small 16, gpu 32, paper 64); DreamerV3 uses 15
      (dreamer4/config.py).
    switch: imagine.horizon

  - id: mtp_indexing
    what: MTP distances are n = 1…L for the policy and n = 0…L−1 for the reward (L terms each).
    paper: Both sums of eq:bcrm run over n = 0…L (L + 1 terms).
    ours: >-
      In the recorded layout action[t] led to frame t, so the action to take after seeing frame t is
      action[t + 1] (the paper's n = 0); L = `agent.mtp` = 8 output layers per head (docs/agent.md).
    switch: null

  - id: value_indexing
    what: eq:val is read in DreamerV3's indexing.
    paper: R_t = r_t + γ c_t ((1 − λ) v_t + λ R_{t+1}) (eq:val), which literally bootstraps a state from its own value.
    ours: >-
      R_t = r_{t+1} + γ c_{t+1} ((1 − λ) v_{t+1} + λ R_{t+1}), R_H = v_H: the reward of entering
      s_{t+1} (docs/agent.md).
    switch: null

  - id: continuation_head
    what: c_t of the λ-returns comes from a learned continuation head, trained on recorded deaths.
    paper: >-
      c_t indicates non-terminal states in the λ-returns (eq:val); how it is obtained is not stated
      (Minecraft episodes rarely end).
    ours: >-
      A DreamerV3-style Bernoulli head on the agent tokens predicts "the episode continues at frame t"
      (distance 0), trained in Phase 2 on Crafter's deaths (done with discount 0); in imagination c_t is its
      probability until the first predicted end (P < ½), where c = 0 and the later states leave the
      policy and value losses. Off (c_t ≡ 1) by default in the config; on in ablations/diamond.yaml (v2 on),
      justified by eq:val itself (Crafter episodes do end, at death); the A/B row Dreamer 4 (c_t = 1) tests
      whether it helps. Calibration of its termination rate is reported with every run (docs/agent.md).
    switch: [agent.continuation, agent.continuation_scale]

  - id: weaker_player_episodes
    what: The continuation head also learns from a labelled extra source of weaker players' episodes.
    paper: The offline agents learn from the VPT contractor dataset only (sec:control "Offline setting").
    ours: >-
      Deaths are scarce in the contractor's data (small: 16 of 57 train episodes, 1 of 7 holdout), so
      `agent.extra_source: random` records uniform-random play (it dies after ~170 steps) into its own
      dataset folder on unseen-by-evaluation world seeds and appends `agent.extra_items` of its windows to
      every Phase 2 batch; only the continuation loss sees them (not BC, reward or dynamics; tested). Still
      offline: no evaluation-world interaction. Termination counts with Clopper–Pearson intervals are
      reported per source (docs/agent.md). `agent.extra_end_frac` (default 0.5 since sitting 12) draws that
      share of those windows as episode endings, importance-weighted, so the head sees deaths often enough
      to learn them (the extra source's teacher-forced termination rate, WM+BC seeds 0 / 1 / 2: ×0.078 /
      ×0.0023 / ×0.012 before, ×0.98 / ×1.0 / ×0.98 with it).
    switch: [agent.extra_source, agent.extra_episodes, agent.extra_length, agent.extra_items, agent.extra_end_frac]

  - id: reward_uniform_items
    what: The reward head learns on the uniform half of the Phase 2 mixture only.
    paper: >-
      The 50% uniform / 50% task-relevant mixture serves behaviour cloning, reward modelling and RL; only
      the BC loss is restricted to the relevant part and the dynamics loss to the uniform part (§4.1
      "Data mixture").
    ours: >-
      `agent.reward_items: uniform` (default since sitting 12): a relevant window is drawn around one of its
      task's events, so the mixture teaches the head about ×8 the data's reward rate at small; our small
      heads learn that rate rather than where rewards happen. WM+BC seed 0 (docs/agent.md): imagined reward
      ×6.0 of the data's with the mixture, ×0.37 on the uniform half; Dreamer 4's imagined reward in RL
      0.19 → 0.006 per step (data 0.004). The paper's mixture (`all`) was the A/B row of
      ablations/diamond.yaml up to spec v4; BC from scratch (relevant items only) keeps `all`. Spec v3, S = 3: Dreamer 4's
      imagined reward ×0.50 / ×2.0 / ×0.75 of the data's (the mixture's row: 0.20–0.35 per step, ×50–90);
      success uniform / mixture ×0.90 [0.73, 1.11] (inconclusive). Spec v4 (256 calibration windows, 37
      recorded rewards), S = 3: the uniform half under-predicts teacher-forced (×0.24 / ×0.63 / ×0.33), the
      mixture over-predicts (×1.47 / ×2.84 / ×3.06); Dreamer 4 imagined ×0.31 / ×1.09 / ×0.35 (mixture ×3.7–5.9).
      The importance-weighted mixture (`reward_weighted_items`) is the calibrated one teacher-forced.
    switch: [agent.reward_items]

  - id: reward_weighted_items
    what: >-
      An A/B of the reward head's data: the paper's whole mixture, each item's loss weighted by
      p_uniform / p_mixture of its window and task.
    paper: >-
      Reward modelling on the 50% uniform / 50% task-relevant mixture, unweighted (§4.1 "Data mixture").
    ours: >-
      `agent.reward_items: weighted` (rows wm_bc_weighted / dreamer4_weighted of ablations/diamond.yaml up to
      spec v4, not the default): the relevant sampler's probability of each (window, task) is known in closed form
      (`SequenceLoader.mixture_weight`, tested against the sampler's law and against the uniform sampler's
      event rate), so the weighted loss has the uniform half's expectation — the data's reward rate —
      while the head sees every relevant item's event. Spec v4, S = 3 (docs/agent.md, session 17): teacher-
      forced reward ×1.18 / ×1.82 / ×1.19 of the data's (uniform half ×0.24 / ×0.63 / ×0.33, mixture ×1.47 /
      ×2.84 / ×3.06), but Dreamer 4's imagined reward ×3.47 / ×4.64 / ×1.78 (uniform ×0.31 / ×1.09 / ×0.35):
      RL exploits the head off the data; success weighted / uniform ×1.08 [0.91, 1.29] (inconclusive). Not
      the default.
    switch: [agent.reward_items]

  - id: value_warmup
    what: Before imagination training updates the policy, the value head alone is fit by TD on the BC prior's rollouts.
    paper: >-
      "We initialize a value head and a frozen copy of the policy head" and train both on imagined
      trajectories from the first update (§3.3 "Reinforcement learning").
    ours: >-
      `imagine.value_warmup: 500` TD steps of the value head (its own Adam) on `imagine.value_warmup_rollouts: 4`
      batches of rollouts imagined with the BC policy, before the first PMPO update. A value head at 0 needs
      ~1/(1 − γλ) TD sweeps to reach returns that bootstrap from it (γ = 0.997); until then R^λ > v almost
      everywhere, so PMPO's advantage signs are "positive" whatever the action: 92% positive in Dreamer 4
      seed 0 at small without it, 60% with it (the warm-up itself: 100% → 39%; docs/agent.md, sitting 12).
      Spec v3, S = 3: 0.60 / 0.62 / 0.49.
    switch: [imagine.value_warmup, imagine.value_warmup_rollouts]

  - id: health_reward
    what: Optionally, the reward head also learns Crafter's health term (reward per health point gained or lost).
    paper: >-
      The reward is the sparse task reward: 1 when the prompted task's event fires (§4.1 "Offline diamond
      challenge"); nothing rewards staying alive.
    ours: >-
      `agent.health_reward` (0 by default: the paper's reward) adds that many reward units per health point
      gained or lost on entering a frame (the recorded `health` inventory), so imagined returns see damage
      before a death; Crafter's own reward uses 0.1. The learned agents die of creatures' hits (90–96% of
      deaths, ≈ 80% after nightfall: results/diamond/small/deaths.md), which the task reward never sees and
      the continuation head only sees at the last hit. Probe at 0.1, seeds 0–1 (docs/agent.md, session 13):
      Dreamer 4's episodes 184 / 182 → 177 / 173 steps, deaths still 91–97% creatures — no gain, so the
      default stays 0.
    switch: [agent.health_reward]

  - id: diamond_protocol
    what: The diamond evaluation plays fewer, shorter episodes, timed in env steps.
    paper: >-
      Success over 1000 episodes of 60 minutes from an empty inventory in random worlds; timings in
      minutes (sec:control, fig:rl, tab:rl_timing).
    ours: >-
      `diamond.episodes` × `diamond.steps` Crafter steps in unseen world seeds (small: 16 × 500, and
      64 episodes for the committed tables via ablations/diamond.yaml; paper profile 1000 × 10000);
      steps-to-milestone in env steps; planks, stick and iron ingot are n/a (docs/agent.md).
    switch: [diamond.episodes, diamond.steps]

  - id: actgen_context
    what: Action-generalization generations get C − 1 = 15 context frames at small, not 320.
    paper: PSNR and SSIM of 16-step generations given 320 frames of context (sec:actgen).
    ours: >-
      `protocol.context` in ablations/actgen.yaml (a spec field, not a config key): null = the
      dynamics context C − 1, the most the model can attend to (docs/actgen.md).
    switch: null
