# Offline diamond challenge (paper §4.1; appendix tab:rl_success, tab:rl_timing; fig:rl, fig:rlabl).
#
# Declarative: rows name the agents and how each is trained; `dreamer4/experiments/diamond.py`
# trains what is missing (dataset, tokenizer, world model, Phase 2 / Phase 3 runs at every training
# seed), plays every row on the same unseen worlds from pixels only, and writes
# results/diamond/<profile>/ (one file per row and seed, the row over its seeds, tables, claims).
# Overrides are dotted config keys applied on top of --profile: `base` for every row, then
# `profiles.<profile>`, then the `from` row's overrides, then the row's own, then
# `training.<profile>.<phase>` (learned rows), then the command line's (rows are not cumulative).
# Row ids name the result files (results/diamond/<profile>/<id>/seed<S>.json, <id>.json) and the claims' rows.
# Bump `version` whenever the protocol changes (result files record it).
# v2 (issue 20): the paper's data mixture for the reward head, the continuation head, training seeds,
#   calibration and Crafter-score reports, verdicts from intervals over seeds. The evaluation protocol
#   (episodes, steps, prompt ladder, world seeds) is v1's.
# v3 (sitting 12): the reward head on the uniform half (`agent.reward_items: uniform`; the paper's
#   mixture is the A/B row) and half of the weaker-player windows at an episode's end
#   (`agent.extra_end_frac: 0.5`), both from probes that moved the heads' calibration to within ×2.
# v4 (sitting 16): calibration on 256 holdout windows (`diamond.calibration_windows`, was 64: 5 recorded
#   rewards, too few to decide the ×2 goal); training and the played episodes are v3's.
#   Sitting 17 added the A/B rows wm_bc_weighted / dreamer4_weighted and their claim (before they ran);
#   the other rows and the protocol are unchanged, so the version stays.
# v5 (sitting 19): Phase 2 trains 3,200 steps at small (was 800: the sitting-18 probes lifted BC's Crafter
#   score ×2.1–2.5 at 3,200, and at 800 every "later milestone" was 0% in every row, so the WM+BC > BC
#   claims could not be decided at any S); the world-model rows start from golden model v3. The reward-data
#   A/B rows (the paper's mixture, the weighted mixture) and their claims are dropped: decided at v4, S = 3
#   (docs/agent.md, session 17: play does not separate them; the weighted head is the calibrated one
#   teacher-forced), and without them one seed of every row fits ≈ 90 min on the two cores. The evaluation
#   protocol is v1's.
version: 5
experiment: diamond
description: >-
  Offline diamond challenge on Crafter: behavioural cloning from scratch and on the world model, with
  and without task input, and imagination training (Dreamer 4), from pixels on unseen worlds.
# Every row. reward_items uniform: the reward head on the uniform half of the paper's 50/50 mixture (a
# departure, docs/departures.md `reward_uniform_items`: the relevant half, one task event per window,
# taught the head ×8 the data's reward rate and imagination ×6); the mixture itself was the A/B row up to v4.
# continuation: the continuation head for c_t of eq:val (a departure, docs/departures.md
# `continuation_head`), with the weaker-player episodes that give it deaths to learn from (the
# contractor's data has 16 deaths in 57 train episodes at small), half of their windows at an episode's
# end. Both are also the config's defaults (since sitting 12), stated here so the rows do not move with them.
base: {agent.reward_items: uniform, agent.continuation: true, agent.extra_source: random, agent.extra_end_frac: 0.5}
# Per-profile additions to `base`. small: the profile's 16 episodes are its quick default; the committed
# tables use 64. The world-model rows start from the shipped golden small model (checkpoints/small,
# issue 20 "On the best world model"); every result records the model it used (`world_model`). One
# thread per process (results are bitwise per thread count), so two `--rows` groups share the two cores.
profiles:
  small: {diamond.episodes: 64, diamond.world_model: golden, train.threads: 1}
# Training budgets per profile and phase (steps, fixed before the run: results depend on config, seed
# and code only). small: one seed of every row ≈ 90 min as two one-thread processes (docs/agent.md "Time").
# smoke: a few short weaker-player episodes (random play dies after ~170 steps).
training:
  smoke:
    agent: {agent.extra_episodes: 4, agent.extra_length: 400}
  small:
    agent: {train.steps: 3200}
    imagine: {train.steps: 300}
# Training seeds of every learned row (seed = loader.seed = S); reference rows are played once.
seeds: [0, 1, 2]
rows:
  - id: random
    name: Random
    kind: random            # uniform random actions: the floor
  - id: contractor
    name: Contractor
    kind: contractor        # the scripted demonstrator that recorded the dataset (plans over world state)
  - id: bc_notask
    name: BC (notask)
    kind: agent             # Phase 2 only; BC from scratch trains on the relevant sequences only (so its
                            # reward head sees them all), and has no continuation head (it never imagines)
    paper: BC (notask)
    overrides: {agent.world_model: false, agent.task_input: none, agent.relevant_frac: 1.0, agent.continuation: false,
                agent.extra_source: none, agent.reward_items: all}
  - id: bc
    name: BC
    kind: agent
    paper: BC
    overrides: {agent.world_model: false, agent.relevant_frac: 1.0, agent.continuation: false, agent.extra_source: none,
                agent.reward_items: all}
  - id: wm_bc_notask
    name: WM+BC (notask)
    kind: agent             # the pretrained world model finetuned with BC + reward + dynamics losses
    paper: WM+BC (notask)
    overrides: {agent.task_input: none}
  - id: wm_bc
    name: WM+BC
    kind: agent
    paper: WM+BC
  - id: dreamer4
    name: Dreamer 4
    kind: imagine           # Phase 3 (imagination RL) from the `from` row's Phase 2 checkpoint
    paper: Dreamer 4
    from: wm_bc
  # A/B row of our choices (not a paper column): c_t ≡ 1 in imagination (the Phase 2 run is wm_bc's,
  # its continuation head unused).
  - id: dreamer4_nocont
    name: Dreamer 4 (c_t = 1)
    kind: imagine
    from: wm_bc
    overrides: {agent.continuation: false, agent.extra_source: none}
# Claims of §4.1 checked on our numbers, decided by dreamer4/report/claims.py from per-seed values: the
# ratio better / worse with its 95% interval over the training seeds (paired t on logs when the rows
# correlate, else Welch); `expect` and `tolerance` are the rule, fixed before the run. Per-seed values:
# success — mean over episodes of the fraction of the listed milestones reached; speed — mean
# steps-to-milestone over the listed milestones both rows reach (≥ diamond.min_success) at every seed;
# survival — mean episode length; crafter — the Crafter score over the 22 achievements.
claims:
  - id: wm_bc_later
    name: WM+BC > BC on later milestones
    kind: success
    better: wm_bc
    worse: bc
    milestones: [cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
    expect: increase
    tolerance: 0.0
  - id: wm_bc_notask_later
    name: WM+BC (notask) > BC (notask) on later milestones
    kind: success
    better: wm_bc_notask
    worse: bc_notask
    milestones: [cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
    expect: increase
    tolerance: 0.0
  - id: dreamer4_success
    name: Dreamer 4 > WM+BC in success
    kind: success
    better: dreamer4
    worse: wm_bc
    milestones: [log, crafting_table, wooden_pickaxe, cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
    expect: increase
    tolerance: 0.0
  - id: dreamer4_speed
    name: Dreamer 4 faster than WM+BC
    kind: speed
    better: dreamer4
    worse: wm_bc
    milestones: [log, crafting_table, wooden_pickaxe, cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
    expect: decrease
    tolerance: 0.0
  # The issue's goals and our A/Bs (not claims of the paper).
  - id: crafter_score
    name: "Goal: Dreamer 4 above BC in Crafter score"
    kind: crafter
    better: dreamer4
    worse: bc
    expect: increase
    tolerance: 0.0
  - id: continuation_survival
    name: "A/B: the continuation head makes Dreamer 4 survive longer"
    kind: survival
    better: dreamer4
    worse: dreamer4_nocont
    expect: increase
    tolerance: 0.0
# Crafter's own scoreboard (reference only; a different protocol: 1M online env steps, success rates over
# all training episodes): Hafner 2021 (random, DreamerV2, human experts), Hafner et al. 2023 (DreamerV3).
scoreboard:
  protocol: Crafter benchmark, 1M online environment steps (agents learn by playing; ours learn offline from a fixed dataset)
  scores: {Random: 1.6, DreamerV2: 10.0, DreamerV3: 14.5, Human experts: 50.5}
# The paper's numbers (Minecraft, 1000 episodes of 60 minutes), shown beside ours as references only.
# Rows keyed by milestone (envs.tasks.MILESTONES) in each table's own order; null = "---".
paper:
  columns: [VPT (pretrained), VPT (finetuned), BC (notask), WM+BC (notask), BC, VLA (Gemma 3), WM+BC, Dreamer 4]
  success:  # percent of episodes (tab:rl_success)
    log:            [81.9, 84.3, 71.4, 92.6, 97.3, 98.5, 99.6, 99.1]
    planks:         [30.6, 65.3, 68.6, 91.6, 95.7, 98.3, 99.6, 98.9]
    crafting_table: [1.7, 4.7, 63.8, 90.6, 93.5, 97.2, 99.1, 98.5]
    stick:          [30.3, 52.6, 62.4, 90.1, 95.0, 97.7, 98.9, 98.7]
    wooden_pickaxe: [0.0, 0.0, 33.8, 77.3, 86.5, 94.1, 97.3, 96.6]
    cobblestone:    [4.8, 6.9, 32.0, 77.4, 83.9, 91.6, 97.2, 95.9]
    stone_pickaxe:  [0.0, 0.0, 8.8, 38.4, 53.8, 76.7, 89.4, 90.1]
    iron_ore:       [0.1, 0.1, 3.6, 22.0, 26.5, 46.3, 62.9, 66.7]
    furnace:        [0.0, 0.0, 4.0, 28.0, 16.2, 42.4, 51.1, 58.1]
    iron_ingot:     [0.1, 0.1, 0.2, 1.2, 4.3, 22.5, 27.8, 39.5]
    iron_pickaxe:   [0.0, 0.0, 0.0, 0.1, 0.6, 11.2, 16.9, 29.0]
    diamond:        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.7]
  timing:  # minutes to the milestone, over successful episodes (tab:rl_timing)
    log:            [9.1, 6.3, 11.9, 5.4, 1.8, 2.2, 1.2, 0.9]
    planks:         [25.2, 14.2, 12.2, 5.9, 4.3, 3.4, 2.1, 2.0]
    stick:          [32.0, 24.0, 13.3, 6.7, 6.4, 5.0, 3.1, 2.9]
    crafting_table: [41.4, 27.5, 17.1, 8.0, 9.5, 7.2, 4.6, 4.4]
    wooden_pickaxe: [null, null, 18.8, 11.6, 11.4, 9.8, 5.7, 5.0]
    cobblestone:    [null, null, 19.6, 12.7, 13.3, 12.1, 6.7, 5.6]
    stone_pickaxe:  [null, null, 23.5, 15.7, 15.8, 14.5, 8.9, 6.7]
    iron_ore:       [null, null, 28.9, 17.5, 20.9, 23.5, 14.3, 9.9]
    furnace:        [null, null, 29.4, 19.7, 24.5, 24.7, 16.1, 11.0]
    iron_ingot:     [null, null, null, 30.5, 28.8, 30.8, 17.2, 12.4]
    iron_pickaxe:   [null, null, null, null, 29.1, 31.1, 17.0, 13.3]
    diamond:        [null, null, null, null, null, null, null, 20.7]
