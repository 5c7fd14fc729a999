# The cpu_small model on the committed training set (issue 17's candidate checkpoint): the first 16,000 demos of
# demos/v1 (shards 0-15) and 10,000 steps x 64 = 640k samples seen — the data-scaling study's point n16000_s640000
# (configs/pretrain/scaling/; docs/results/data_scaling), chosen there on validation problems of our own.
# About 53 CPU minutes on this 2-core machine (one torch thread; 3,150 CPU s in the study's run).
#   raft-gym pretrain --config configs/pretrain/cpu_small_v2.yaml
extends: cpu_small.yaml
run_dir: runs/pretrain/cpu_small_v2
data: [demos/v1]
data_limit: 16000
max_steps: 10000
