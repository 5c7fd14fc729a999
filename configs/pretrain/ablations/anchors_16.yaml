# Ablation "number of anchors" (paper Fig. waypoint): N = 16, everything else as paper.yaml, trained from scratch.
#   raft-gym pretrain --config configs/pretrain/ablations/anchors_16.yaml
extends: ../paper.yaml
run_dir: runs/pretrain/ablations/anchors_16
model:
  num_anchors: 16
