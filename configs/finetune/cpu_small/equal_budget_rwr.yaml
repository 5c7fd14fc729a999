# DPO / RWR / PPO of the bundled cpu_small checkpoint at one equal budget sized for the 2-core CPU (ours):
# 4,096 privileged reward evaluations (DPO: its pairs from 512 training contexts x 8 demo-goal samples; RWR / PPO:
# 32 online iterations of 16 problems x 8 samples) and 128 gradient steps, lr 5e-5 as cpu_small_dpo.yaml.
#   raft-gym prefs --config configs/finetune/cpu_small/equal_budget_dpo.yaml      # DPO's pairs (once)
#   raft-gym finetune --config configs/finetune/cpu_small/equal_budget_rwr.yaml
extends: ../equal_budget/rwr.yaml
base: agents/checkpoints/cpu_small.pt
data: [data/pretrain_v1]
run_dir: runs/finetune/cpu_small/equal_budget/rwr
budget:
  reward_evals: 4096
  grad_steps: 128
problems:
  limit: 512
prefs:
  dir: runs/prefs/cpu_small_equal_budget
lr: 5.0e-5
monitor:
  every: 32
num_threads: 1
device: cpu
