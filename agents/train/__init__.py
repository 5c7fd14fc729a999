"""Training: one loop (:mod:`agents.train.trainer`) runs every method of :mod:`agents.train.methods` (flow
pretraining, DPO, RWR, PPO); the entry points are :mod:`agents.train.pretrain`, :mod:`agents.train.prefs` (the
preference pass of :mod:`agents.train.pairs`) and :mod:`agents.train.finetune`; configs :mod:`agents.train.config`,
scoring :mod:`agents.train.rewards`; checkpoints are :mod:`agents.checkpoint`."""
