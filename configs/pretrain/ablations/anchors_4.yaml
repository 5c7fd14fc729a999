# Ablation "number of anchors" (paper Fig. waypoint): N = 4, everything else as paper.yaml, trained from scratch.
#   raft-gym pretrain --config configs/pretrain/ablations/anchors_4.yaml
extends: ../paper.yaml
run_dir: runs/pretrain/ablations/anchors_4
model:
  num_anchors: 4
