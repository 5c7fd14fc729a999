# Clearance-aware preference tuning with the paper's hyper-parameters (Implementation Details): DPO on pairs from
# the pretrained planner (K IK goals x 5 samples, margin 0.01 m), beta 100, batch 16, lr 1e-5, 1 epoch, 4 Monte
# Carlo draws of (t, x_0) shared by the four evaluations of a pair, plus L_FM on the expert demos (eq. total).
# Choices the paper does not state are marked "ours". rwr.yaml / ppo.yaml extend this file (shared data, problems,
# optimiser, env and monitor settings).
#   raft-gym prefs --config configs/finetune/dpo.yaml          # pairs into prefs.dir (resumable)
#   raft-gym finetune --config configs/finetune/dpo.yaml       # or: raft-gym finetune --method dpo
method: dpo
base: runs/pretrain/paper/last.pt   # the pretrained checkpoint (also DPO's frozen reference)
data: [data/demos]                  # the training demos (files or directories of shard_*.npz / .h5)
expert: global
run_dir: runs/finetune/dpo
problems:                           # the training problems used: prefs contexts / online problems
  stride: 10                        # ours: the paper subsamples "using a fixed stride" without giving it
  offset: 0
  limit: null
prefs:
  dir: runs/prefs/paper
  source: planner                   # the paper's default pipeline: K feasible IK goals x 5 samples
  samples: 5
  num_ik: 8
  margin: 0.01                      # m
  pairs: 1                          # the paper's one (best, worst) pair a context; P > 1: i-th best vs i-th worst
  chunk: 64                         # contexts per resumable chunk file
batch_size: 16                      # pairs per step
epochs: 1
max_steps: null
num_steps: 2                        # Euler steps of the sampler (as pretrained / deployed)
lr: 1.0e-5
weight_decay: 0.0                   # ours
betas: [0.9, 0.999]                 # ours (AdamW's default)
schedule: constant                  # ours
warmup_steps: 0
grad_clip: 1.0                      # ours
expert_fm: true                     # L = L_DPO + L_FM
use_kin: false                      # eq. total has no L_KIN term
time_distribution: uniform          # ours, as pretraining
dpo:
  beta: 100.0
  num_mc: 4
env:
  verify: spheres                   # the env's batched scoring: reward = sphere-model signed clearance d_min
  num_waypoints: 50
monitor:                            # fixed training contexts x demo-goal samples, deterministic sampler (ours)
  every: 100
  problems: 32
  samples: 4
seed: 0
device: auto
num_threads: null
log_every: 10
checkpoint_every: 200
