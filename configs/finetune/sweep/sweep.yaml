# Issue 18 items 2-4: DPO / RWR / PPO of the bundled cpu_small checkpoint, tuned, then 3 budgets x 3 seeds
# (python scripts/finetune_sweep.py all; scripts/finetune_sweep.py's docstring says what each step writes).
#
# Budgets are reward evaluations R (= env steps; the equal-budget mode of agents/train/finetune.py). Every arm of
# a budget trains on the same 256 contexts (the arm files' problems.limit, the first even rows of demos/v1: a power
# of two, so it divides every budget): rwr / ppo run R / (16 x 8) iterations; dpo spends R on its pairs
# pass, 256 contexts x R / 256 demo-goal samples each (8 / 32 / 128: best vs worst of more candidates, one pair
# per context). Gradient steps S = R / 32 for every arm (the ratio of configs/finetune/equal_budget/: 4 steps per
# online iteration), so S = 64 / 256 / 1024.
methods:                      # method -> its arm config (relative to this file)
  dpo: dpo.yaml
  rwr: rwr.yaml
  ppo: ppo.yaml
budgets: [2048, 8192, 32768]
evals_per_grad_step: 32
seeds: [0, 1, 2]
validation:                   # demo rows for the tuning step's validation problems: the odd rows, never contexts
  stride: 2
  offset: 1
  limit: 512                  # the first 512 of them (rows 1, 3, ..., 1023)
tune:                         # at the middle budget, seed 0; the pick: best validation Kx5 success, ties -> 1x1
  budget: 8192
  seed: 0
  # grid: the full product of each method's lists, 3-4 values of the one or two settings that set the method's
  # step strength; the rest is the arm file's, and the lr stays the cpu_small recipe's 5e-5 for every arm so
  # that the method, not the optimiser, differs (17 tune runs). First 10 runs (beta 20-500, 0.3-3, sigma 0.05-0.1 x
  # clip 0.01-0.03): every pick lay at its grid's edge (DPO beta 500, RWR beta 3, PPO sigma 0.05 / clip 0.01), so
  # each grid was extended one step past it.
  grid:
    dpo:
      # beta is DPO's one strength knob (how far the winner / loser likelihood gap may move from the reference's
      # before the loss saturates); the paper's 100 and factors of 5 around it
      dpo.beta: [20.0, 100.0, 500.0, 2500.0]
    rwr:
      # beta is RWR's one strength knob, the temperature of exp(beta z) on group z-scores: 0.3 gives weights
      # within about 0.5-2x for |z| <= 2 (close to flow matching on its own samples), 3 lets the clip (100) pick
      # nearly only each group's best (close to best-of-group), 10 only it
      rwr.beta: [0.3, 1.0, 3.0, 10.0]
    ppo:
      # sigma is the exploration noise of the chain AND the scale of its log-ratio (training samples are noisy,
      # evaluation deterministic), clip_epsilon the per-update trust region of the per-dimension ratio
      ppo.sigma: [0.02, 0.05, 0.1]
      ppo.clip_epsilon: [0.003, 0.01, 0.03]
