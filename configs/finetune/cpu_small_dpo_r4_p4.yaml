# Round four with four pairs a context: cpu_small_dpo_r4.yaml's contexts (demos/v1 rows 20,000-21,999) and
# candidates (the same seeds, so each context's first pair is round four's), but the i-th best candidate paired
# with the i-th worst for i < 4 (prefs.pairs; each on the 1 cm margin): the ~40 candidates a context already paid
# to sample and score give up to four disjoint pairs instead of one. One epoch over the ~4x pairs (about 2x round
# four's gradient steps). Run cpu_small_dpo_r3.yaml's round first.
#   raft-gym prefs --config configs/finetune/cpu_small_dpo_r4_p4.yaml
#   raft-gym finetune --config configs/finetune/cpu_small_dpo_r4_p4.yaml
extends: cpu_small_dpo_r4.yaml
run_dir: runs/finetune/cpu_small_dpo_r4_p4
prefs:
  dir: runs/prefs/cpu_small_dpo_r4_p4
  pairs: 4
epochs: 1
