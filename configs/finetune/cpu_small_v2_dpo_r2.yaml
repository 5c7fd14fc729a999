# cpu_small_dpo_r2.yaml's second DPO round on cpu_small_v2_dpo_planner.yaml's result (pretrained on the first
# 16,000 demos of demos/v1, so these contexts, rows 16,000-17,999, are new to it and its L_FM is on its own data).
#   raft-gym prefs --config configs/finetune/cpu_small_v2_dpo_r2.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_v2_dpo_r2.yaml
extends: cpu_small_dpo_r2.yaml
base: runs/finetune/cpu_small_v2_dpo_planner/last.pt
run_dir: runs/finetune/cpu_small_v2_dpo_r2
prefs:
  dir: runs/prefs/cpu_small_v2_dpo_r2
