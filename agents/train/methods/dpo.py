"""DPO as a fine-tuning method (the paper's): :class:`~agents.objectives.DPOLoss` on the preference pairs of
``raft-gym prefs`` (``prefs.dir``; built from the same base checkpoint, checked by SHA-256) plus L_FM on the expert
demo of each pair's context (``expert_fm``; the term is dropped from the total otherwise).

Data. Step s reads the pairs of :class:`agents.data.BatchSchedule` slice s (``batch_size`` pairs) and draws a fresh
cloud of each pair's context with a generator seeded ``derive_seed(seed, s, 0, 1)``; the objective's generator
(expert draws, then the M × B pair draws) is reseeded ``derive_seed(seed, s, 0, 2)``. Length: ``epochs`` ×
⌊pairs / batch_size⌋ or ``max_steps`` steps, or the budget's ``grad_steps``; the reward evaluations are those the
pairs cost (the manifest's count, which must equal a budget's ``reward_evals``). Settings: the ``dpo`` section
(:class:`DPOSettings`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.data import BatchSchedule, derive_seed
from agents.train.config import check_float, check_int, fail
from agents.train.methods.finetuning import FineTuning
from agents.train.pairs import PreferencePairs

__all__ = ["DPOSettings", "DPO"]


@dataclass
class DPOSettings:
    """The ``dpo`` section: ``beta`` (preference strength), ``num_mc`` (Monte Carlo draws of (t, x_0) per pair)."""

    beta: float = 100.0
    num_mc: int = 4

    def __post_init__(self):
        self.beta = check_float("dpo.beta", self.beta, 0.0)
        check_int("dpo.num_mc", self.num_mc, 1)


class DPO(FineTuning):
    """Offline preference tuning on stored pairs (module docstring)."""

    name = "dpo"
    Settings = DPOSettings
    LOSS_TERMS = ("dpo", "fm", "kin")

    @staticmethod
    def check_config(cfg) -> None:
        """The length keys a dpo config needs: exactly one of epochs / max_steps, unless a budget sets it."""
        if cfg.budget is None and (cfg.epochs is None) == (cfg.max_steps is None):
            fail("epochs", f"dpo needs exactly one of epochs / max_steps (or a budget), got {cfg.epochs!r} / "
                           f"{cfg.max_steps!r}")

    def __init__(self, cfg, device: torch.device):
        from agents.objectives import DPOLoss

        super().__init__(cfg, device)
        self.pairs = PreferencePairs(cfg.prefs["dir"])
        self.pairs.check_compatible(self.dataset, self.subset, self.base_sha256)
        if cfg.budget is not None and self.pairs.reward_evals != cfg.budget["reward_evals"]:
            fail("budget.reward_evals", f"the pairs in {cfg.prefs['dir']} cost {self.pairs.reward_evals} reward "
                                        f"evaluations, not the budget's {cfg.budget['reward_evals']} (with "
                                        f"prefs.source demo_goal a pass costs contexts × prefs.samples)")
        s = self.settings
        self.loss = DPOLoss(self.policy, s.beta, s.num_mc, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight,
                            seed=cfg.seed, **self.fm_kwargs())
        self.schedule = BatchSchedule(len(self.pairs), cfg.batch_size, cfg.seed)
        self.total_steps = (cfg.budget["grad_steps"] if cfg.budget is not None else cfg.max_steps
                            if cfg.max_steps is not None else cfg.epochs * self.schedule.steps_per_epoch)
        self.counters["env_reward_evals"] = self.pairs.reward_evals

    def round(self, step: int):
        return None if step >= self.total_steps else self._batches(step)

    def _batches(self, step: int):
        rows = self.schedule.indices(step)
        gen = torch.Generator(device=self.device).manual_seed(derive_seed(self.cfg.seed, step, 0, 1))
        td = self.dataset.batch(self.pairs.index[rows], gen)
        td["winner"] = self.pairs.winner[rows].to(self.device, torch.float32)
        td["loser"] = self.pairs.loser[rows].to(self.device, torch.float32)
        yield td

    def compute_loss(self, batch, step: int) -> dict:
        self.loss.generator.manual_seed(derive_seed(self.cfg.seed, step, 0, 2))
        out = dict(self.loss(batch).items())
        if not self.cfg.expert_fm:  # the expert draws still happen: the pair draws stay those of expert_fm runs
            del out["loss_fm"], out["loss_kin"]
        return out

    def prefs_record(self) -> dict:
        return {"dir": self.cfg.prefs["dir"], "pairs": len(self.pairs), "reward_evals": self.pairs.reward_evals,
                "settings": {k: v for k, v in self.pairs.settings.items() if k != "dataset"}}
