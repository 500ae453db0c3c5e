# VPT (real Minecraft) overlay for the paper profile: `--profile paper --config dreamer4/profiles/vpt_paper.yaml`
# (docs/vpt.md). paper.yaml already holds the paper's Minecraft geometry, so this file only adds
# the data side: native 360×640 frames (zero-padded to 384×640, patch 16 → 960 tokens),
# N_b×D_b = 512×16 → N_z = 256 tokens × 32 channels, context C = 192, T1/T2 = 64/256 (all from
# paper.yaml; `dreamer4.data.vpt_frames.PAPER_LAYOUT` and tests/test_vpt.py check them).
data_dir: data/vpt/{profile}  # = the import's default --out
runs_dir: runs/vpt/{profile}
vpt: {height: 360, width: 640}  # native: no resizing
dynamics: {action_space: keyboard_mouse}  # 23 binary keys + 121-class foveated mouse
