# Issue 17 item 1: the data-scaling study (python scripts/data_scaling.py all; its docstring says what each step
# writes). Every point is the cpu_small recipe (configs/pretrain/cpu_small.yaml: batch 64, cosine schedule over the
# point's own steps) on the first N demos of the committed training set, for samples seen S (steps = S / 64):
# 2,500 / 10,000 / 40,000 steps; measured 0.19-0.20 CPU h of one thread per 2,500 steps (~230 samples/s, 2-core
# AMD EPYC beside one other job; docs/results/data_scaling), so ~0.8 / ~3.1 CPU h at the larger budgets and ~20
# CPU h for the grid — a multi-session background job (each point resumes after a kill). Evaluating a point on the
# 600 validation problems plans at ~15 ms (1x1) / ~67 ms (Kx5) a problem, plus the rule's verification.
recipe: ../cpu_small.yaml
data: [demos/v1]               # the committed set (issue 16); nested subsets: its first N demos in shard order
sizes: [1000, 4000, 16000, 64000, all]
samples: [160000, 640000, 2560000]
seed: 0
validation:                    # a demo set generated with its own seed (the training distribution, never a split)
  data: demos/validation
  num_problems: 600
