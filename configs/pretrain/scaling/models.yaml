# Issue 17 item 2: model scaling on this CPU — cpu_small (1.45 M parameters) and cpu_medium (5.31 M) on the largest
# data point of the committed set at two budgets, chosen on the data-scaling study's 600 validation problems:
#   python scripts/data_scaling.py all --plan configs/pretrain/scaling/models.yaml --out runs/model_scaling \
#       --figure runs/model_scaling/models.png
# The cpu_small points are the data-scaling study's n16000_s*: copy them (runs/ and eval/) into --out to reuse them.
recipe: ../cpu_small.yaml
variants:
  cpu_medium: ../cpu_medium.yaml
data: [demos/v1]
sizes: [16000]
samples: [640000, 2560000]
seed: 0
validation:
  data: demos/validation
  num_problems: 600
