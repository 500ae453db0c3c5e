# Offline diamond challenge (paper §4.1; appendix tab:rl_success, tab:rl_timing; fig:rl, fig:rlabl).
#
# Declarative: rows name the agents and how each is trained; `dreamer4/experiments/diamond.py`
# trains what is missing (dataset, tokenizer, world model, Phase 2 / Phase 3 runs), plays every
# row on the same unseen worlds from pixels only, and writes results/diamond/<profile>/.
# Overrides are dotted config keys applied on top of --profile: `base` for every row, then
# `profiles.<profile>`, then the `from` row's overrides, then the row's own, then the command line's
# (rows are not cumulative).
# Row ids name the result files (results/diamond/<profile>/<id>.json) and the claims' rows.
# Bump `version` whenever the protocol changes (result files record it).
version: 1
experiment: diamond
description: >-
  Offline diamond challenge on Crafter: behavioural cloning from scratch and on the world model, with
  and without task input, and imagination training (Dreamer 4), from pixels on unseen worlds.
base: {}
# Per-profile additions to `base` (evaluation settings; the trained agents do not read them).
# small: the profile's 16 episodes are its quick default; the committed tables use 64.
profiles:
  small: {diamond.episodes: 64}
rows:
  - id: random
    name: Random
    kind: random            # uniform random actions: the floor
  - id: contractor
    name: Contractor
    kind: contractor        # the scripted demonstrator that recorded the dataset (plans over world state)
  - id: bc_notask
    name: BC (notask)
    kind: agent             # Phase 2 only; BC from scratch trains on the relevant sequences only
    paper: BC (notask)
    overrides: {agent.world_model: false, agent.task_input: none, agent.relevant_frac: 1.0}
  - id: bc
    name: BC
    kind: agent
    paper: BC
    overrides: {agent.world_model: false, agent.relevant_frac: 1.0}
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
# Claims of §4.1 checked on our numbers. `success`: mean over episodes of the fraction of the listed
# milestones reached; `speed`: mean steps-to-milestone on the listed milestones both rows reach in at
# least diamond.min_success of their episodes. Verdict from z = difference / standard error:
# z > 2 reproduced, z < -2 contradicted, else inconclusive.
claims:
  - name: WM+BC > BC on later milestones
    kind: success
    better: wm_bc
    worse: bc
    milestones: [cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
  - name: WM+BC (notask) > BC (notask) on later milestones
    kind: success
    better: wm_bc_notask
    worse: bc_notask
    milestones: [cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
  - name: Dreamer 4 > WM+BC in success
    kind: success
    better: dreamer4
    worse: wm_bc
    milestones: [log, crafting_table, wooden_pickaxe, cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
  - name: Dreamer 4 faster than WM+BC
    kind: speed
    better: dreamer4
    worse: wm_bc
    milestones: [log, crafting_table, wooden_pickaxe, cobblestone, stone_pickaxe, iron_ore, furnace, iron_pickaxe, diamond]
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
