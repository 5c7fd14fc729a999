# Issue 17 item 2: the larger CPU model — cpu_small with a transformer of d 256, 8 heads, FFN 512 (5 layers, same
# PointNet++ encoder and recipe): 5.31 M parameters instead of 1.45 M. Measured on this 2-core machine (one thread,
# load ~4, batch 64, random weights): a training step 469 vs 316 ms CPU for cpu_small (the encoder, unchanged, is most
# of a cpu_small step), the K×5 flow forward at batch 40 76 vs 27 ms. Model scaling runs it beside cpu_small on the
# same data and budgets: configs/pretrain/scaling/models.yaml.
#   raft-gym pretrain --config configs/pretrain/cpu_medium.yaml
extends: cpu_small.yaml
run_dir: runs/pretrain/cpu_medium
model:
  d_model: 256
  num_heads: 8
  ffn_dim: 512
