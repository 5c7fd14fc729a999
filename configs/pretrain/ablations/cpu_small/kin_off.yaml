# Ablation "L_KIN" on the CPU recipe (configs/pretrain/ablations/cpu_small/plan.yaml): L = L_FM only (the paper's
# L_KIN, which it credits with better feasibility, off).
extends: ../../cpu_small.yaml
run_dir: runs/pretrain/ablations/cpu_small/kin_off
use_kin: false
