# Rule-aware DPO of the bundled cpu_small checkpoint on this 2-core CPU (its fine-tuned sibling ships as
# agents/checkpoints/cpu_small_dpo.pt). The paper's recipe (dpo.yaml: planner candidates K IK x 5, margin 1 cm,
# beta 100, 4 MC draws, batch 16, L_DPO + L_FM) on 997 global-expert demos; what differs is sized to the CPU (ours):
# every 2nd training problem as a context instead of the paper's 24k pairs, hence several epochs over the pairs
# and a larger learning rate than the paper's 1e-5 (the small model was pretrained at 5e-4); and the reward is
# MPiNets' whole rule (env.reward: rule = signed clearance, minus 10 m for a candidate that leaves the joint limits
# or self-collides), so the loser of a pair is a rule violator whenever the group has one (issue 18: with the
# clearance reward alone DPO learned to push joints past their limits).
# data/pretrain_v2 = `raft-gym generate --out data/pretrain_v2 --num-demos 1000 --workers 1 --shard-size 100
# --time-limit 3 --seed 11` at commit 7ae3abe (generator version 1, HDF5 shards; agents/checkpoints/README.md).
#   raft-gym prefs --config configs/finetune/cpu_small_dpo.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo.yaml
extends: dpo.yaml
base: agents/checkpoints/cpu_small.pt
data: [data/pretrain_v2]
run_dir: runs/finetune/cpu_small_dpo_rule
problems:
  stride: 2
prefs:
  dir: runs/prefs/cpu_small_rule
env:
  reward: rule
epochs: 8
lr: 5.0e-5
monitor:
  every: 50
num_threads: 1
device: cpu
