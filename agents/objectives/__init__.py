"""Training objectives as TorchRL ``LossModule``s: flow-matching pretraining and the three fine-tuning methods.

Each returns named ``loss_*`` terms (the trainer sums them) and detached diagnostics, with remappable keys. The
maths they share (flow-matching error, the likelihood surrogate with shared noise, group advantages) lives in
:mod:`agents.objectives.common`; no loss nests another.
"""
from agents.objectives.dpo import DPOLoss
from agents.objectives.flow_chain import chain_log_prob, sample_noisy_chain
from agents.objectives.flow_matching import FlowMatchingLoss
from agents.objectives.flow_ppo import FlowPPOLoss
from agents.objectives.common import group_advantages
from agents.objectives.rwr import RWRLoss, rwr_weights

__all__ = ["FlowMatchingLoss", "DPOLoss", "RWRLoss", "FlowPPOLoss", "group_advantages", "rwr_weights",
           "sample_noisy_chain", "chain_log_prob"]
