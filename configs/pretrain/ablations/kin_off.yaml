# Ablation "Jacobian-weighted velocity loss" (paper Table jacobian_ablation): L = L_FM only, everything else as
# paper.yaml (its "with L_KIN" counterpart is paper.yaml itself / ablations/anchors_8.yaml).
#   raft-gym pretrain --config configs/pretrain/ablations/kin_off.yaml
extends: ../paper.yaml
run_dir: runs/pretrain/ablations/kin_off
use_kin: false
