# A fifth DPO round with four pairs a context: cpu_small_dpo_r4_p4.yaml's recipe on its own result, with the next
# 2,000 contexts of the committed set (demos/v1 rows 22,000-23,999) and pairs drawn by round four's planner (8 Euler
# steps). Run cpu_small_dpo_r4_p4.yaml first.
#   raft-gym prefs --config configs/finetune/cpu_small_dpo_r5_p4.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo_r5_p4.yaml
extends: cpu_small_dpo_r4_p4.yaml
base: runs/finetune/cpu_small_dpo_r4_p4/last.pt
run_dir: runs/finetune/cpu_small_dpo_r5_p4
problems:
  offset: 22000
prefs:
  dir: runs/prefs/cpu_small_dpo_r5_p4
