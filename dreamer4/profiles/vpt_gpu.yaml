# VPT (real Minecraft) overlay for the gpu profile: `--profile gpu --config dreamer4/profiles/vpt_gpu.yaml`
# on `data import-vpt` and every training command (docs/vpt.md). Frames are stored downscaled to
# 144×256 (exact 16:9, INTER_AREA) and tokenized as 9×16 = 144 patches of 16×16; the bottleneck
# (N_b×D_b = 64×16) and the dynamics (N_z = 64 × 16 channels) stay the gpu profile's.
# `dreamer4.config.validate` checks that vpt.height×width is the tokenizer's frame.
data_dir: data/vpt/{profile}  # = the import's default --out
runs_dir: runs/vpt/{profile}  # apart from the Crafter runs of the same profile
vpt: {height: 144, width: 256}
tokenizer: {image_size: 256, image_height: 144, patch: 16}
# The paper's Minecraft actions: 23 binary keys + a 121-class foveated mouse (`dreamer4.actions`);
# the loader serves them as {keys, mouse} from the imported episodes. loader.tasks stays None:
# task ids are then the 20 VPT tasks (tab:mc_tasks), the dataset's event columns.
dynamics: {action_space: keyboard_mouse}
