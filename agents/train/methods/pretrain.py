"""Flow pretraining as a training method: :class:`~agents.objectives.FlowMatchingLoss` (L_FM + λ L_KIN) on
expert demonstration batches (``raft-gym pretrain``; the loop is :class:`agents.train.trainer.Trainer`).

Data. Step s takes the indices of :class:`agents.data.BatchSchedule` slice s (rank r of a DDP group its slice of
the global batch) and draws each demo's point cloud from a generator seeded ``derive_seed(seed, s, r, 1)``. The
loss's noise / time generator is reseeded ``derive_seed(seed, s, r, 2)`` and torch's global generator (dropout:
the model trains in train mode) ``derive_seed(seed, s, r, 3)``: every random stream of a step is a function of
(seed, s, rank), so a checkpoint needs only the model, the optimizer and s for a resumed run to reproduce the
uninterrupted one bit for bit, on any number of ranks. Initial weights: ``derive_seed(seed, 0x1417)`` (the same
on every rank). Under DDP the loss module is wrapped in DistributedDataParallel.

Tags (:data:`TAGS`): ``losses/total``, ``losses/fm``, ``losses/kin`` (λ·L_KIN), ``losses/anchor_error/<i>``,
``charts/grad_norm``, ``charts/t_mean`` (window means over all ranks), ``charts/learning_rate``,
``charts/grad_steps``, ``charts/samples_per_s``, ``charts/epoch`` and ``charts/data_time_fraction`` (share of the
window spent making batches).
"""
from __future__ import annotations

from pathlib import Path

import torch

from agents.data import BatchSchedule, DemoDataset, derive_seed

__all__ = ["TAGS", "FlowPretraining"]

TAGS = ("losses/total", "losses/fm", "losses/kin", "charts/learning_rate", "charts/grad_steps", "charts/samples_per_s",
        "charts/epoch", "charts/grad_norm", "charts/t_mean", "charts/data_time_fraction")


class FlowPretraining:
    """The pretraining method of a :class:`agents.train.pretrain.PretrainConfig` on ``device`` (module docstring);
    ``world`` / ``rank`` of the DDP group."""

    kind = "pretrain"
    distributed = True
    eval_every = None

    def __init__(self, cfg, device: torch.device, world: int = 1, rank: int = 0):
        from agents.models.anchor_flow import AnchorFlowModel
        from agents.objectives.flow_matching import FlowMatchingLoss

        if cfg.batch_size % world:
            raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {world} DDP ranks")
        self.cfg, self.device, self.world, self.rank = cfg, device, world, rank
        self.model_config = cfg.model_config()
        mc = self.model_config
        self.dataset = DemoDataset(cfg.data, mc.num_anchors, cfg.expert, mc.num_robot_points, mc.num_obstacle_points,
                                   cfg.target_points, device=device, limit=cfg.data_limit)
        self.data_info = {"num_items": len(self.dataset), "files": [str(p) for p in self.dataset.paths],
                          "file_rows": self.dataset.file_rows}
        self.schedule = BatchSchedule(len(self.dataset), cfg.batch_size, cfg.seed)
        self.total_steps = cfg.max_steps if cfg.max_steps is not None else cfg.epochs * self.schedule.steps_per_epoch
        init = torch.Generator().manual_seed(derive_seed(cfg.seed, 0x1417))  # the same initial weights on every rank
        self.model = AnchorFlowModel(mc, generator=init).to(device)
        self.loss = FlowMatchingLoss(self.model, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight, eps=cfg.eps,
                                     time_distribution=cfg.time_distribution, seed=cfg.seed).to(device)
        self.train_module = self.loss
        if world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.train_module = DistributedDataParallel(self.loss, device_ids=[device.index] if device.type == "cuda"
                                                        else None)
        self.model.train()

    # -------------------------------------------------------------------------------------- data and loss
    def round(self, step: int):
        return None if step >= self.total_steps else self._batches(step)

    def _batches(self, step: int):
        per_rank = self.cfg.batch_size // self.world
        idx = self.schedule.indices(step)[self.rank * per_rank:(self.rank + 1) * per_rank]
        gen = torch.Generator(device=self.device).manual_seed(derive_seed(self.cfg.seed, step, self.rank, 1))
        yield self.dataset.batch(idx, gen)

    def compute_loss(self, batch, step: int):
        self.loss.generator.manual_seed(derive_seed(self.cfg.seed, step, self.rank, 2))
        torch.manual_seed(derive_seed(self.cfg.seed, step, self.rank, 3))
        return self.train_module(batch)

    # -------------------------------------------------------------------------------------- logging
    def step_scalars(self, out, total: torch.Tensor, grad_norm: torch.Tensor) -> dict[str, torch.Tensor]:
        scalars = {"losses/total": total, "losses/fm": out["loss_fm"].detach(), "losses/kin": out["loss_kin"].detach(),
                   "charts/grad_norm": grad_norm.to(total.device), "charts/t_mean": out["t_mean"].to(total.dtype)}
        errors = out["anchor_error"].to(total.dtype)
        scalars.update({f"losses/anchor_error/{i}": e for i, e in enumerate(errors)})
        return scalars

    def log_scalars(self, step: int, window) -> dict[str, float]:
        wall = window.wall_s
        return {"charts/samples_per_s": window.steps * self.cfg.batch_size / wall,
                "charts/epoch": step / self.schedule.steps_per_epoch, "charts/data_time_fraction": window.data_s / wall}

    def evaluate(self) -> dict[str, float]:
        return {}

    # -------------------------------------------------------------------------------------- checkpoints
    def checkpoint_state(self, step: int) -> dict:
        return {"model_config": self.model_config.to_dict(), "epoch": step // self.schedule.steps_per_epoch,
                "rng": {"scheme": "derive_seed(seed, step, rank, stream)", "seed": self.cfg.seed},
                "data": self.data_info}

    def check_resumable(self, ckpt: dict, path: Path) -> None:
        if ckpt.get("data", {}).get("num_items") != self.data_info["num_items"]:
            raise ValueError(f"{path}: cannot resume, the dataset has {self.data_info['num_items']} demos but the run "
                             f"had {ckpt.get('data', {}).get('num_items')} (use the same data, --no-resume or another "
                             f"run_dir)")

    def restore(self, ckpt: dict) -> None:
        pass

    def summary(self, step: int) -> dict:
        return {"epoch": step / self.schedule.steps_per_epoch, "num_demos": len(self.dataset)}

    def close(self) -> None:
        self.train_module = None  # DDP's reducer goes before its process group (tearing it down after can hang)
