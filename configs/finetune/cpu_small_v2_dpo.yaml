# Rule-aware DPO of the cpu_small_v2 pretraining (configs/pretrain/cpu_small_v2.yaml) with issue 18's tuned pick:
# the sweep's DPO arm (sweep/dpo.yaml: contexts the first 256 even rows of demos/v1, L_FM on the expert demos,
# MPiNets' rule as the reward, lr 5e-5) at beta 500 and 8,192 reward evaluations (32 demo-goal samples per
# context, 256 gradient steps) — the budget and beta that scored best on the sweep's validation problems.
#   raft-gym prefs --config configs/finetune/cpu_small_v2_dpo.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_v2_dpo.yaml
extends: sweep/dpo.yaml
base: runs/pretrain/cpu_small_v2/last.pt
run_dir: runs/finetune/cpu_small_v2_dpo
budget:
  reward_evals: 8192
  grad_steps: 256
prefs:
  dir: runs/prefs/cpu_small_v2
  samples: 32
dpo:
  beta: 500.0
seed: 0
