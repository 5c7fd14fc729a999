"""What every fine-tuning method shares: the pretrained policy, the training problems, the privileged scorer, the
counters and the monitor (the evaluation hook), and the tags and checkpoint section they write.

The policy is the ``base`` checkpoint, kept in eval mode (dropout off) for every method: DPO's shared (t, x_0)
cancellation and PPO's ratio both need a deterministic network (TRL's DPO default). The problems are the
``problems`` subset (stride / offset / limit) of the ``data`` demos.

Tags, at global step = gradient steps done, one namespace for every method (:data:`TAGS`, so runs overlay in one
TensorBoard view): ``losses/total``, ``losses/<term>`` for each summed term, ``losses/diag/<name>`` the
objective's detached diagnostics (a diagnostic that repeats a summed term is not logged twice), ``charts/grad_norm``
(window means), ``charts/env_reward_evals`` (the budget: cumulative reward evaluations = environment steps that fed
the learner), ``charts/grad_steps``, ``charts/learning_rate``, and from the **monitor** — the same fixed
``monitor.problems`` training contexts × ``monitor.samples`` demo-goal samples (fixed clouds and noise), drawn with
the deterministic sampler before training and every ``monitor.every`` steps — ``charts/reward_mean`` (mean env
reward), ``charts/success_rate`` (env info ``success``), ``charts/feasible_fraction`` (no scene / self collision,
within limits), ``charts/action_drift`` (rad: RMS over the samples' interior anchors and joints of the policy's
samples minus the base policy's, same inputs and noise; 0 before training) and ``charts/monitor_reward_evals``
(monitoring evaluations, outside the budget). A method's ``compute_loss`` may return full ``charts/<name>`` tags
too (the online methods' rollout statistics).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from agents.checkpoint import load_model
from agents.data import DemoDataset, derive_seed
from raft_gym.files import sha256_file
from agents.train.config import check_mapping, fail
from agents.train.rewards import DatasetProblems, RewardScorer, context_indices, demo_goal_samples
from raft_gym import engine

__all__ = ["TAGS", "settings_section", "FineTuning"]

#: tags every fine-tuning method writes (plus losses/<term> of its LOSS_TERMS and losses/diag/<name>)
TAGS = ("losses/total", "charts/grad_norm", "charts/learning_rate", "charts/grad_steps", "charts/env_reward_evals",
        "charts/reward_mean", "charts/success_rate", "charts/feasible_fraction", "charts/action_drift",
        "charts/monitor_reward_evals")


def settings_section(key: str, value, settings_cls):
    """``settings_cls`` (a dataclass validating itself) from the config mapping ``value`` of section ``key``
    (None: the defaults); ValueError naming ``key`` on a non-mapping or unknown sub-keys."""
    return settings_cls(**check_mapping(key, value, dataclasses.asdict(settings_cls())))


class FineTuning:
    """Base of the fine-tuning methods (module docstring): ``cfg`` a FinetuneConfig, ``device`` a torch device.
    Subclasses set ``name``, ``LOSS_TERMS``, ``Settings`` (the dataclass of their config section ``name``), ``loss``,
    ``total_steps`` and ``iterations``, and implement ``check_config``, ``round`` and ``compute_loss``."""

    kind = "finetune"
    distributed = False
    #: the registry name, also the config section of the method's settings (``dpo``, ``rwr``, ``ppo``)
    name = ""
    LOSS_TERMS: tuple = ()

    def __init__(self, cfg, device: torch.device):
        self.cfg, self.device = cfg, device
        self.base_sha256 = sha256_file(cfg.base)
        self.policy, base_ckpt = load_model(cfg.base, device)   # eval mode: dropout off (module docstring)
        self.model = self.policy
        self.model_config = dict(base_ckpt["model_config"])
        mc = self.policy.cfg
        self.dataset = DemoDataset(cfg.data, mc.num_anchors, cfg.expert, mc.num_robot_points, mc.num_obstacle_points,
                                   device=device)
        self.problems = DatasetProblems(self.dataset)
        self.scorer = RewardScorer(cfg.env["verify"], cfg.env["num_waypoints"], device, cfg.env["reward"])
        self.subset = context_indices(len(self.dataset), cfg.problems["stride"], cfg.problems["offset"],
                                      cfg.problems["limit"])
        if not len(self.subset):
            fail("problems", f"selects no demo of the {len(self.dataset)} in {cfg.data}")
        self.settings = settings_section(self.name, cfg.section(self.name), self.Settings)
        self.counters = {"iteration": 0, "env_reward_evals": 0, "monitor_reward_evals": 0}
        self.data_info = {"num_items": len(self.dataset), "files": [str(p) for p in self.dataset.paths],
                          "file_rows": self.dataset.file_rows}
        self.eval_every = cfg.monitor["every"]
        self.iterations = None
        self._monitor_inputs = self._monitor_batch()
        self._base_samples = self._monitor_samples()  # before any resume: the base policy's

    @property
    def beta(self) -> float | None:
        """The method's β recorded in the checkpoint (None: it has none)."""
        return getattr(self.settings, "beta", None)

    def fm_kwargs(self) -> dict:
        """The flow-matching settings every objective takes from the config."""
        return {"eps": self.cfg.eps, "time_distribution": self.cfg.time_distribution}

    # -------------------------------------------------------------------------------------- logging
    def step_scalars(self, out, total: torch.Tensor, grad_norm: torch.Tensor) -> dict[str, torch.Tensor]:
        """In float64, the exact values of the float32 tensors (the window's means are then those of the floats)."""
        scalars = {"losses/total": total.double(),
                   **{f"losses/{k[len('loss_'):]}": v.detach().double() for k, v in out.items()
                      if k.startswith("loss_")},
                   "charts/grad_norm": grad_norm.double()}
        for k, v in out.items():
            v = torch.as_tensor(v).detach()
            if k.startswith("charts/"):
                scalars[k] = v.double().reshape(())
            elif not k.startswith("loss_") and f"loss_{k}" not in out and v.numel() == 1:
                scalars[f"losses/diag/{k}"] = v.double().reshape(())
        return scalars

    def log_scalars(self, step: int, window) -> dict[str, float]:
        return {"charts/env_reward_evals": float(self.counters["env_reward_evals"])}

    def _monitor_batch(self):
        """The monitor's fixed contexts: their dataset indices and a batch with fixed clouds."""
        idx = torch.as_tensor(self.subset[:self.cfg.monitor["problems"]])
        return idx, self.dataset.batch(idx, torch.Generator(device=self.device).manual_seed(
            derive_seed(self.cfg.seed, 0x4D4F4E, 1)))

    @torch.no_grad()
    def _monitor_samples(self) -> torch.Tensor:
        """The policy's demo-goal samples of the monitor's contexts, from fixed noise."""
        cfg, (_, td) = self.cfg, self._monitor_inputs
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, 0x4D4F4E, 2))
        return demo_goal_samples(self.policy, td["points"], td["q_start"], td["anchors"][:, -1],
                                 cfg.monitor["samples"], cfg.num_steps, gen, cfg.eps)

    def evaluate(self) -> dict[str, float]:
        """The monitor (module docstring)."""
        idx = self._monitor_inputs[0]
        anchors = self._monitor_samples()
        before = self.scorer.evaluations
        info = self.scorer.score(anchors, self.problems.get(idx.numpy().repeat(self.cfg.monitor["samples"])))
        self.counters["monitor_reward_evals"] += self.scorer.evaluations - before
        drift = (anchors - self._base_samples)[:, 1:-1].square().mean().sqrt()
        return {"charts/reward_mean": float(info["reward"].mean()),
                "charts/success_rate": float(info["success"].mean()),
                "charts/feasible_fraction": float(engine.feasible(info).mean()),
                "charts/action_drift": float(drift),
                "charts/monitor_reward_evals": float(self.counters["monitor_reward_evals"])}

    # -------------------------------------------------------------------------------------- checkpoints
    def prefs_record(self) -> dict | None:
        """The preference pairs' provenance for the checkpoint (None: the method uses none)."""
        return None

    def checkpoint_state(self, step: int) -> dict:
        cfg = self.cfg
        return {"model_config": self.model_config, "counters": {"grad_steps": step, **self.counters},
                "rng": {"scheme": "derive_seed(seed, step or iteration, 0, stream)", "seed": cfg.seed},
                "data": self.data_info,
                "finetune": {"method": self.name, "beta": self.beta, "base_checkpoint": str(cfg.base),
                             "base_sha256": self.base_sha256, "prefs": self.prefs_record(), "budget": cfg.budget,
                             "total_grad_steps": self.total_steps, "iterations": self.iterations}}

    def check_resumable(self, ckpt: dict, path: Path) -> None:
        if ckpt["finetune"]["base_sha256"] != self.base_sha256 or ckpt.get("data") != self.data_info:
            raise ValueError(f"{path}: cannot resume, the base checkpoint or the dataset changed")

    def restore(self, ckpt: dict) -> None:
        """Counters only: the objective's frozen reference stays the base model."""
        self.counters.update({k: v for k, v in ckpt["counters"].items() if k != "grad_steps"})

    def summary(self, step: int) -> dict:
        return {"method": self.name, "grad_steps": step, "total_grad_steps": self.total_steps,
                "env_reward_evals": self.counters["env_reward_evals"], "iteration": self.counters["iteration"],
                "iterations": self.iterations}

    def close(self) -> None:
        self.scorer.close()
