# NeurRAFT flow-matching pretraining with the paper's hyper-parameters (Implementation Details):
# paper-size model (5-layer AdaLN transformer with long skips, d 512, 8 heads, FFN 1024, dropout 0.2; PointNet++
# over 2048 robot + 4096 obstacle points -> 2048-d feature), AdamW, lr 1e-4, batch 128, 10 epochs.
# N = 8 anchors and L = L_FM + L_KIN (weight 1) are the paper's defaults (Ablation Studies: "We therefore adopt
# N = 8 for all remaining experiments"; Sec. Anchor-Level Flow Matching: L = L_FM + L_KIN).
# Choices the paper does not state are marked "ours".
#   raft-gym pretrain --config configs/pretrain/paper.yaml
data: [data/demos]            # files or directories of raft-gym generate shards (shard_*.npz, docs/DATA.md) or MpiNets HDF5 files
expert: global                # global | hybrid trajectories of those files
run_dir: runs/pretrain/paper
model:
  preset: paper
  num_anchors: 8
target_points: false          # the paper's cloud: robot + obstacle points only (6,144)
batch_size: 128
epochs: 10
max_steps: null
lr: 1.0e-4
weight_decay: 0.01            # ours (AdamW's default), matrices only
betas: [0.9, 0.999]           # ours (AdamW's default)
schedule: constant            # ours: the paper gives one learning rate
warmup_steps: 1000            # ours
min_lr: 0.0
grad_clip: 1.0                # ours
use_kin: true
kin_weight: 1.0
eps: 0.05                     # clip of 1 - t in the x1 -> velocity conversion (ours; JiT's value)
time_distribution: uniform    # ours: the paper writes E_t without naming the density
seed: 0
device: auto
num_threads: null
log_every: 50
checkpoint_every: 1000
keep_every: 0
