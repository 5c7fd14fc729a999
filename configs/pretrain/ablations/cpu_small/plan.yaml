# Issue 17 item 6: the ablations of the paper on the CPU recipe, one command (scripts/data_scaling.py's docstring
# says what each step writes):
#   python scripts/data_scaling.py all --plan configs/pretrain/ablations/cpu_small/plan.yaml --out runs/ablations \
#       --figure runs/ablations/ablations.png
# The base point (cpu_small: N = 8, L = L_FM + L_KIN) and each variant train on the first 16,000 demos of the
# committed set for 640,000 samples (10,000 steps of 64, ~0.7 CPU h each), evaluated at 1x1 and Kx5 on the 600
# validation problems of the data-scaling study; stats.md pairs every variant with the base on the same problems.
# The base point is the data-scaling study's n16000_s640000: copy runs/data_scaling/runs/n16000_s640000 and its
# eval JSON into --out to reuse it.
recipe: ../../cpu_small.yaml
variants:
  anchors_4: anchors_4.yaml
  anchors_16: anchors_16.yaml
  kin_off: kin_off.yaml
data: [demos/v1]
sizes: [16000]
samples: [640000]
seed: 0
validation:
  data: demos/validation
  num_problems: 600
