"""Flow-matching pretraining of the anchor model (``raft-gym pretrain``): config, loop, checkpoints, TensorBoard, DDP.

Config. :class:`PretrainConfig` is read from YAML (:func:`load_config`): a file may name ``extends: <path>``
(relative to itself), whose dict it deep-merges over; ``--set a.b=value`` overrides (value parsed as YAML) are
applied last. Unknown keys and bad values raise ValueError naming the key. ``model`` is ``{preset: paper |
cpu_small, <FlowModelConfig field>: value, ...}``; N (``model.num_anchors``) and the point counts of the
dataset come from it. Relative paths (``data``, ``run_dir``) are relative to the working directory;
``data_limit`` N trains on the first N demos of ``data`` in file order (None: all; the data-scaling study's
nested subsets).

Choices where the paper is silent (it gives AdamW, lr 1e-4, batch 128, 10 epochs):

- weight decay ``weight_decay`` on the matrices only (parameters with ndim ≥ 2; biases / norms / embeddings
  of one dimension are not decayed), AdamW betas ``betas``;
- learning rate, a pure function of the step s (so there is no scheduler state to restore):
  linear warm-up lr·(s + 1)/W for s < W = ``warmup_steps``, then ``schedule`` "constant" (lr) or "cosine"
  (min_lr + (lr − min_lr)(1 + cos(π p))/2, p = (s − W)/(S − W), S the total steps);
- gradient norm clipping at ``grad_clip`` (None: off); global batch ``batch_size`` split over DDP ranks;
  an epoch is ⌊len / batch_size⌋ steps (tail dropped); ``epochs`` or ``max_steps`` sets S (exactly one).

Loop (:func:`pretrain`): :class:`agents.train.trainer.Trainer` runs
:class:`agents.train.methods.pretrain.FlowPretraining` (data, seeds and tags there): every random stream of a step
is a function of (seed, s, rank), so a resumed run reproduces the uninterrupted one bit for bit, on any number of
ranks (the ``rng`` entry of the checkpoint records the scheme and the seed).

Files in ``run_dir``: ``last.pt`` (every ``checkpoint_every`` steps and at the end, atomic), ``step_XXXXXXX.pt``
every ``keep_every`` steps (0: none), ``config.yaml`` (the resolved config) and the TensorBoard event files,
with fixed tags: ``losses/total``, ``losses/fm``, ``losses/kin`` (λ·L_KIN), ``losses/anchor_error/<i>``,
``charts/learning_rate``, ``charts/grad_steps``, ``charts/samples_per_s``, ``charts/epoch``, ``charts/grad_norm``,
``charts/t_mean``, ``charts/data_time_fraction`` (share of the step spent making the batch), each the mean over the
last ``log_every`` steps (all ranks), at global step s + 1 = number of updates done. A resumed run opens its
writer with ``purge_step`` = the checkpoint's step + 1, so TensorBoard drops what the killed run logged after it.

DDP: ``torchrun --standalone --nproc_per_node=K -m agents.train.pretrain --config CONFIG`` (or ``raft-gym
pretrain`` under torchrun). With WORLD_SIZE > 1 every rank loads the dataset, the loss module is wrapped in
DistributedDataParallel (backend nccl on CUDA, device cuda:LOCAL_RANK, gloo on CPU), rank r trains on slice r
of every global batch, and only rank 0 writes checkpoints, config and logs.
"""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field
from typing import Sequence

import torch

from agents.train.common import add_run_arguments, distributed_env, resolve_device
from agents.train.config import (DictConfig, apply_overrides, check_bool, check_choice, check_device_name, check_int,
                                 check_optimization, check_paths, fail, read_yaml)
from agents.train.methods.pretrain import TAGS, FlowPretraining
from agents.train.trainer import CHECKPOINT_NAME, Trainer

__all__ = ["PretrainConfig", "load_config", "pretrain", "main", "CHECKPOINT_NAME", "MODEL_PRESETS", "TAGS"]

MODEL_PRESETS = ("paper", "cpu_small")


# ---------------------------------------------------------------------------------------------- config
@dataclass
class PretrainConfig(DictConfig):
    """Pretraining settings (module docstring); validated on construction."""

    KIND = "pretrain"
    #: keys that may differ between a checkpoint's run and its resumption (they do not change the trajectory)
    RUNTIME_KEYS = ("max_steps", "epochs", "device", "num_threads", "log_every", "checkpoint_every", "keep_every")

    data: list = field(default_factory=lambda: ["data/demos"])
    data_limit: int | None = None
    run_dir: str = "runs/pretrain/default"
    expert: str = "global"
    model: dict = field(default_factory=lambda: {"preset": "paper"})
    target_points: bool = False
    batch_size: int = 128
    epochs: int | None = 10
    max_steps: int | None = None
    lr: float = 1e-4
    weight_decay: float = 0.01
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    schedule: str = "constant"
    warmup_steps: int = 0
    min_lr: float = 0.0
    grad_clip: float | None = 1.0
    use_kin: bool = True
    kin_weight: float = 1.0
    eps: float = 0.05
    time_distribution: str = "uniform"
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    log_every: int = 10
    checkpoint_every: int = 500
    keep_every: int = 0

    def __post_init__(self):
        self.data = check_paths("data", self.data)
        check_int("data_limit", self.data_limit, 1, none=True)
        if not isinstance(self.run_dir, str) or not self.run_dir:
            fail("run_dir", f"must be a non-empty path, got {self.run_dir!r}")
        check_choice("expert", self.expert, ("global", "hybrid"))
        if not isinstance(self.model, dict) or self.model.get("preset") not in MODEL_PRESETS:
            fail("model", f"must be a mapping with preset in {list(MODEL_PRESETS)}, got {self.model!r}")
        check_bool("target_points", self.target_points)
        check_int("batch_size", self.batch_size, 1)
        check_int("epochs", self.epochs, 1, none=True)
        check_int("max_steps", self.max_steps, 1, none=True)
        if (self.epochs is None) == (self.max_steps is None):
            fail("epochs", f"set exactly one of epochs / max_steps, got {self.epochs!r} / {self.max_steps!r}")
        check_optimization(self)
        check_int("seed", self.seed, 0)
        check_device_name("device", self.device)
        check_int("num_threads", self.num_threads, 1, none=True)
        check_int("log_every", self.log_every, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)
        check_int("keep_every", self.keep_every, 0)
        self.model_config()  # validates the model keys

    def model_config(self):
        """The FlowModelConfig: the preset with the other ``model`` entries as overrides."""
        from agents.models.anchor_flow import FlowModelConfig

        overrides = {k: v for k, v in self.model.items() if k != "preset"}
        base = getattr(FlowModelConfig, self.model["preset"])().to_dict()
        unknown = sorted(set(overrides) - set(base))
        if unknown:
            fail("model", f"unknown FlowModelConfig fields {unknown}")
        try:
            return FlowModelConfig.from_dict({**base, **overrides})
        except (TypeError, ValueError) as e:
            fail("model", str(e))


def load_config(path: str | os.PathLike, overrides: Sequence[str] = ()) -> PretrainConfig:
    """PretrainConfig from a YAML file (with ``extends``) and ``key=value`` overrides."""
    return PretrainConfig.from_dict(apply_overrides(read_yaml(path), overrides))


# ---------------------------------------------------------------------------------------------- the loop
def pretrain(cfg: PretrainConfig, resume: bool = True, max_steps: int | None = None, progress: bool = False) -> dict:
    """Train (or resume, when ``resume`` and ``run_dir/last.pt`` exists) until the config's total steps, or until
    ``max_steps`` updates are done if that is smaller (the schedule stays the config's). Returns a summary dict:
    step, total_steps, epoch, run_dir, checkpoint, resumed_from (step or None), metrics (last logged), wall_s,
    num_demos."""
    world, rank, local_rank = distributed_env()
    device = resolve_device(cfg.device, local_rank, world > 1)
    own_group = world > 1 and not torch.distributed.is_initialized()
    if own_group:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        trainer = Trainer(cfg, FlowPretraining(cfg, device, world, rank), resume=resume, max_steps=max_steps,
                          progress=progress, keep_every=cfg.keep_every, world=world, rank=rank, desc="pretrain")
        s = trainer.run()
        trainer = None  # DDP's reducer goes before its process group (tearing it down after can hang)
    finally:
        if own_group:
            torch.distributed.destroy_process_group()
    return {k: s[k] for k in ("step", "total_steps", "epoch", "run_dir", "checkpoint", "resumed_from", "metrics",
                              "wall_s", "num_demos")}


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="raft-gym pretrain", description=(
        "Flow-matching pretraining of the anchor model from a YAML config (configs/pretrain/). Resumes from "
        "RUN_DIR/last.pt by default. DDP: torchrun --standalone --nproc_per_node=K -m agents.train.pretrain ..."))
    p.add_argument("--config", required=True, help="YAML config (may 'extends:' another)")
    add_run_arguments(p, "model.num_anchors=16", steps="updates")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = load_config(args.config, [*args.overrides, *([f"device={args.device}"] if args.device else [])])
        summary = pretrain(cfg, resume=args.resume, max_steps=args.max_steps, progress=args.progress)
    except ValueError as e:
        print(f"raft-gym pretrain: error: {e}", file=sys.stderr)
        return 2
    if distributed_env()[1] == 0:
        m = summary["metrics"]
        print(f"step {summary['step']}/{summary['total_steps']} (epoch {summary['epoch']:.2f}) of {summary['num_demos']} "
              f"demos in {summary['wall_s']:.1f} s; loss {m.get('losses/total', float('nan')):.4g}; "
              f"checkpoint {summary['checkpoint']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
