"""Fine-tuning the pretrained anchor flow with the privileged clearance reward (``raft-gym finetune``): DPO (offline,
the paper's method), RWR and PPO (online), run by the one loop :class:`agents.train.trainer.Trainer` with identical
logging, counters and checkpoints.

Methods: the config's ``method`` key names one of :data:`agents.train.methods.FINETUNE_METHODS` (a registry
lookup): :class:`~agents.train.methods.dpo.DPO` (pairs of ``raft-gym prefs``), :class:`~agents.train.methods.online.RWR`
and :class:`~agents.train.methods.online.PPO` (online rollouts), or a method of the user's own, registered by a
module the ``plugins`` key names (:mod:`agents.train.methods.registry`, docs/custom_method.md); each reads its own
config section (the top-level key of its name: a small settings dataclass of the method) and checks its own length
keys. All start from the ``base`` checkpoint, whose frozen copy is the reference where one is used.

Length. Without ``budget``: dpo runs ``epochs`` × ⌊pairs / batch_size⌋ or ``max_steps`` steps; rwr / ppo run
``iterations`` iterations of ``updates_per_iteration`` steps. **Equal-budget mode** ``budget: {reward_evals: R,
grad_steps: S}`` replaces those keys for every method, and every method stops at exactly R evaluations and S
gradient steps: dpo's evaluations are those its pairs cost (the manifest's count, which must equal R: with
``prefs.source: demo_goal`` a pass costs contexts × ``prefs.samples``), rwr / ppo run I = R / (batch_size · G)
iterations (R must be a multiple) and spread the S steps over them. ``charts/env_reward_evals`` is the cumulative
count of reward evaluations that fed the learner (dpo: constant, the pairs' cost).

Choices where the paper is silent: the policy stays in eval mode (dropout off) for all three methods; AdamW at lr
1e-5 (paper), no weight decay, gradient-norm clip 1.0, constant learning rate (optional warm-up / cosine as in
pretraining); online samples go toward the demo's goal configuration (no IK), G per problem.

Randomness: every stream is a function of (seed, step) or (seed, iteration) through
:func:`agents.data.derive_seed` (the methods' modules list them). Checkpoints (``run_dir/last.pt``, atomic) hold
the policy, the optimizer and the counters; online methods checkpoint at iteration ends only, so a resumed run —
after SIGKILL too — reproduces the uninterrupted one exactly. The checkpoint is a pretraining-format file
(``load_model`` reads it) with ``kind: finetune`` and a ``finetune`` section: method, β, base checkpoint path and
SHA-256, prefs provenance, budget, counters. Tags: :data:`TAGS` plus ``losses/<term>`` of :data:`LOSS_TERMS` and
``losses/diag/<name>`` (:mod:`agents.train.methods.finetuning`).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from dataclasses import asdict, dataclass, field
from typing import Sequence

import torch

from agents.train.common import add_run_arguments, resolve_device
from agents.train.config import (DictConfig, apply_overrides, check_bool, check_choice, check_device_name, check_float,
                                 check_int, check_mapping, check_optimization, check_paths, fail, read_yaml)
from agents.train.methods import BUILTIN_METHODS, FINETUNE_METHODS, load_plugins
from agents.train.methods.finetuning import TAGS, settings_section
from agents.train.pairs import SOURCES
from agents.train.trainer import CHECKPOINT_NAME, Trainer

__all__ = ["METHODS", "TAGS", "LOSS_TERMS", "FinetuneConfig", "load_config", "finetune", "main", "CHECKPOINT_NAME"]

#: the built-in methods (a plugin's are in FINETUNE_METHODS once its module is imported)
METHODS = BUILTIN_METHODS
#: the summed loss terms of each built-in method (fm / kin: the expert flow-matching anchor, with ``expert_fm``)
LOSS_TERMS = {name: FINETUNE_METHODS[name].LOSS_TERMS for name in METHODS}

PROBLEMS = {"stride": 1, "offset": 0, "limit": None}
PREFS = {"dir": "runs/prefs/default", "source": "planner", "samples": 5, "num_ik": 8, "margin": 0.01, "pairs": 1,
         "chunk": 64}
ENV = {"verify": "spheres", "num_waypoints": 50, "reward": "clearance"}
MONITOR = {"every": 50, "problems": 8, "samples": 4}
BUDGET = {"reward_evals": None, "grad_steps": None}


def _default(d: dict):
    return field(default_factory=lambda: copy.deepcopy(d))


def _settings_default(name: str):
    return field(default_factory=lambda: asdict(FINETUNE_METHODS[name].Settings()))


@dataclass
class FinetuneConfig(DictConfig):
    """Fine-tuning settings (module docstring; configs/README.md lists them); validated on construction.

    ``plugins``: modules (dotted names or ``.py`` paths) imported first, registering methods of their own;
    ``sections``: the settings sections of such methods by name — in a YAML file (:meth:`from_dict`,
    :meth:`to_dict`) they are top-level keys like ``dpo:``; the selected method's is filled with its defaults."""

    KIND = "fine-tuning"
    #: keys that may differ between a checkpoint's run and its resumption (they do not change the trajectory)
    RUNTIME_KEYS = ("device", "num_threads", "log_every", "checkpoint_every")

    method: str = "dpo"
    plugins: list = field(default_factory=list)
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
    dpo: dict = _settings_default("dpo")
    rwr: dict = _settings_default("rwr")
    ppo: dict = _settings_default("ppo")
    sections: dict = field(default_factory=dict)
    env: dict = _default(ENV)
    monitor: dict = _default(MONITOR)
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    log_every: int = 10
    checkpoint_every: int = 100

    def __post_init__(self):
        from raft_gym.engine import REWARD_MODES, VERIFY_MODES

        if not isinstance(self.plugins, list) or not all(isinstance(p, str) and p for p in self.plugins):
            fail("plugins", f"must be a list of module names or .py paths, got {self.plugins!r}")
        load_plugins(self.plugins)
        if self.method not in FINETUNE_METHODS:
            fail("method", f"must be one of {sorted(FINETUNE_METHODS)}, got {self.method!r} (a method of your own: "
                           "name the module that registers it in plugins, docs/custom_method.md)")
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
        for key in ("samples", "num_ik", "pairs", "chunk"):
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
        FINETUNE_METHODS[self.method].check_config(self)
        check_optimization(self)
        check_bool("expert_fm", self.expert_fm)
        for name in METHODS:  # every built-in section, so a typo fails whatever the method
            setattr(self, name, asdict(settings_section(name, getattr(self, name), FINETUNE_METHODS[name].Settings)))
        self._check_sections()
        self.env = check_mapping("env", self.env, ENV)
        check_choice("env.verify", self.env["verify"], VERIFY_MODES)
        check_choice("env.reward", self.env["reward"], REWARD_MODES)
        check_int("env.num_waypoints", self.env["num_waypoints"], 2)
        self.monitor = check_mapping("monitor", self.monitor, MONITOR)
        for key in MONITOR:
            check_int(f"monitor.{key}", self.monitor[key], 1)
        check_device_name("device", self.device)


    def _check_sections(self) -> None:
        """Each plugin section validated by its method's Settings (the selected method's always present)."""
        if not isinstance(self.sections, dict):
            fail("sections", f"must be a mapping of method name to settings, got {self.sections!r}")
        unknown = sorted(k for k in self.sections if k not in FINETUNE_METHODS or k in METHODS)
        if unknown:
            fail(unknown[0], "is neither a config key nor the name of a method registered by a plugin")
        if self.method not in METHODS and self.method in {f.name for f in dataclasses.fields(self)}:
            fail("method", f"the method's name {self.method!r} is a config key: register it under another name")
        names = set(self.sections) | ({self.method} - set(METHODS))
        self.sections = {name: asdict(settings_section(name, self.sections.get(name), FINETUNE_METHODS[name].Settings))
                         for name in sorted(names)}

    def section(self, name: str):
        """The settings section of method ``name`` (a mapping, or None for a plugin's defaults)."""
        return getattr(self, name) if name in METHODS else self.sections.get(name)

    @classmethod
    def from_dict(cls, d: dict):
        """As :meth:`DictConfig.from_dict`, with the ``plugins`` imported first and the top-level sections of their
        methods moved into ``sections``."""
        if isinstance(d, dict) and isinstance(d.get("plugins"), list):
            load_plugins([p for p in d["plugins"] if isinstance(p, str)])
            fields = {f.name for f in dataclasses.fields(cls)}
            moved = {k: v for k, v in d.items() if k not in fields and k in FINETUNE_METHODS}
            if moved:
                d = {**{k: v for k, v in d.items() if k not in moved}, "sections": {**d.get("sections", {}), **moved}}
        return super().from_dict(d)

    def to_dict(self) -> dict:
        """The config as a YAML mapping: the plugin sections as top-level keys (what :meth:`from_dict` reads); no
        ``plugins`` key when there is none, so runs from before plugins existed still resume."""
        d = super().to_dict()
        sections = d.pop("sections")
        if not d["plugins"]:
            del d["plugins"]
        return {**d, **sections}


def load_config(path, overrides: Sequence[str] = ()) -> FinetuneConfig:
    """FinetuneConfig from a YAML file (with ``extends``, :func:`agents.train.config.read_yaml`) and overrides."""
    return FinetuneConfig.from_dict(apply_overrides(read_yaml(path), overrides))


def finetune(cfg: FinetuneConfig, resume: bool = True, max_steps: int | None = None, progress: bool = False) -> dict:
    """Fine-tune (or resume from ``run_dir/last.pt``) until the run's total gradient steps, or until ``max_steps``
    steps are done if that is smaller (online methods finish the iteration that reaches it). Returns a summary:
    method, grad_steps, total_grad_steps, env_reward_evals, iteration, iterations, run_dir, checkpoint,
    resumed_from (step or None), metrics (last logged), wall_s."""
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    method = FINETUNE_METHODS[cfg.method](cfg, resolve_device(cfg.device))
    s = Trainer(cfg, method, resume=resume, max_steps=max_steps, progress=progress, desc=f"finetune {cfg.method}").run()
    return {k: s[k] for k in ("method", "grad_steps", "total_grad_steps", "env_reward_evals", "iteration",
                              "iterations", "run_dir", "checkpoint", "resumed_from", "metrics", "wall_s")}


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="raft-gym finetune", description=(
        "Fine-tune a pretrained checkpoint with the privileged clearance reward: dpo (on `raft-gym prefs` pairs), "
        "rwr or ppo (online), from a YAML config (configs/finetune/). Resumes from RUN_DIR/last.pt by default."))
    p.add_argument("--method", default=None, help=f"objective: {', '.join(METHODS)} or a plugin's (overrides the "
                   "config's method; default config configs/finetune/<method>.yaml)")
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
