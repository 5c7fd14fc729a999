"""The one training loop: data rounds from a method, AdamW with the learning-rate schedule, gradient clipping,
atomic checkpoints with resume, TensorBoard (tags under ``charts/`` and ``losses/`` only) and an evaluation hook.

A **method** (:mod:`agents.train.methods`: flow pretraining, DPO, RWR, PPO) is a loss plus a small data / sampling
piece. The :class:`Trainer` asks it for nothing but the interface of :class:`TrainingMethod`:

- ``model``: the trained ``nn.Module`` (AdamW over :func:`agents.train.common.param_groups` of it);
  ``total_steps`` S (the schedule's length); ``kind`` (the checkpoint's ``kind``); ``distributed`` (whether it
  trains under DDP); ``eval_every`` (steps between evaluations, None: none);
- ``round(step)``: the gradient-step batches of the next round starting at global step ``step`` (an iterable, or
  None when the method is done). A checkpoint is only ever written between rounds: pretraining and DPO have rounds
  of one step, an online method one per iteration (rollout, then its steps), so no rollout is ever half-used;
- ``compute_loss(batch, step)``: the loss outputs (``loss_*`` terms, summed by the trainer, and diagnostics), its
  random streams seeded from ``step``; ``step_scalars(out, total, grad_norm)``: the step's tagged values
  (tensors, averaged over the log window without a device sync); ``log_scalars(step, window)``: values added at
  each log point (``window`` None for the record before the first step); ``evaluate()``: the evaluation hook;
- ``checkpoint_state(step)`` / ``check_resumable(ckpt, path)`` / ``restore(ckpt)``: what a checkpoint adds for it,
  and the checks and state of a resume; ``summary(step)``: its part of the run's summary; ``close()``.

Step s: learning rate :func:`agents.train.common.learning_rate` (a pure function of s: nothing to checkpoint),
loss = Σ ``loss_*`` of ``compute_loss``, backward, gradient-norm clip at ``grad_clip`` (None: off), AdamW step.
Every ``log_every`` steps (and at the run's last step) the means of the step scalars, ``charts/learning_rate``
(the last step's), ``charts/grad_steps`` (s + 1) and the method's log scalars are written at global step s + 1
(non-finite values raise FloatingPointError, a tag outside :data:`TAG_PREFIXES` ValueError; every method writes
:data:`SHARED_TAGS`, so runs of different methods overlay in one TensorBoard view); evaluations at step 0 of a fresh run, every ``eval_every`` steps and at S. ``run_dir/last.pt``
(through :func:`agents.checkpoint.save_checkpoint`, atomic) is written at the first round end past every
``checkpoint_every`` steps and at the end, ``step_XXXXXXX.pt`` every ``keep_every`` steps. A run resumes from
``last.pt`` when the config (apart from its class's ``RUNTIME_KEYS``) and the method's checks agree; its
TensorBoard writer drops what a killed run logged after that checkpoint (``purge_step``).
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Protocol

import torch
import yaml

from agents.checkpoint import load_checkpoint, save_checkpoint
from agents.train.common import learning_rate, param_groups
from raft_gym.files import write_atomic

__all__ = ["CHECKPOINT_NAME", "TAG_PREFIXES", "SHARED_TAGS", "TrainingMethod", "Window", "Trainer"]

CHECKPOINT_NAME = "last.pt"
#: the one TensorBoard namespace: every tag starts with one of these
TAG_PREFIXES = ("charts/", "losses/")
#: the tags of every method's run (the trainer writes the last two; a method's step scalars the first two)
SHARED_TAGS = ("losses/total", "charts/grad_norm", "charts/learning_rate", "charts/grad_steps")


class TrainingMethod(Protocol):
    """What the :class:`Trainer` needs from a method (module docstring)."""

    kind: str
    model: torch.nn.Module
    total_steps: int
    distributed: bool
    eval_every: int | None

    def round(self, step: int): ...
    def compute_loss(self, batch, step: int): ...
    def step_scalars(self, out, total: torch.Tensor, grad_norm: torch.Tensor) -> dict[str, torch.Tensor]: ...
    def log_scalars(self, step: int, window: "Window | None") -> dict[str, float]: ...
    def evaluate(self) -> dict[str, float]: ...
    def checkpoint_state(self, step: int) -> dict: ...
    def check_resumable(self, ckpt: dict, path: Path) -> None: ...
    def restore(self, ckpt: dict) -> None: ...
    def summary(self, step: int) -> dict: ...
    def close(self) -> None: ...


class Window:
    """Sums of the step scalars since the last log (tensors, in each value's dtype: no device sync per step),
    the steps they cover, the seconds spent waiting for data and the wall time since the window opened."""

    def __init__(self):
        self.sums: dict[str, torch.Tensor] = {}
        self.steps, self.data_s, self.t0 = 0, 0.0, time.perf_counter()

    def add(self, values: dict[str, torch.Tensor], data_s: float) -> None:
        for tag, v in values.items():
            self.sums[tag] = v if tag not in self.sums else self.sums[tag] + v
        self.steps += 1
        self.data_s += data_s

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.t0

    def means(self, world: int = 1) -> dict[str, float]:
        """Tag → mean over the window's steps (and over the DDP ranks when ``world`` > 1)."""
        sums = torch.stack(list(self.sums.values()))
        if world > 1:
            torch.distributed.all_reduce(sums)
            sums /= world
        return dict(zip(self.sums, (sums / self.steps).tolist()))


class Trainer:
    """Runs a :class:`TrainingMethod` under the loop settings of ``cfg`` (``run_dir``, ``lr``, ``weight_decay``,
    ``betas``, ``schedule``, ``warmup_steps``, ``min_lr``, ``grad_clip``, ``log_every``, ``checkpoint_every``,
    ``to_dict()`` and the class attribute ``RUNTIME_KEYS``); module docstring. ``world`` / ``rank``: the DDP
    process group (rank 0 writes files and logs)."""

    def __init__(self, cfg, method: TrainingMethod, *, resume: bool = True, max_steps: int | None = None,
                 progress: bool = False, keep_every: int = 0, world: int = 1, rank: int = 0, desc: str = "train"):
        if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 0):
            raise ValueError(f"max_steps must be an int >= 0 or None, got {max_steps!r}")
        if world > 1 and not method.distributed:
            raise ValueError(f"{desc} runs on one process, not under {world} DDP ranks")
        self.cfg, self.method, self.resume, self.progress = cfg, method, resume, progress
        self.max_steps, self.keep_every, self.world, self.rank, self.desc = max_steps, keep_every, world, rank, desc
        self.run_dir = Path(cfg.run_dir)
        self.checkpoint_path = self.run_dir / CHECKPOINT_NAME
        self.optimizer = torch.optim.AdamW(param_groups(method.model, cfg.weight_decay), lr=cfg.lr,
                                           betas=tuple(cfg.betas))
        self.step, self.metrics, self.writer = 0, {}, None

    # -------------------------------------------------------------------------------------- checkpoints
    def _restore(self) -> int | None:
        """Load ``last.pt`` when resuming and it exists; the resumed step (None: a fresh run)."""
        if not (self.resume and self.checkpoint_path.exists()):
            return None
        path, ckpt = self.checkpoint_path, load_checkpoint(self.checkpoint_path, map_location="cpu")
        keys = type(self.cfg).RUNTIME_KEYS
        old = {k: v for k, v in ckpt.get("train_config", {}).items() if k not in keys}
        new = {k: v for k, v in self.cfg.to_dict().items() if k not in keys}
        changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        if ckpt.get("kind") != self.method.kind or changed:
            raise ValueError(f"{path}: cannot resume, config keys {changed or ['kind']} differ from the checkpoint's "
                             f"run (use --no-resume or another run_dir)")
        self.method.check_resumable(ckpt, path)
        self.method.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.method.restore(ckpt)
        self.step = int(ckpt["step"])
        self.metrics = dict(ckpt.get("metrics", {}))
        return self.step

    def _save(self, path: Path) -> None:
        self.writer.flush()  # events up to this step reach the disk before the checkpoint a resume starts from
        save_checkpoint(path, {"kind": self.method.kind, "model": self.method.model.state_dict(),
                               "optimizer": self.optimizer.state_dict(), "step": self.step,
                               "train_config": self.cfg.to_dict(), "metrics": dict(self.metrics),
                               **self.method.checkpoint_state(self.step)})

    # -------------------------------------------------------------------------------------- one step
    def _gradient_step(self, batch) -> dict[str, torch.Tensor]:
        lr = learning_rate(self.cfg, self.step, self.method.total_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        out = self.method.compute_loss(batch, self.step)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.method.model.parameters(), self.cfg.grad_clip or math.inf)
        self.optimizer.step()
        self.step += 1
        return self.method.step_scalars(out, total.detach(), grad_norm)

    def _write(self, scalars: dict[str, float], step: int) -> None:
        for tag, v in scalars.items():
            if not tag.startswith(TAG_PREFIXES):
                raise ValueError(f"tag {tag!r} at step {step} is outside the namespace {', '.join(TAG_PREFIXES)}")
            if not math.isfinite(v):
                raise FloatingPointError(f"non-finite {tag} = {v} at step {step}")
            if self.writer is not None:
                self.writer.add_scalar(tag, v, step)
        self.metrics.update(scalars)

    # -------------------------------------------------------------------------------------- the loop
    def run(self) -> dict:
        """Train (or resume) until the method's total steps, or until ``max_steps`` steps are done if that is
        smaller (a round that reaches it is finished). Returns the method's summary plus step, total_steps,
        run_dir, checkpoint, resumed_from (step or None), metrics (last logged) and wall_s."""
        from torch.utils.tensorboard import SummaryWriter
        from tqdm.auto import tqdm

        method, cfg = self.method, self.cfg
        resumed_from = self._restore()
        total = method.total_steps
        stop = total if self.max_steps is None else min(total, self.max_steps)
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_atomic(self.run_dir / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
            # a resumed run drops what the killed one logged after its checkpoint; a fresh one any earlier record
            self.writer = SummaryWriter(str(self.run_dir), purge_step=self.step + 1 if resumed_from is not None else 0)
        saved = kept = self.step  # the step of the newest last.pt / step_XXXXXXX.pt (on disk if resumed)
        on_disk = resumed_from is not None
        t_start = time.perf_counter()
        bar = tqdm(total=stop, initial=min(self.step, stop), desc=self.desc, unit="step",
                   disable=not self.progress or self.rank != 0)
        window = Window()
        try:
            if resumed_from is None and method.eval_every is not None:
                self._write({**method.evaluate(), **method.log_scalars(0, None)}, 0)
            while self.step < stop:
                batches = method.round(self.step)
                if batches is None:
                    break
                batches, t0 = iter(batches), time.perf_counter()
                for batch in batches:
                    window.add(self._gradient_step(batch), time.perf_counter() - t0)
                    done = self.step
                    bar.update(1)
                    if done % cfg.log_every == 0 or done == stop:
                        self._write({**window.means(self.world), "charts/learning_rate":
                                     self.optimizer.param_groups[0]["lr"], "charts/grad_steps": float(done),
                                     **method.log_scalars(done, window)}, done)
                        bar.set_postfix(loss=f"{self.metrics['losses/total']:.4g}")
                        window = Window()
                    if method.eval_every is not None and (done % method.eval_every == 0 or done == total):
                        self._write(method.evaluate(), done)
                    t0 = time.perf_counter()
                if self.rank == 0:
                    if self.step // cfg.checkpoint_every > saved // cfg.checkpoint_every:
                        self._save(self.checkpoint_path)
                        saved, on_disk = self.step, True
                    if self.keep_every and self.step // self.keep_every > kept // self.keep_every:
                        self._save(self.run_dir / f"step_{self.step:07d}.pt")
                    kept = self.step
            if self.rank == 0 and (saved != self.step or not on_disk):
                self._save(self.checkpoint_path)
            if self.world > 1:
                torch.distributed.barrier()  # no rank tears down while another still runs a collective
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.close()
            method.close()
        return {**method.summary(self.step), "step": self.step, "total_steps": total, "run_dir": str(self.run_dir),
                "checkpoint": str(self.checkpoint_path), "resumed_from": resumed_from, "metrics": dict(self.metrics),
                "wall_s": time.perf_counter() - t_start}
