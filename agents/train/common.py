"""Runtime pieces the training entry points share: the CLI options, the device and the DDP environment, AdamW
parameter groups, the learning-rate schedule and file hashes (configs: :mod:`agents.train.config`)."""
from __future__ import annotations

import argparse
import math
import os

import torch

__all__ = ["add_run_arguments", "learning_rate", "resolve_device", "distributed_env", "param_groups"]


# ---------------------------------------------------------------------------------------------- CLI
def add_run_arguments(p: argparse.ArgumentParser, set_example: str, steps: str | None = None) -> None:
    """The options the training CLIs share after ``--config``: ``--set`` (help example ``set_example``), then, for a
    resumable loop (``steps`` names what ``--max-steps`` counts), ``--resume``, and ``--device``, ``--max-steps``,
    ``--progress``."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override a config key (dotted for nested, e.g. {set_example}); repeatable")
    if steps is not None:
        p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                       help="continue from RUN_DIR/last.pt when it exists (default: yes)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:<i> or auto (overrides the config's device)")
    if steps is not None:
        p.add_argument("--max-steps", type=int, default=None,
                       help=f"stop after this many {steps} in total (the learning-rate schedule stays the config's)")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="tqdm progress bar")


# ---------------------------------------------------------------------------------------------- runtime
def learning_rate(cfg, step: int, total_steps: int) -> float:
    """The learning rate of (0-based) step ``step`` from a config with ``lr``, ``warmup_steps``, ``schedule``
    ("constant" | "cosine") and ``min_lr``: linear warm-up lr·(s + 1)/W for s < W, then lr, or
    min_lr + (lr − min_lr)(1 + cos(π p))/2 with p = (s − W)/(S − W) (a pure function of the step: nothing to
    checkpoint)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return cfg.lr
    p = min(1.0, (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps))
    return cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * p))


def resolve_device(name: str, local_rank: int = 0, distributed: bool = False) -> torch.device:
    """"auto" → cuda when available else cpu; a CUDA device is made current (``local_rank``'s under DDP)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device {name!r} is not a torch device name") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but CUDA is not available")
        dev = torch.device("cuda", local_rank if distributed else (dev.index or 0))
        torch.cuda.set_device(dev)
    return dev


def distributed_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from torchrun's environment (1, 0, 0 without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: weight decay on parameters with ndim ≥ 2 only (biases, norms, 1-d embeddings undecayed)."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    rest = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


