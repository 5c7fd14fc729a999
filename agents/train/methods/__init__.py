"""The training methods, registered by name: a method is a loss (``agents.objectives``) plus the small data /
sampling piece that feeds it, run by the one loop :class:`agents.train.trainer.Trainer`.

:data:`FINETUNE_METHODS` maps a fine-tuning config's ``method`` key to its class (each with its own settings
dataclass ``Settings`` for the config section of the same name, ``LOSS_TERMS`` and ``check_config``): the
built-ins :data:`BUILTIN_METHODS` and whatever :func:`register_method` added (a user's own method, from the
modules a config's ``plugins`` key names: :mod:`agents.train.methods.registry`, docs/custom_method.md). A new
method subclasses :class:`FineTuning` (offline, like DPO) or :class:`OnlineFineTuning` (rollouts, like RWR / PPO).
``raft-gym pretrain`` runs :class:`~agents.train.methods.pretrain.FlowPretraining`.
"""
from agents.train.methods.dpo import DPO, DPOSettings
from agents.train.methods.finetuning import FineTuning
from agents.train.methods.online import PPO, RWR, OnlineFineTuning, PPOSettings, RWRSettings
from agents.train.methods.pretrain import FlowPretraining
from agents.train.methods.registry import FINETUNE_METHODS, load_plugins, register_method

__all__ = ["FINETUNE_METHODS", "BUILTIN_METHODS", "register_method", "load_plugins", "FineTuning",
           "OnlineFineTuning", "FlowPretraining", "DPO", "RWR", "PPO", "DPOSettings", "RWRSettings", "PPOSettings"]

#: the methods that ship with raft-gym (each has its own top-level config field)
BUILTIN_METHODS = tuple(register_method(method).name for method in (DPO, RWR, PPO))
