# cpu_small_dpo.yaml's recipe (the one behind the bundled cpu_small_dpo.pt: pairs from the planner's own K IK
# goals x 5 candidates, beta 100, 8 epochs of batch 16, lr 5e-5, rule reward) on the cpu_small_v2 pretraining:
# 500 contexts, every 2nd of the first 1,000 rows of demos/v1 (all in its training shards), as cpu_small_dpo.yaml
# took every 2nd of its 997 demos.
#   raft-gym prefs --config configs/finetune/cpu_small_v2_dpo_planner.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_v2_dpo_planner.yaml
extends: cpu_small_dpo.yaml
base: runs/pretrain/cpu_small_v2/last.pt
data: [demos/v1]
run_dir: runs/finetune/cpu_small_v2_dpo_planner
problems:
  stride: 2
  limit: 500
prefs:
  dir: runs/prefs/cpu_small_v2_planner
