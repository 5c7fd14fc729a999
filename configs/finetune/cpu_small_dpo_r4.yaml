# A fourth DPO round: cpu_small_dpo_r2.yaml's recipe on round three's result, with the next 2,000 contexts of the committed
# set (demos/v1 rows 20,000-21,999) and pairs drawn by the round-three planner (8 Euler steps). Run r2 and r3 first.
#   raft-gym prefs --config configs/finetune/cpu_small_dpo_r4.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo_r4.yaml
extends: cpu_small_dpo_r2.yaml
base: runs/finetune/cpu_small_dpo_r3/last.pt
run_dir: runs/finetune/cpu_small_dpo_r4
problems:
  offset: 20000
prefs:
  dir: runs/prefs/cpu_small_dpo_r4
