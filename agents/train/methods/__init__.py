"""The training methods, registered by name: a method is a loss (``agents.objectives``) plus the small data /
sampling piece that feeds it, run by the one loop :class:`agents.train.trainer.Trainer`.

:data:`FINETUNE_METHODS` maps a fine-tuning config's ``method`` key to its class (each with its own settings
dataclass ``Settings`` for the config section of the same name, ``LOSS_TERMS`` and ``check_config``);
``raft-gym pretrain`` runs :class:`~agents.train.methods.pretrain.FlowPretraining`.
"""
from agents.train.methods.dpo import DPO, DPOSettings
from agents.train.methods.online import PPO, RWR, PPOSettings, RWRSettings
from agents.train.methods.pretrain import FlowPretraining

__all__ = ["FINETUNE_METHODS", "FlowPretraining", "DPO", "RWR", "PPO", "DPOSettings", "RWRSettings", "PPOSettings"]

#: fine-tuning config ``method`` → method class
FINETUNE_METHODS = {method.name: method for method in (DPO, RWR, PPO)}
