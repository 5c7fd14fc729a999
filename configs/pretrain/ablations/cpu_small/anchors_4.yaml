# Ablation "number of anchors" on the CPU recipe (configs/pretrain/ablations/cpu_small/plan.yaml): N = 4 instead of 8.
extends: ../../cpu_small.yaml
run_dir: runs/pretrain/ablations/cpu_small/anchors_4
model:
  num_anchors: 4
