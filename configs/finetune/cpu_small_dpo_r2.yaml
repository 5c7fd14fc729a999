# A second round of cpu_small_dpo.yaml's DPO, on the bundled cpu_small_dpo.pt itself (base and frozen reference):
# fresh pairs from the fine-tuned planner's own K IK goals x 5 candidates, drawn by the 8-step flow chain it is
# deployed with, on 2,000 contexts of the committed set (demos/v1 rows 16,000-17,999; round one saw
# data/pretrain_v2), rule reward, beta 100, batch 16, lr 5e-5, 2 epochs (4x round one's pairs, so about round one's
# number of gradient steps).
#   raft-gym prefs --config configs/finetune/cpu_small_dpo_r2.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo_r2.yaml
extends: cpu_small_dpo.yaml
base: agents/checkpoints/cpu_small_dpo.pt
data: [demos/v1]
run_dir: runs/finetune/cpu_small_dpo_r2
num_steps: 8
problems:
  stride: 1
  offset: 16000
  limit: 2000
prefs:
  dir: runs/prefs/cpu_small_dpo_r2
epochs: 2
