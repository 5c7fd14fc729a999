"""Fine-tuning the pretrained anchor flow with the privileged clearance reward (``raft-gym finetune``): one loop for
DPO (offline, the paper's method), RWR and PPO (online), with identical logging, counters and checkpoints.

Methods (objectives in :mod:`agents.objectives`; all three start from the ``base`` checkpoint, whose frozen copy is
the reference where one is used):

- ``dpo``: :class:`~agents.objectives.DPOLoss` on the pairs of ``raft-gym prefs`` (``prefs.dir``; built from the
  same base checkpoint, checked by SHA-256) plus L_FM on the expert demo of each pair's context; step s reads the
  pairs of :class:`agents.data.BatchSchedule` slice s (``batch_size`` pairs) and a fresh cloud of each context.
- ``rwr`` / ``ppo``: iteration i takes ``batch_size`` training problems (BatchSchedule over the problem subset),
  draws ``group_size`` G samples per problem toward the demo's goal configuration (rwr: the deterministic Euler
  sampler :func:`agents.train.prefs.demo_goal_samples`; ppo: :meth:`~agents.objectives.FlowPPOLoss.sample`, the
  noisy chain), scores them with the env's reward (:class:`agents.train.prefs.RewardScorer`, true scene) and then
  takes gradient steps on minibatches of ``minibatch_problems`` whole groups (:class:`~agents.objectives.RWRLoss`
  / :class:`~agents.objectives.FlowPPOLoss`), plus, with ``expert_fm``, L_FM on the minibatch's expert demos
  (:class:`~agents.objectives.FlowMatchingLoss`), the same anchor term DPO keeps.

Length. Without ``budget``: dpo runs ``epochs`` × ⌊pairs / batch_size⌋ or ``max_steps`` steps; rwr / ppo run
``iterations`` iterations of ``updates_per_iteration`` steps. **Equal-budget mode** ``budget: {reward_evals: R,
grad_steps: S}`` replaces those keys for every method, and every method stops at exactly R evaluations and S
gradient steps: dpo's evaluations are those its pairs cost (the manifest's count, which must equal R: with
``prefs.source: demo_goal`` a pass costs contexts × ``prefs.samples``), rwr / ppo run I = R / (batch_size · G)
iterations (R must be a multiple) and spread the S steps over them (after iteration i, ⌊S (i + 1) / I⌋ steps
are done). ``charts/env_reward_evals`` is the cumulative count of reward evaluations that
fed the learner (dpo: constant, the pairs' cost).

Choices where the paper is silent: the policy stays in eval mode (dropout off) during fine-tuning for all three
methods — DPO's shared (t, x_0) cancellation and PPO's ratio both need a deterministic network (TRL's DPO default);
AdamW at lr 1e-5 (paper), no weight decay, gradient-norm clip 1.0, constant learning rate (optional warm-up /
cosine as in pretraining); online samples go toward the demo's goal configuration (no IK), G per problem.

Randomness: every stream is a function of (seed, step) or (seed, iteration) through
:func:`agents.data.derive_seed` (clouds, flow noise and times, sampler noise, minibatch order). Checkpoints
(``run_dir/last.pt``, atomic) hold the policy, the optimizer and the counters; online methods checkpoint at
iteration ends only (a rollout is never half-used), so a resumed run — after SIGKILL too — reproduces the
uninterrupted one exactly. The checkpoint is a pretraining-format file (``load_model`` reads it) with
``kind: finetune`` and a ``finetune`` section: method, β, base checkpoint path and SHA-256, prefs provenance,
budget, counters.

TensorBoard (``run_dir``), at global step = number of gradient steps done, the same tags for every method:
``losses/total``, ``losses/<term>`` for each summed term (dpo: dpo, fm, kin; rwr: rwr, fm, kin; ppo: objective,
kl, fm, kin; fm / kin only with ``expert_fm``, kin = λ·L_KIN, 0 unless ``use_kin``), ``losses/diag/<name>`` the
objective's detached diagnostics (online methods add rollout_reward_mean / rollout_success_rate /
rollout_feasible_fraction of their samples), ``charts/env_reward_evals``, ``charts/grad_steps``,
``charts/learning_rate`` (means over the last ``log_every`` steps), and from the **monitor** — the same fixed
``monitor.problems`` training contexts × ``monitor.samples`` demo-goal samples (fixed clouds and noise), drawn
with the deterministic sampler before training and every ``monitor.every`` steps — ``charts/reward_mean`` (mean
d_min, m), ``charts/success_rate`` (env info ``success``), ``charts/feasible_fraction`` (no scene / self
collision, within limits) and ``charts/monitor_reward_evals`` (monitoring evaluations, outside the budget).
"""
from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import yaml

from agents.data import BatchSchedule, DemoDataset, derive_seed
from agents.checkpoint import load_checkpoint, load_model, save_checkpoint
from agents.train.common import (DictConfig, add_run_arguments, apply_overrides, check_bool, check_choice,
                                 check_device_name, check_float, check_int, check_mapping, check_optimization,
                                 check_paths, fail, file_sha256, learning_rate, param_groups, read_yaml,
                                 resolve_device, write_text_atomic)
from agents.train.prefs import (SOURCES, DatasetProblems, PreferencePairs, RewardScorer, context_indices,
                                demo_goal_samples, feasible)

__all__ = ["METHODS", "TAGS", "LOSS_TERMS", "FinetuneConfig", "load_config", "finetune", "online_schedule", "main",
           "CHECKPOINT_NAME"]

METHODS = ("dpo", "rwr", "ppo")
CHECKPOINT_NAME = "last.pt"
#: tags every method writes (plus losses/<term> of LOSS_TERMS and losses/diag/<name>)
TAGS = ("losses/total", "charts/reward_mean", "charts/success_rate", "charts/feasible_fraction",
        "charts/env_reward_evals", "charts/grad_steps", "charts/learning_rate", "charts/monitor_reward_evals")
#: the summed loss terms of each method (fm / kin: the expert flow-matching anchor, with ``expert_fm``)
LOSS_TERMS = {"dpo": ("dpo", "fm", "kin"), "rwr": ("rwr", "fm", "kin"), "ppo": ("objective", "kl", "fm", "kin")}
#: keys that may differ between a checkpoint's run and its resumption (they do not change the trajectory)
RUNTIME_KEYS = ("device", "num_threads", "log_every", "checkpoint_every")

PROBLEMS = {"stride": 1, "offset": 0, "limit": None}
PREFS = {"dir": "runs/prefs/default", "source": "planner", "samples": 5, "num_ik": 8, "margin": 0.01, "chunk": 64}
DPO = {"beta": 100.0, "num_mc": 4}
RWR = {"beta": 1.0, "weight_clip": 100.0, "std_eps": 0.01, "num_mc": 1, "normalize_weights": True}
PPO = {"sigma": 0.05, "clip_epsilon": 0.01, "kl_coef": 0.0, "log_prob_reduction": "mean", "advantage_clip": 5.0,
       "std_eps": 0.01}
ENV = {"verify": "spheres", "num_waypoints": 50}
MONITOR = {"every": 50, "problems": 8, "samples": 4}
BUDGET = {"reward_evals": None, "grad_steps": None}


def _default(d: dict):
    return field(default_factory=lambda: copy.deepcopy(d))


@dataclass
class FinetuneConfig(DictConfig):
    """Fine-tuning settings (module docstring; configs/README.md lists them); validated on construction."""

    KIND = "fine-tuning"

    method: str = "dpo"
    base: str = "runs/pretrain/paper/last.pt"
    data: list = field(default_factory=lambda: ["data/demos"])
    expert: str = "global"
    run_dir: str = "runs/finetune/dpo"
    problems: dict = _default(PROBLEMS)
    prefs: dict = _default(PREFS)
    batch_size: int = 16
    epochs: int | None = 1
    max_steps: int | None = None
    iterations: int | None = None
    group_size: int = 8
    updates_per_iteration: int = 1
    minibatch_problems: int | None = None
    budget: dict | None = None
    num_steps: int = 2
    lr: float = 1e-5
    weight_decay: float = 0.0
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    schedule: str = "constant"
    warmup_steps: int = 0
    min_lr: float = 0.0
    grad_clip: float | None = 1.0
    expert_fm: bool = True
    use_kin: bool = False
    kin_weight: float = 1.0
    eps: float = 0.05
    time_distribution: str = "uniform"
    dpo: dict = _default(DPO)
    rwr: dict = _default(RWR)
    ppo: dict = _default(PPO)
    env: dict = _default(ENV)
    monitor: dict = _default(MONITOR)
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    log_every: int = 10
    checkpoint_every: int = 100

    def __post_init__(self):
        from agents.objectives.flow_ppo import LOG_PROB_REDUCTIONS
        from raft_gym.envs.common import VERIFY_MODES

        check_choice("method", self.method, METHODS)
        self.data = check_paths("data", self.data)
        for key in ("base", "run_dir"):
            if not isinstance(getattr(self, key), str) or not getattr(self, key):
                fail(key, f"must be a non-empty path, got {getattr(self, key)!r}")
        check_choice("expert", self.expert, ("global", "hybrid"))
        self.problems = check_mapping("problems", self.problems, PROBLEMS)
        check_int("problems.stride", self.problems["stride"], 1)
        check_int("problems.offset", self.problems["offset"], 0)
        check_int("problems.limit", self.problems["limit"], 1, none=True)
        self.prefs = check_mapping("prefs", self.prefs, PREFS)
        if not isinstance(self.prefs["dir"], str) or not self.prefs["dir"]:
            fail("prefs.dir", f"must be a non-empty path, got {self.prefs['dir']!r}")
        check_choice("prefs.source", self.prefs["source"], SOURCES)
        for key in ("samples", "num_ik", "chunk"):
            check_int(f"prefs.{key}", self.prefs[key], 1)
        self.prefs["margin"] = check_float("prefs.margin", self.prefs["margin"], 0.0)
        for key, lo in (("batch_size", 1), ("group_size", 2), ("updates_per_iteration", 1), ("num_steps", 1),
                        ("seed", 0), ("log_every", 1), ("checkpoint_every", 1)):
            check_int(key, getattr(self, key), lo)
        for key in ("epochs", "max_steps", "iterations", "minibatch_problems", "num_threads"):
            check_int(key, getattr(self, key), 1, none=True)
        if self.minibatch_problems is not None and self.batch_size % self.minibatch_problems:
            fail("minibatch_problems", f"must divide batch_size {self.batch_size}, got {self.minibatch_problems}")
        if self.budget is not None:
            self.budget = check_mapping("budget", self.budget, BUDGET)
            for key in BUDGET:
                check_int(f"budget.{key}", self.budget[key], 1)
        elif self.method == "dpo" and (self.epochs is None) == (self.max_steps is None):
            fail("epochs", f"dpo needs exactly one of epochs / max_steps (or a budget), got {self.epochs!r} / "
                           f"{self.max_steps!r}")
        elif self.method != "dpo" and self.iterations is None:
            fail("iterations", f"{self.method} needs iterations (or a budget)")
        check_optimization(self)
        check_bool("expert_fm", self.expert_fm)
        self.dpo = check_mapping("dpo", self.dpo, DPO)
        self.dpo["beta"] = check_float("dpo.beta", self.dpo["beta"], 0.0)
        check_int("dpo.num_mc", self.dpo["num_mc"], 1)
        self.rwr = check_mapping("rwr", self.rwr, RWR)
        for key in ("beta", "weight_clip", "std_eps"):
            self.rwr[key] = check_float(f"rwr.{key}", self.rwr[key], 0.0)
        check_int("rwr.num_mc", self.rwr["num_mc"], 1)
        check_bool("rwr.normalize_weights", self.rwr["normalize_weights"])
        self.ppo = check_mapping("ppo", self.ppo, PPO)
        if isinstance(self.ppo["sigma"], (list, tuple)):
            self.ppo["sigma"] = [check_float("ppo.sigma", s, 0.0, 1.0) for s in self.ppo["sigma"]]
        else:
            self.ppo["sigma"] = check_float("ppo.sigma", self.ppo["sigma"], 0.0, 1.0)
        for key in ("clip_epsilon", "kl_coef", "advantage_clip", "std_eps"):
            self.ppo[key] = check_float(f"ppo.{key}", self.ppo[key], 0.0)
        check_choice("ppo.log_prob_reduction", self.ppo["log_prob_reduction"], LOG_PROB_REDUCTIONS)
        self.env = check_mapping("env", self.env, ENV)
        check_choice("env.verify", self.env["verify"], VERIFY_MODES)
        check_int("env.num_waypoints", self.env["num_waypoints"], 2)
        self.monitor = check_mapping("monitor", self.monitor, MONITOR)
        for key in MONITOR:
            check_int(f"monitor.{key}", self.monitor[key], 1)
        check_device_name("device", self.device)

    @property
    def beta(self) -> float | None:
        """The method's β (dpo: preference strength, rwr: weight temperature; ppo has none)."""
        return {"dpo": self.dpo["beta"], "rwr": self.rwr["beta"]}.get(self.method)


def load_config(path, overrides: Sequence[str] = ()) -> FinetuneConfig:
    """FinetuneConfig from a YAML file (with ``extends``, :func:`agents.train.common.read_yaml`) and overrides."""
    return FinetuneConfig.from_dict(apply_overrides(read_yaml(path), overrides))


def online_schedule(cfg: FinetuneConfig) -> tuple[int, int]:
    """(iterations I, gradient steps S) of an online method (module docstring, "Length")."""
    per_iteration = cfg.batch_size * cfg.group_size
    if cfg.budget is None:
        return cfg.iterations, cfg.iterations * cfg.updates_per_iteration
    if cfg.budget["reward_evals"] % per_iteration:
        fail("budget.reward_evals", f"{cfg.budget['reward_evals']} is not a multiple of one iteration's "
                                    f"batch_size × group_size = {per_iteration} evaluations")
    return cfg.budget["reward_evals"] // per_iteration, cfg.budget["grad_steps"]


def _steps_after(iteration: int, iterations: int, steps: int) -> int:
    return steps * (iteration + 1) // iterations


# ---------------------------------------------------------------------------------------------- the loop
class _Run:
    """State of one fine-tuning run: data, model, objective, optimizer, counters, writer (see :func:`finetune`)."""

    def __init__(self, cfg: FinetuneConfig):
        from agents.objectives import DPOLoss, FlowMatchingLoss, FlowPPOLoss, RWRLoss

        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.base_sha256 = file_sha256(cfg.base)
        self.policy, base_ckpt = load_model(cfg.base, self.device)   # eval mode: dropout off (module docstring)
        self.model_config = dict(base_ckpt["model_config"])
        mc = self.policy.cfg
        self.dataset = DemoDataset(cfg.data, mc.num_anchors, cfg.expert, mc.num_robot_points, mc.num_obstacle_points,
                                   device=self.device)
        self.problems = DatasetProblems(self.dataset)
        self.scorer = RewardScorer(cfg.env["verify"], cfg.env["num_waypoints"], self.device)
        self.subset = context_indices(len(self.dataset), cfg.problems["stride"], cfg.problems["offset"],
                                      cfg.problems["limit"])
        if not len(self.subset):
            fail("problems", f"selects no demo of the {len(self.dataset)} in {cfg.data}")
        fm_kw = dict(eps=cfg.eps, time_distribution=cfg.time_distribution)
        self.pairs, self.expert_fm = None, None
        if cfg.method == "dpo":
            self.pairs = PreferencePairs(cfg.prefs["dir"])
            self.pairs.check_compatible(self.dataset, self.base_sha256)
            if cfg.budget is not None and self.pairs.reward_evals != cfg.budget["reward_evals"]:
                fail("budget.reward_evals", f"the pairs in {cfg.prefs['dir']} cost {self.pairs.reward_evals} reward "
                                            f"evaluations, not the budget's {cfg.budget['reward_evals']} (with "
                                            f"prefs.source demo_goal a pass costs contexts × prefs.samples)")
            self.loss = DPOLoss(self.policy, cfg.dpo["beta"], cfg.dpo["num_mc"], use_kin=cfg.use_kin,
                                kin_weight=cfg.kin_weight, seed=cfg.seed, **fm_kw)
            self.schedule = BatchSchedule(len(self.pairs), cfg.batch_size, cfg.seed)
            self.iterations = None
            self.total = (cfg.budget["grad_steps"] if cfg.budget is not None else cfg.max_steps
                          if cfg.max_steps is not None else cfg.epochs * self.schedule.steps_per_epoch)
        else:
            if cfg.method == "rwr":
                r = cfg.rwr
                self.loss = RWRLoss(self.policy, r["beta"], r["weight_clip"], r["std_eps"], r["normalize_weights"],
                                    r["num_mc"], seed=cfg.seed, **fm_kw)
            else:
                p = cfg.ppo
                self.loss = FlowPPOLoss(self.policy, p["sigma"], cfg.num_steps, p["clip_epsilon"], p["kl_coef"],
                                        p["log_prob_reduction"], p["advantage_clip"], p["std_eps"], cfg.eps)
            if cfg.expert_fm:
                self.expert_fm = FlowMatchingLoss(self.policy, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight,
                                                  seed=cfg.seed, **fm_kw)
            self.schedule = BatchSchedule(len(self.subset), cfg.batch_size, cfg.seed)
            self.iterations, self.total = online_schedule(cfg)
        self.optimizer = torch.optim.AdamW(param_groups(self.policy, cfg.weight_decay), lr=cfg.lr,
                                           betas=tuple(cfg.betas))
        self.counters = {"grad_steps": 0, "iteration": 0, "env_reward_evals": self.pairs.reward_evals if self.pairs
                         else 0, "monitor_reward_evals": 0}
        self.metrics: dict = {}
        self.data_info = {"num_items": len(self.dataset), "files": [str(p) for p in self.dataset.paths],
                          "file_rows": self.dataset.file_rows}
        self.run_dir = Path(cfg.run_dir)
        self._monitor_inputs = None

    # -------------------------------------------------------------------------------------- checkpoints
    def state(self) -> dict:
        cfg = self.cfg
        prefs = None if self.pairs is None else {"dir": cfg.prefs["dir"], "pairs": len(self.pairs),
                                                 "reward_evals": self.pairs.reward_evals,
                                                 "settings": {k: v for k, v in self.pairs.settings.items()
                                                              if k != "dataset"}}
        return {"kind": "finetune", "model_config": self.model_config, "model": self.policy.state_dict(),
                "optimizer": self.optimizer.state_dict(), "step": self.counters["grad_steps"],
                "counters": dict(self.counters),
                "rng": {"scheme": "derive_seed(seed, step or iteration, 0, stream)", "seed": cfg.seed},
                "train_config": cfg.to_dict(), "data": self.data_info, "metrics": dict(self.metrics),
                "finetune": {"method": cfg.method, "beta": cfg.beta, "base_checkpoint": str(cfg.base),
                             "base_sha256": self.base_sha256, "prefs": prefs, "budget": cfg.budget,
                             "total_grad_steps": self.total, "iterations": self.iterations}}

    def restore(self, path: Path) -> None:
        ckpt = load_checkpoint(path, map_location="cpu")
        old = {k: v for k, v in ckpt.get("train_config", {}).items() if k not in RUNTIME_KEYS}
        new = {k: v for k, v in self.cfg.to_dict().items() if k not in RUNTIME_KEYS}
        changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        if ckpt.get("kind") != "finetune" or changed:
            raise ValueError(f"{path}: cannot resume, config keys {changed or ['kind']} differ from the checkpoint's "
                             f"run (use --no-resume or another run_dir)")
        if ckpt["finetune"]["base_sha256"] != self.base_sha256 or ckpt.get("data") != self.data_info:
            raise ValueError(f"{path}: cannot resume, the base checkpoint or the dataset changed")
        # the policy only: the objective's frozen reference stays the base model
        self.policy.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.counters.update(ckpt["counters"])
        self.metrics = dict(ckpt.get("metrics", {}))

    # -------------------------------------------------------------------------------------- one step
    def gradient_step(self, td, expert_td=None) -> dict[str, float]:
        """One AdamW step on the objective (+ the expert anchor); returns the step's scalars by tag."""
        cfg, step = self.cfg, self.counters["grad_steps"]
        if cfg.method != "ppo":  # DPO / RWR draw (t, x_0) from the objective's generator; PPO draws nothing
            self.loss.generator.manual_seed(derive_seed(cfg.seed, step, 0, 2))
        out = dict(self.loss(td).items())
        if self.expert_fm is not None and expert_td is not None:
            self.expert_fm.generator.manual_seed(derive_seed(cfg.seed, step, 0, 3))
            fm_out = self.expert_fm(expert_td)
            out.update(loss_fm=fm_out["loss_fm"], loss_kin=fm_out["loss_kin"])
        terms = {k[len("loss_"):]: v for k, v in out.items() if k.startswith("loss_")}
        if not cfg.expert_fm:
            terms = {k: v for k, v in terms.items() if k not in ("fm", "kin")}
        lr = learning_rate(cfg, step, self.total)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        total = sum(terms.values())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip or math.inf)
        self.optimizer.step()
        self.counters["grad_steps"] += 1
        scalars = {"losses/total": total.item(), **{f"losses/{k}": v.item() for k, v in terms.items()},
                   "losses/diag/grad_norm": grad_norm.item(), "charts/learning_rate": lr}
        scalars.update({f"losses/diag/{k}": v.item() for k, v in out.items()
                        if not k.startswith("loss_") and v.numel() == 1})
        return scalars

    # -------------------------------------------------------------------------------------- DPO
    def dpo_step(self) -> dict[str, float]:
        cfg, step = self.cfg, self.counters["grad_steps"]
        rows = self.schedule.indices(step)
        gen = torch.Generator(device=self.device).manual_seed(derive_seed(cfg.seed, step, 0, 1))
        td = self.dataset.batch(self.pairs.index[rows], gen)
        td["winner"] = self.pairs.winner[rows].to(self.device, torch.float32)
        td["loser"] = self.pairs.loser[rows].to(self.device, torch.float32)
        return self.gradient_step(td)

    # -------------------------------------------------------------------------------------- online
    def rollout(self, iteration: int):
        """The iteration's problems (B,) dataset indices, their batch and the G samples per problem, scored."""
        from tensordict import TensorDict

        cfg, G = self.cfg, self.cfg.group_size
        idx = torch.as_tensor(self.subset)[self.schedule.indices(iteration)]
        td = self.dataset.batch(idx, torch.Generator(device=self.device).manual_seed(
            derive_seed(cfg.seed, iteration, 0, 1)))
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, iteration, 0, 5))
        points = td["points"].repeat_interleave(G, 0)
        with torch.no_grad():
            if cfg.method == "rwr":
                samples = TensorDict({"anchors": demo_goal_samples(self.policy, td["points"], td["q_start"],
                                                                   td["anchors"][:, -1], G, cfg.num_steps, gen,
                                                                   cfg.eps)}, batch_size=[len(points)])
            else:
                samples = self.loss.sample(points, td["q_start"].repeat_interleave(G, 0),
                                           td["anchors"][:, -1].repeat_interleave(G, 0), gen)
        info = self.scorer.score(samples["anchors"], self.problems.get(idx.cpu().numpy().repeat(G)))
        self.counters["env_reward_evals"] += len(points)
        samples["points"] = points
        samples["reward"] = torch.as_tensor(info["min_clearance"], dtype=torch.float32, device=self.device)
        samples["group"] = torch.arange(len(idx), device=self.device).repeat_interleave(G)
        stats = {"losses/diag/rollout_reward_mean": float(info["min_clearance"].mean()),
                 "losses/diag/rollout_success_rate": float(info["success"].mean()),
                 "losses/diag/rollout_feasible_fraction": float(feasible(info).mean())}
        return td, samples, stats

    def online_steps(self, iteration: int, td, samples, stats: dict):
        """The gradient steps of ``iteration`` on minibatches of whole groups; yields each step's scalars."""
        cfg, G = self.cfg, self.cfg.group_size
        B = len(td)
        mb = cfg.minibatch_problems or B
        order = torch.randperm(B, generator=torch.Generator().manual_seed(derive_seed(cfg.seed, iteration, 0, 4)))
        first = _steps_after(iteration - 1, self.iterations, self.total) if iteration else 0
        for u in range(_steps_after(iteration, self.iterations, self.total) - first):
            chunk = u % (B // mb)
            probs = order[chunk * mb:(chunk + 1) * mb].to(self.device)
            rows = (probs[:, None] * G + torch.arange(G, device=self.device)).flatten()
            batch = samples[rows]
            batch["group"] = torch.arange(mb, device=self.device).repeat_interleave(G)
            expert = td[probs].select("points", "anchors")
            yield {**self.gradient_step(batch, expert), **stats}

    # -------------------------------------------------------------------------------------- monitor
    @torch.no_grad()
    def monitor(self) -> dict[str, float]:
        cfg, m = self.cfg, self.cfg.monitor
        if self._monitor_inputs is None:
            idx = torch.as_tensor(self.subset[:m["problems"]])
            td = self.dataset.batch(idx, torch.Generator(device=self.device).manual_seed(
                derive_seed(cfg.seed, 0x4D4F4E, 1)))
            self._monitor_inputs = (idx, td)
        idx, td = self._monitor_inputs
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, 0x4D4F4E, 2))
        anchors = demo_goal_samples(self.policy, td["points"], td["q_start"], td["anchors"][:, -1], m["samples"],
                                    cfg.num_steps, gen, cfg.eps)
        before = self.scorer.evaluations
        info = self.scorer.score(anchors, self.problems.get(idx.numpy().repeat(m["samples"])))
        self.counters["monitor_reward_evals"] += self.scorer.evaluations - before
        return {"charts/reward_mean": float(info["min_clearance"].mean()),
                "charts/success_rate": float(info["success"].mean()),
                "charts/feasible_fraction": float(feasible(info).mean()),
                "charts/monitor_reward_evals": float(self.counters["monitor_reward_evals"])}


def finetune(cfg: FinetuneConfig, resume: bool = True, max_steps: int | None = None, progress: bool = False) -> dict:
    """Fine-tune (or resume from ``run_dir/last.pt``) until the run's total gradient steps, or until ``max_steps``
    steps are done if that is smaller (online methods finish the iteration that reaches it). Returns a summary:
    method, grad_steps, total_grad_steps, env_reward_evals, iteration, iterations, run_dir, checkpoint,
    resumed_from (step or None), metrics (last logged), wall_s."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 0):
        raise ValueError(f"max_steps must be an int >= 0 or None, got {max_steps!r}")
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    run = _Run(cfg)
    ckpt_path, resumed_from = run.run_dir / CHECKPOINT_NAME, None
    if resume and ckpt_path.exists():
        run.restore(ckpt_path)
        resumed_from = run.counters["grad_steps"]
    start = run.counters["grad_steps"]
    stop = run.total if max_steps is None else min(run.total, max_steps)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run.run_dir / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    # a resumed run drops what the killed one logged after its checkpoint; a fresh one drops any earlier record
    writer = SummaryWriter(str(run.run_dir), purge_step=start + 1 if resumed_from is not None else 0)
    window: dict[str, list[float]] = {}
    last_ckpt = [start]

    def write(scalars: dict, step: int) -> None:
        for tag, v in scalars.items():
            if not math.isfinite(v):
                raise FloatingPointError(f"non-finite {tag} = {v} at step {step}")
            writer.add_scalar(tag, v, step)
        run.metrics.update(scalars)

    def after_step(scalars: dict) -> None:
        done = run.counters["grad_steps"]
        for k, v in scalars.items():
            window.setdefault(k, []).append(v)
        bar.update(1)
        if done % cfg.log_every == 0 or done == run.total:
            means = {k: float(np.mean(v)) for k, v in window.items()}
            means.update({"charts/env_reward_evals": float(run.counters["env_reward_evals"]),
                          "charts/grad_steps": float(done)})
            write(means, done)
            bar.set_postfix(loss=f"{means['losses/total']:.4g}")
            window.clear()
        if done % cfg.monitor["every"] == 0 or done == run.total:
            write(run.monitor(), done)

    def checkpoint(force: bool = False) -> None:
        done = run.counters["grad_steps"]
        if force or done // cfg.checkpoint_every > last_ckpt[0] // cfg.checkpoint_every:
            writer.flush()  # events up to this step reach the disk before the checkpoint a resume starts from
            save_checkpoint(ckpt_path, run.state())
            last_ckpt[0] = done

    t0 = time.perf_counter()
    bar = tqdm(total=stop, initial=min(start, stop), desc=f"finetune {cfg.method}", unit="step", disable=not progress)
    try:
        if resumed_from is None:
            write({**run.monitor(), "charts/env_reward_evals": float(run.counters["env_reward_evals"]),
                   "charts/grad_steps": 0.0}, 0)
        if cfg.method == "dpo":
            while run.counters["grad_steps"] < stop:
                after_step(run.dpo_step())
                checkpoint()
        else:
            while run.counters["iteration"] < run.iterations and run.counters["grad_steps"] < stop:
                it = run.counters["iteration"]
                td, samples, stats = run.rollout(it)
                for scalars in run.online_steps(it, td, samples, stats):
                    after_step(scalars)
                run.counters["iteration"] = it + 1
                checkpoint()
        checkpoint(force=True)
    finally:
        bar.close()
        writer.close()
        run.scorer.close()
    return {"method": cfg.method, "grad_steps": run.counters["grad_steps"], "total_grad_steps": run.total,
            "env_reward_evals": run.counters["env_reward_evals"], "iteration": run.counters["iteration"],
            "iterations": run.iterations, "run_dir": str(run.run_dir), "checkpoint": str(ckpt_path),
            "resumed_from": resumed_from, "metrics": dict(run.metrics), "wall_s": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="raft-gym finetune", description=(
        "Fine-tune a pretrained checkpoint with the privileged clearance reward: dpo (on `raft-gym prefs` pairs), "
        "rwr or ppo (online), from a YAML config (configs/finetune/). Resumes from RUN_DIR/last.pt by default."))
    p.add_argument("--method", choices=METHODS, default=None,
                   help="objective (overrides the config's method; default config configs/finetune/<method>.yaml)")
    p.add_argument("--config", default=None, help="YAML config (may 'extends:' another)")
    add_run_arguments(p, "dpo.beta=20", steps="gradient steps")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config = args.config
    if config is None:
        if args.method is None:
            parser.error("give --config or --method (which reads configs/finetune/<method>.yaml)")
        config = f"configs/finetune/{args.method}.yaml"
    overrides = [*args.overrides, *([f"method={args.method}"] if args.method else []),
                 *([f"device={args.device}"] if args.device else [])]
    try:
        cfg = load_config(config, overrides)
        s = finetune(cfg, resume=args.resume, max_steps=args.max_steps, progress=args.progress)
    except (ValueError, FileNotFoundError) as e:
        print(f"raft-gym finetune: error: {e}", file=sys.stderr)
        return 2
    m = s["metrics"]
    print(f"{s['method']}: {s['grad_steps']}/{s['total_grad_steps']} gradient steps, {s['env_reward_evals']} reward "
          f"evaluations in {s['wall_s']:.1f} s; loss {m.get('losses/total', float('nan')):.4g}, monitor reward "
          f"{m.get('charts/reward_mean', float('nan')):.4g} m; checkpoint {s['checkpoint']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
