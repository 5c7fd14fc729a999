"""Training loops: flow-matching pretraining (:mod:`agents.train.pretrain`) and fine-tuning
(:mod:`agents.train.finetune`); checkpoints are :mod:`agents.checkpoint`."""
