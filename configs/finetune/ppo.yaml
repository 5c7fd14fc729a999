# PPO-clip over the noisy 2-step flow chain (online, agents.objectives.FlowPPOLoss): each iteration samples 8 noisy
# chains per problem for 16 training problems (sigma 0.05 per step in normalised joint units), scores the clipped
# actions with the env's privileged clearance reward, group-relative advantages, then 4 PPO epochs over 2
# minibatches of 8 whole groups, plus L_FM on the expert demos. Shared settings come from dpo.yaml.
#   raft-gym finetune --config configs/finetune/ppo.yaml       # or: raft-gym finetune --method ppo
extends: dpo.yaml
method: ppo
run_dir: runs/finetune/ppo
epochs: null
iterations: 1000                    # ours: 128k reward evaluations
batch_size: 16                      # problems per iteration
group_size: 8                       # chains per problem
updates_per_iteration: 4            # PPO epochs x minibatches
minibatch_problems: 8
ppo:
  sigma: 0.05
  clip_epsilon: 0.01                # per-dimension ("mean") ratio convention
  kl_coef: 0.0
  log_prob_reduction: mean
  advantage_clip: 5.0
  std_eps: 0.01                     # m
