# Issue 18 sweep, ppo arm (scripts/finetune_sweep.py; sweep.yaml holds the budgets, seeds and tuning grid): the
# cpu_small equal-budget recipe (../cpu_small/equal_budget_ppo.yaml: batch 16 pairs / problems, 8 demo-goal samples,
# lr 5e-5, L_FM on the expert demos, 1 thread) with MPiNets' whole rule as the reward, on the committed training set
# demos/v1 (issue 16; in a fresh clone, unlike the 997 demos the base was pretrained on). Identical in the three arm
# files apart from the parent. Training contexts = the first 256 even rows (stride 2, offset 0: all in shard 0, so
# the shards committed later change nothing): the odd rows are the validation problems of the tuning step. The
# driver sets budget, prefs.samples / prefs.dir (dpo), the tuned setting, seed, base and run_dir of every run.
extends: ../cpu_small/equal_budget_ppo.yaml
data: [demos/v1]
problems:
  stride: 2
  offset: 0
  limit: 256
env:
  reward: rule
