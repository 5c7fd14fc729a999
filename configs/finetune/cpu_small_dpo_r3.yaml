# A third DPO round: cpu_small_dpo_r2.yaml's recipe on its result, with the next 2,000 contexts of the committed
# set (demos/v1 rows 18,000-19,999) and pairs drawn by the round-two planner (8 Euler steps). Run r2 first.
#   raft-gym prefs --config configs/finetune/cpu_small_dpo_r3.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo_r3.yaml
extends: cpu_small_dpo_r2.yaml
base: runs/finetune/cpu_small_dpo_r2/last.pt
run_dir: runs/finetune/cpu_small_dpo_r3
problems:
  offset: 18000
prefs:
  dir: runs/prefs/cpu_small_dpo_r3
