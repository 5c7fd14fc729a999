# cpu_small_v2_dpo.yaml with the pairs' candidates drawn by the 8-step flow chain (num_steps: 8) instead of the
# paper's 2: the chain the planner is deployed with if validation picks 8 Euler steps (the data-scaling study's
# test-time table: K x 5 53.3 -> 63.8 % from 2 to 8 steps). L_DPO and L_FM themselves do not depend on the steps.
#   raft-gym prefs --config configs/finetune/cpu_small_v2_dpo_e8.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_v2_dpo_e8.yaml
extends: cpu_small_v2_dpo.yaml
run_dir: runs/finetune/cpu_small_v2_dpo_e8
num_steps: 8
prefs:
  dir: runs/prefs/cpu_small_v2_e8
