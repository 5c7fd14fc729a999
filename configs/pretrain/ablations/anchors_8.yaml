# Ablation "number of anchors" (paper Fig. waypoint): N = 8, everything else as paper.yaml, trained from scratch.
#   raft-gym pretrain --config configs/pretrain/ablations/anchors_8.yaml
extends: ../paper.yaml
run_dir: runs/pretrain/ablations/anchors_8
model:
  num_anchors: 8
