version: 4
experiment: diamond
description: 'probe (sitting 18): Phase 2 at 4x the steps (3200), WM+BC compiled'
base:
  agent.reward_items: uniform
  agent.continuation: true
  agent.extra_source: random
  agent.extra_end_frac: 0.5
profiles:
  small:
    diamond.episodes: 64
    diamond.world_model: golden
    train.threads: 1
training:
  smoke:
    agent:
      agent.extra_episodes: 4
      agent.extra_length: 400
  small:
    agent:
      train.steps: 3200
    imagine:
      train.steps: 300
seeds:
- 0
- 1
- 2
rows:
- id: bc
  name: BC
  kind: agent
  paper: BC
  overrides:
    agent.world_model: false
    agent.relevant_frac: 1.0
    agent.continuation: false
    agent.extra_source: none
    agent.reward_items: all
- id: wm_bc
  name: WM+BC
  kind: agent
  paper: WM+BC
  overrides:
    train.compile: true
- id: dreamer4
  name: Dreamer 4
  kind: imagine
  paper: Dreamer 4
  from: wm_bc
claims: []
scoreboard:
  protocol: Crafter benchmark, 1M online environment steps (agents learn by playing;
    ours learn offline from a fixed dataset)
  scores:
    Random: 1.6
    DreamerV2: 10.0
    DreamerV3: 14.5
    Human experts: 50.5
paper:
  columns:
  - VPT (pretrained)
  - VPT (finetuned)
  - BC (notask)
  - WM+BC (notask)
  - BC
  - VLA (Gemma 3)
  - WM+BC
  - Dreamer 4
  success:
    log:
    - 81.9
    - 84.3
    - 71.4
    - 92.6
    - 97.3
    - 98.5
    - 99.6
    - 99.1
    planks:
    - 30.6
    - 65.3
    - 68.6
    - 91.6
    - 95.7
    - 98.3
    - 99.6
    - 98.9
    crafting_table:
    - 1.7
    - 4.7
    - 63.8
    - 90.6
    - 93.5
    - 97.2
    - 99.1
    - 98.5
    stick:
    - 30.3
    - 52.6
    - 62.4
    - 90.1
    - 95.0
    - 97.7
    - 98.9
    - 98.7
    wooden_pickaxe:
    - 0.0
    - 0.0
    - 33.8
    - 77.3
    - 86.5
    - 94.1
    - 97.3
    - 96.6
    cobblestone:
    - 4.8
    - 6.9
    - 32.0
    - 77.4
    - 83.9
    - 91.6
    - 97.2
    - 95.9
    stone_pickaxe:
    - 0.0
    - 0.0
    - 8.8
    - 38.4
    - 53.8
    - 76.7
    - 89.4
    - 90.1
    iron_ore:
    - 0.1
    - 0.1
    - 3.6
    - 22.0
    - 26.5
    - 46.3
    - 62.9
    - 66.7
    furnace:
    - 0.0
    - 0.0
    - 4.0
    - 28.0
    - 16.2
    - 42.4
    - 51.1
    - 58.1
    iron_ingot:
    - 0.1
    - 0.1
    - 0.2
    - 1.2
    - 4.3
    - 22.5
    - 27.8
    - 39.5
    iron_pickaxe:
    - 0.0
    - 0.0
    - 0.0
    - 0.1
    - 0.6
    - 11.2
    - 16.9
    - 29.0
    diamond:
    - 0.0
    - 0.0
    - 0.0
    - 0.0
    - 0.0
    - 0.0
    - 0.0
    - 0.7
  timing:
    log:
    - 9.1
    - 6.3
    - 11.9
    - 5.4
    - 1.8
    - 2.2
    - 1.2
    - 0.9
    planks:
    - 25.2
    - 14.2
    - 12.2
    - 5.9
    - 4.3
    - 3.4
    - 2.1
    - 2.0
    stick:
    - 32.0
    - 24.0
    - 13.3
    - 6.7
    - 6.4
    - 5.0
    - 3.1
    - 2.9
    crafting_table:
    - 41.4
    - 27.5
    - 17.1
    - 8.0
    - 9.5
    - 7.2
    - 4.6
    - 4.4
    wooden_pickaxe:
    - null
    - null
    - 18.8
    - 11.6
    - 11.4
    - 9.8
    - 5.7
    - 5.0
    cobblestone:
    - null
    - null
    - 19.6
    - 12.7
    - 13.3
    - 12.1
    - 6.7
    - 5.6
    stone_pickaxe:
    - null
    - null
    - 23.5
    - 15.7
    - 15.8
    - 14.5
    - 8.9
    - 6.7
    iron_ore:
    - null
    - null
    - 28.9
    - 17.5
    - 20.9
    - 23.5
    - 14.3
    - 9.9
    furnace:
    - null
    - null
    - 29.4
    - 19.7
    - 24.5
    - 24.7
    - 16.1
    - 11.0
    iron_ingot:
    - null
    - null
    - null
    - 30.5
    - 28.8
    - 30.8
    - 17.2
    - 12.4
    iron_pickaxe:
    - null
    - null
    - null
    - null
    - 29.1
    - 31.1
    - 17.0
    - 13.3
    diamond:
    - null
    - null
    - null
    - null
    - null
    - null
    - null
    - 20.7
