# Pretraining that finishes in <= 60 min on a 2-core CPU (one torch thread; the other core stays free, e.g. for
# `raft-gym generate`): the cpu_small model preset (d 128, 5 layers, 4 heads, PointNet++ over 512 robot + 1024
# obstacle points -> 256-d feature), batch 64, 2,500 AdamW steps with warm-up + cosine decay.
# Measured on this machine, 1 thread, while demo generation and other jobs kept the load at 4.5-6 on the 2 cores:
# this config end to end 1.49 steps/s (95 samples/s, 40 steps, data 15 % of the step); benchmarks/bench_data.py:
# model step at batch 64 0.83-1.02 s, batch() 514-614 samples/s vs the model's 63-77 samples/s. 2,500 steps take
# 28 min at 1.49 steps/s and stay under 60 min down to 0.7 steps/s.
#   raft-gym pretrain --config configs/pretrain/cpu_small.yaml
extends: paper.yaml
run_dir: runs/pretrain/cpu_small
model:
  preset: cpu_small
  num_anchors: 8
batch_size: 64
epochs: null
max_steps: 2500
lr: 5.0e-4                    # ours: a small model and a short schedule
schedule: cosine
warmup_steps: 100
min_lr: 1.0e-5
device: cpu
num_threads: 1
log_every: 10
checkpoint_every: 100
