"""Flow-matching pretraining of the anchor model (``raft-gym pretrain``): config, loop, checkpoints, TensorBoard, DDP.

Config. :class:`PretrainConfig` is read from YAML (:func:`load_config`): a file may name ``extends: <path>``
(relative to itself), whose dict it deep-merges over; ``--set a.b=value`` overrides (value parsed as YAML) are
applied last. Unknown keys and bad values raise ValueError naming the key. ``model`` is ``{preset: paper |
cpu_small, <FlowModelConfig field>: value, ...}``; N (``model.num_anchors``) and the point counts of the
dataset come from it. Relative paths (``data``, ``run_dir``) are relative to the working directory.

Choices where the paper is silent (it gives AdamW, lr 1e-4, batch 128, 10 epochs):

- weight decay ``weight_decay`` on the matrices only (parameters with ndim ≥ 2; biases / norms / embeddings
  of one dimension are not decayed), AdamW betas ``betas``;
- learning rate, a pure function of the step s (so there is no scheduler state to restore):
  linear warm-up lr·(s + 1)/W for s < W = ``warmup_steps``, then ``schedule`` "constant" (lr) or "cosine"
  (min_lr + (lr − min_lr)(1 + cos(π p))/2, p = (s − W)/(S − W), S the total steps);
- gradient norm clipping at ``grad_clip`` (None: off); global batch ``batch_size`` split over DDP ranks;
  an epoch is ⌊len / batch_size⌋ steps (tail dropped); ``epochs`` or ``max_steps`` sets S (exactly one).

Loop (:func:`pretrain`). Step s: the indices of :class:`agents.data.BatchSchedule` (rank r takes its slice),
points drawn from a generator seeded ``derive_seed(seed, s, r, 1)``, the loss's noise / time generator reseeded
``derive_seed(seed, s, r, 2)`` and torch's global generator (dropout) ``derive_seed(seed, s, r, 3)``; loss = the
sum of the ``loss_*`` entries of :class:`agents.objectives.flow_matching.FlowMatchingLoss` (L_FM + λ L_KIN);
AdamW step. Every random stream of a step is thus a function of (seed, s, rank): a checkpoint needs only the
model, the optimizer and s for a resumed run to reproduce the uninterrupted one bit for bit, on any number of
ranks (the ``rng`` entry of the checkpoint records the scheme and the seed).

Files in ``run_dir``: ``last.pt`` (every ``checkpoint_every`` steps and at the end, atomic), ``step_XXXXXXX.pt``
every ``keep_every`` steps (0: none), ``config.yaml`` (the resolved config) and the TensorBoard event files,
with fixed tags: ``losses/total``, ``losses/fm``, ``losses/kin`` (λ·L_KIN), ``losses/anchor_error/<i>``,
``charts/learning_rate``, ``charts/samples_per_s``, ``charts/epoch``, ``charts/grad_norm``, ``charts/t_mean``,
``charts/data_time_fraction`` (share of the step spent making the batch), each the mean over the last
``log_every`` steps (all ranks), at global step s + 1 = number of updates done. A resumed run opens its
writer with ``purge_step`` = the checkpoint's step + 1, so TensorBoard drops what the killed run logged after it.

DDP: ``torchrun --standalone --nproc_per_node=K -m agents.train.pretrain --config CONFIG`` (or ``raft-gym
pretrain`` under torchrun). With WORLD_SIZE > 1 every rank loads the dataset, the loss module is wrapped in
DistributedDataParallel (backend nccl on CUDA, device cuda:LOCAL_RANK, gloo on CPU), rank r trains on slice r
of every global batch, and only rank 0 writes checkpoints, config and logs.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
import yaml

from agents.data import BatchSchedule, DemoDataset, derive_seed
from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.train.common import (DictConfig, add_run_arguments, apply_overrides, check_bool, check_choice,
                                  check_device_name, check_int, check_optimization, check_paths, fail, learning_rate,
                                  param_groups, read_yaml, resolve_device, write_text_atomic)

__all__ = ["PretrainConfig", "load_config", "apply_overrides", "learning_rate", "pretrain", "main",
           "CHECKPOINT_NAME", "TAGS"]

CHECKPOINT_NAME = "last.pt"
MODEL_PRESETS = ("paper", "cpu_small")
TAGS = ("losses/total", "losses/fm", "losses/kin", "charts/learning_rate", "charts/samples_per_s", "charts/epoch",
        "charts/grad_norm", "charts/t_mean", "charts/data_time_fraction")
#: keys that may differ between a checkpoint's run and its resumption (they do not change the trajectory)
RUNTIME_KEYS = ("max_steps", "epochs", "device", "num_threads", "log_every", "checkpoint_every", "keep_every")
#: the old private name of common.param_groups (tests/agents/test_pretrain.py imports it from here)
_param_groups = param_groups


# ---------------------------------------------------------------------------------------------- config
@dataclass
class PretrainConfig(DictConfig):
    """Pretraining settings (module docstring); validated on construction."""

    KIND = "pretrain"

    data: list = field(default_factory=lambda: ["data/demos"])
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
def _dist_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from torchrun's environment (1, 0, 0 without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def _check_resumable(ckpt: dict, cfg: PretrainConfig, data_info: dict, path: Path) -> None:
    """ValueError if the checkpoint's run differs from this one in anything but the RUNTIME_KEYS."""
    old = {k: v for k, v in ckpt.get("train_config", {}).items() if k not in RUNTIME_KEYS}
    new = {k: v for k, v in cfg.to_dict().items() if k not in RUNTIME_KEYS}
    changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if changed:
        raise ValueError(f"{path}: cannot resume, config keys {changed} differ from the checkpoint's run "
                         f"(use --no-resume or another run_dir)")
    if ckpt.get("data", {}).get("num_items") != data_info["num_items"]:
        raise ValueError(f"{path}: cannot resume, the dataset has {data_info['num_items']} demos but the run had "
                         f"{ckpt.get('data', {}).get('num_items')} (use the same data, --no-resume or another run_dir)")


class _Window:
    """Sums of the per-step diagnostics since the last log (tensors, so no device sync per step)."""

    def __init__(self):
        self.sums, self.steps, self.data_s, self.t0 = None, 0, 0.0, time.perf_counter()

    def add(self, values: torch.Tensor, data_s: float) -> None:
        self.sums = values if self.sums is None else self.sums + values
        self.steps += 1
        self.data_s += data_s


def pretrain(cfg: PretrainConfig, resume: bool = True, max_steps: int | None = None, progress: bool = False) -> dict:
    """Train (or resume, when ``resume`` and ``run_dir/last.pt`` exists) until the config's total steps, or until
    ``max_steps`` updates are done if that is smaller (the schedule stays the config's). Returns a summary dict:
    step, total_steps, epoch, run_dir, checkpoint, resumed_from (step or None), metrics (last logged), wall_s,
    num_demos."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    from agents.models.anchor_flow import AnchorFlowModel
    from agents.objectives.flow_matching import FlowMatchingLoss

    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 0):
        raise ValueError(f"max_steps must be an int >= 0 or None, got {max_steps!r}")
    world, rank, local_rank = _dist_env()
    device = resolve_device(cfg.device, local_rank, world > 1)
    own_group = world > 1 and not torch.distributed.is_initialized()
    if own_group:
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} DDP ranks")
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    run_dir, mcfg = Path(cfg.run_dir), cfg.model_config()
    dataset = DemoDataset(cfg.data, mcfg.num_anchors, cfg.expert, mcfg.num_robot_points, mcfg.num_obstacle_points,
                          cfg.target_points, device=device)
    data_info = {"num_items": len(dataset), "files": [str(p) for p in dataset.paths], "file_rows": dataset.file_rows}
    schedule = BatchSchedule(len(dataset), cfg.batch_size, cfg.seed)
    total = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * schedule.steps_per_epoch
    stop = total if max_steps is None else min(total, max_steps)

    init = torch.Generator().manual_seed(derive_seed(cfg.seed, 0x1417))  # the same initial weights on every rank
    model = AnchorFlowModel(mcfg, generator=init).to(device)
    loss_module = FlowMatchingLoss(model, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight, eps=cfg.eps,
                                   time_distribution=cfg.time_distribution, seed=cfg.seed).to(device)
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas))
    ckpt_path, start, resumed_from, metrics = run_dir / CHECKPOINT_NAME, 0, None, {}
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path, map_location="cpu")
        _check_resumable(ckpt, cfg, data_info, ckpt_path)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start = resumed_from = int(ckpt["step"])
        metrics = dict(ckpt.get("metrics", {}))
    train_module = loss_module
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        train_module = DistributedDataParallel(loss_module, device_ids=[device.index] if device.type == "cuda" else None)

    writer = None
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run_dir / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        writer = SummaryWriter(str(run_dir), purge_step=start + 1)

    def checkpoint(step: int, path: Path) -> None:
        writer.flush()  # events up to ``step`` reach the disk before the checkpoint that a resume starts from
        save_checkpoint(path, {"kind": "pretrain", "model_config": mcfg.to_dict(), "model": model.state_dict(),
                               "optimizer": optimizer.state_dict(), "step": step, "epoch": step // schedule.steps_per_epoch,
                               "rng": {"scheme": "derive_seed(seed, step, rank, stream)", "seed": cfg.seed},
                               "train_config": cfg.to_dict(), "data": data_info, "metrics": metrics})

    def log(step: int, w: _Window) -> None:
        sums = w.sums.clone()
        if world > 1:
            torch.distributed.all_reduce(sums)
            sums /= world
        vals = (sums / w.steps).tolist()
        wall = time.perf_counter() - w.t0
        names = ["losses/total", "losses/fm", "losses/kin", "charts/grad_norm", "charts/t_mean"]
        scalars = dict(zip(names, vals[:len(names)]))
        if not all(math.isfinite(v) for v in scalars.values()):
            raise FloatingPointError(f"non-finite training values at step {step}: {scalars}")
        scalars.update({f"losses/anchor_error/{i}": v for i, v in enumerate(vals[len(names):])})
        scalars.update({"charts/learning_rate": optimizer.param_groups[0]["lr"],
                        "charts/samples_per_s": w.steps * cfg.batch_size / wall,
                        "charts/epoch": step / schedule.steps_per_epoch,
                        "charts/data_time_fraction": w.data_s / wall})
        metrics.clear()
        metrics.update(scalars)
        if writer is not None:
            for tag, v in scalars.items():
                writer.add_scalar(tag, v, step)

    t_start = time.perf_counter()
    bar = tqdm(total=stop, initial=min(start, stop), desc="pretrain", unit="step", disable=not progress or rank != 0)
    per_rank = cfg.batch_size // world
    model.train()
    window = _Window()
    try:
        for step in range(start, stop):
            t0 = time.perf_counter()
            idx = schedule.indices(step)[rank * per_rank:(rank + 1) * per_rank]
            points_gen = torch.Generator(device=device).manual_seed(derive_seed(cfg.seed, step, rank, 1))
            td = dataset.batch(idx, points_gen)
            data_s = time.perf_counter() - t0
            loss_module.generator.manual_seed(derive_seed(cfg.seed, step, rank, 2))
            torch.manual_seed(derive_seed(cfg.seed, step, rank, 3))
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(cfg, step, total)
            out = train_module(td)
            loss = sum(v for k, v in out.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip or math.inf)
            optimizer.step()
            window.add(torch.cat([torch.stack([loss.detach(), out["loss_fm"].detach(), out["loss_kin"].detach(),
                                               grad_norm.to(loss.device), out["t_mean"].to(loss.dtype)]),
                                  out["anchor_error"].to(loss.dtype)]), data_s)
            done = step + 1
            bar.update(1)
            if done % cfg.log_every == 0 or done == stop:
                log(done, window)
                bar.set_postfix(loss=f"{metrics['losses/total']:.4g}")
                window = _Window()
            if rank == 0:
                if done % cfg.checkpoint_every == 0 or done == stop:
                    checkpoint(done, ckpt_path)
                if cfg.keep_every and done % cfg.keep_every == 0:
                    checkpoint(done, run_dir / f"step_{done:07d}.pt")
        if world > 1:
            torch.distributed.barrier()  # no rank tears down while another still runs a collective
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        train_module = None  # DDP's reducer goes before its process group (tearing it down after can hang)
        if own_group:
            torch.distributed.destroy_process_group()
    end = max(start, stop)
    return {"step": end, "total_steps": total, "epoch": end / schedule.steps_per_epoch, "run_dir": str(run_dir),
            "checkpoint": str(ckpt_path), "resumed_from": resumed_from, "metrics": dict(metrics),
            "wall_s": time.perf_counter() - t_start, "num_demos": len(dataset)}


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
    if _dist_env()[1] == 0:
        m = summary["metrics"]
        print(f"step {summary['step']}/{summary['total_steps']} (epoch {summary['epoch']:.2f}) of {summary['num_demos']} "
              f"demos in {summary['wall_s']:.1f} s; loss {m.get('losses/total', float('nan')):.4g}; "
              f"checkpoint {summary['checkpoint']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
