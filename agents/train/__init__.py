"""Training loops: flow-matching pretraining (:mod:`agents.train.pretrain`) and checkpoints
(:mod:`agents.train.checkpoint`: atomic save, weights-only load, ``load_model`` for the planner)."""
from agents.train.checkpoint import load_checkpoint, load_model, save_checkpoint

__all__ = ["load_checkpoint", "load_model", "save_checkpoint"]
