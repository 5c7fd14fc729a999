"""Training objectives as TorchRL ``LossModule``s."""
from agents.objectives.flow_matching import FlowMatchingLoss

__all__ = ["FlowMatchingLoss"]
