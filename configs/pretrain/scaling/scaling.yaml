# Issue 17 item 1: the data-scaling study (python scripts/data_scaling.py all; its docstring says what each step
# writes). Every point is the cpu_small recipe (configs/pretrain/cpu_small.yaml: batch 64, cosine schedule over the
# point's own steps) on the first N demos of the committed training set, for samples seen S (steps = S / 64):
# 2,500 / 10,000 / 40,000 steps, about 0.5 / 2 / 7.5 CPU hours of one thread each at the recipe's measured 95
# samples/s — the full grid is ~50 CPU hours, a multi-session background job (each point resumes after a kill).
recipe: ../cpu_small.yaml
data: [demos/v1]               # the committed set (issue 16); nested subsets: its first N demos in shard order
sizes: [1000, 4000, 16000, 64000, all]
samples: [160000, 640000, 2560000]
seed: 0
validation:                    # a demo set generated with its own seed (the training distribution, never a split)
  data: demos/validation
  num_problems: 600
