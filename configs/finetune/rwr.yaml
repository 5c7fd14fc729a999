# Reward-weighted flow matching (online): each iteration samples 8 candidates per problem for 16 training problems
# (deterministic Euler sampler from fresh noise, toward the demo's goal configuration), scores them with the env's
# privileged clearance reward and takes one gradient step of the group-normalised, clipped exp(beta z) weighted
# L_FM (agents.objectives.RWRLoss) plus L_FM on the expert demos. Shared settings come from dpo.yaml.
#   raft-gym finetune --config configs/finetune/rwr.yaml       # or: raft-gym finetune --method rwr
extends: dpo.yaml
method: rwr
run_dir: runs/finetune/rwr
epochs: null
iterations: 1000                    # ours: 128k reward evaluations
batch_size: 16                      # problems per iteration
group_size: 8                       # samples per problem (the group of the baseline)
updates_per_iteration: 1
rwr:
  beta: 1.0
  weight_clip: 100.0                # DPPO's cap
  std_eps: 0.01                     # m
  num_mc: 1
  normalize_weights: true
