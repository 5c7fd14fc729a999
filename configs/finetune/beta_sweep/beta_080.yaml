# DPO preference-strength sweep (paper Ablation Studies): dpo.yaml with beta = 80, on the same pairs (one
# `raft-gym prefs --config configs/finetune/dpo.yaml` pass serves every beta). beta 0 leaves only L_FM.
#   raft-gym finetune --config configs/finetune/beta_sweep/beta_080.yaml
extends: ../dpo.yaml
run_dir: runs/finetune/beta_sweep/beta_080
dpo:
  beta: 80.0
