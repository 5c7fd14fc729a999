# Best-of-group supervised fine-tuning (examples/custom_method/best_of_group.py) as a fourth arm of the cpu_small
# equal-budget comparison: the same checkpoint, problems, rollout sizes, budget (4,096 reward evaluations, 128
# gradient steps), learning rate and monitor as configs/finetune/cpu_small/equal_budget_rwr.yaml.
#   raft-gym finetune --config examples/custom_method/best_of_group.yaml
#   raft-gym evaluate --checkpoint runs/finetune/cpu_small/equal_budget/best_of_group/last.pt --split mini
extends: ../../configs/finetune/cpu_small/equal_budget_rwr.yaml
plugins: [examples/custom_method/best_of_group.py]     # imported first: it registers the method
method: best_of_group
run_dir: runs/finetune/cpu_small/equal_budget/best_of_group
best_of_group:
  min_reward: 0.0                   # m: keep a group's best plan only when it is collision-free
  num_mc: 1
