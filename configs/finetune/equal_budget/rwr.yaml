# Equal-budget comparison, rwr arm: every arm spends the same 16,384 env reward evaluations and 512 gradient steps
# on the same 2,048 training contexts, and draws candidates the same way (8 deterministic-sampler samples toward the
# demo's goal configuration per problem; DPO spends its evaluations building its pairs from them). Only budget /
# problems / prefs / batch_size / group_size / run_dir differ from ../rwr.yaml, identically in the three files.
#   raft-gym prefs --config configs/finetune/equal_budget/dpo.yaml      # once, for the dpo arm
#   raft-gym finetune --config configs/finetune/equal_budget/rwr.yaml
extends: ../rwr.yaml
run_dir: runs/finetune/equal_budget/rwr
budget:
  reward_evals: 16384
  grad_steps: 512
problems:
  stride: 1
  offset: 0
  limit: 2048
prefs:
  dir: runs/prefs/equal_budget
  source: demo_goal
  samples: 8
  margin: 0.01
batch_size: 16
group_size: 8
