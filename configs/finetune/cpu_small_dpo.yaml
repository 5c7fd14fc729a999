# Clearance-aware DPO of the bundled cpu_small checkpoint on this 2-core CPU (its fine-tuned sibling ships as
# agents/checkpoints/cpu_small_dpo.pt). The paper's recipe (dpo.yaml: planner candidates K IK x 5, margin 1 cm,
# beta 100, 4 MC draws, batch 16, L_DPO + L_FM) on the pretraining demos; what differs is sized to the CPU (ours):
# every 2nd training problem as a context instead of the paper's 24k pairs, hence several epochs over the pairs
# and a larger learning rate than the paper's 1e-5 (the small model was pretrained at 5e-4).
#   raft-gym prefs --config configs/finetune/cpu_small_dpo.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo.yaml
extends: dpo.yaml
base: agents/checkpoints/cpu_small.pt
data: [data/pretrain_v1]
run_dir: runs/finetune/cpu_small_dpo
problems:
  stride: 2
prefs:
  dir: runs/prefs/cpu_small
epochs: 8
lr: 5.0e-5
monitor:
  every: 50
num_threads: 1
device: cpu
