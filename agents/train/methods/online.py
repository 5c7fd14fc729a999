"""The online fine-tuning methods, RWR and PPO: rollouts of the policy's own samples, scored by the env engine, then
gradient steps on minibatches of whole groups, plus (``expert_fm``) L_FM on the minibatch's expert demos
(:class:`~agents.objectives.FlowMatchingLoss`, the anchor term DPO keeps).

Iteration i (one round of the trainer: checkpoints fall between iterations, so a rollout is never half-used) takes
``batch_size`` training problems (BatchSchedule over the problem subset; clouds seeded ``derive_seed(seed, i, 0,
1)``), draws ``group_size`` G samples per problem toward the demo's goal configuration from a generator seeded
``derive_seed(seed, i, 0, 5)`` (:class:`RWR`: the deterministic Euler sampler
:func:`agents.train.rewards.demo_goal_samples`; :class:`PPO`: the noisy chain
:meth:`~agents.objectives.FlowPPOLoss.sample`), scores them with the env's reward and takes its gradient steps
on minibatches of ``minibatch_problems`` whole groups in the order of ``derive_seed(seed, i, 0, 4)``. Step s
reseeds the objective's generator (RWR) ``derive_seed(seed, s, 0, 2)`` and the expert term's
``derive_seed(seed, s, 0, 3)``. The rollout's statistics are tagged :data:`ROLLOUT_TAGS` (mean env reward,
success rate, feasible fraction of the iteration's samples; window means).

Length (:func:`online_schedule`). Without ``budget``: ``iterations`` iterations of ``updates_per_iteration``
steps. With ``budget: {reward_evals: R, grad_steps: S}``: I = R / (batch_size · G) iterations (R must be a
multiple) and the S steps spread over them (after iteration i, ⌊S (i + 1) / I⌋ steps are done).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from agents.data import BatchSchedule, derive_seed
from agents.train.config import check_bool, check_choice, check_float, check_int, fail
from agents.train.methods.finetuning import FineTuning
from agents.train.rewards import demo_goal_samples
from raft_gym import engine

__all__ = ["ROLLOUT_TAGS", "online_schedule", "RWRSettings", "PPOSettings", "OnlineFineTuning", "RWR", "PPO"]

#: tags every online method adds to agents.train.methods.finetuning.TAGS
ROLLOUT_TAGS = ("charts/rollout_reward_mean", "charts/rollout_success_rate", "charts/rollout_feasible_fraction")


def online_schedule(cfg) -> tuple[int, int]:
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


class OnlineFineTuning(FineTuning):
    """Rollout, scoring and minibatching of the online methods (module docstring); subclasses implement
    ``build_loss`` (and ``seed_objective`` when their objective draws noise) and may override ``sample`` (by
    default the deterministic Euler sampler toward the demo's goal)."""

    @staticmethod
    def check_config(cfg) -> None:
        """An online config needs iterations, unless a budget sets the length."""
        if cfg.budget is None and cfg.iterations is None:
            fail("iterations", f"{cfg.method} needs iterations (or a budget)")

    def __init__(self, cfg, device: torch.device):
        from agents.objectives import FlowMatchingLoss

        super().__init__(cfg, device)
        self.loss = self.build_loss()
        self.expert_fm = None
        if cfg.expert_fm:
            self.expert_fm = FlowMatchingLoss(self.policy, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight,
                                              seed=cfg.seed, **self.fm_kwargs())
        self.schedule = BatchSchedule(len(self.subset), cfg.batch_size, cfg.seed)
        self.iterations, self.total_steps = online_schedule(cfg)

    def round(self, step: int):
        it = self.counters["iteration"]
        return None if it >= self.iterations else self._batches(it)

    def rollout(self, iteration: int):
        """The iteration's problems' batch, their G scored samples each and the rollout statistics."""
        cfg, G = self.cfg, self.cfg.group_size
        idx = torch.as_tensor(self.subset)[self.schedule.indices(iteration)]
        td = self.dataset.batch(idx, torch.Generator(device=self.device).manual_seed(
            derive_seed(cfg.seed, iteration, 0, 1)))
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, iteration, 0, 5))
        points = td["points"].repeat_interleave(G, 0)
        with torch.no_grad():
            samples = self.sample(td, points, gen)
        info = self.scorer.score(samples["anchors"], self.problems.get(idx.cpu().numpy().repeat(G)))
        self.counters["env_reward_evals"] += len(points)
        samples["points"] = points
        samples["reward"] = torch.as_tensor(info["reward"], dtype=torch.float32, device=self.device)
        samples["group"] = torch.arange(len(idx), device=self.device).repeat_interleave(G)
        stats = (info["reward"].mean(), info["success"].mean(), engine.feasible(info).mean())
        return td, samples, {k: torch.tensor(float(v), dtype=torch.float64) for k, v in zip(ROLLOUT_TAGS, stats)}

    def _batches(self, iteration: int):
        """The gradient-step batches of ``iteration``: (samples of whole groups, their expert demos, stats)."""
        td, samples, stats = self.rollout(iteration)
        cfg, G, B = self.cfg, self.cfg.group_size, len(td)
        mb = cfg.minibatch_problems or B
        order = torch.randperm(B, generator=torch.Generator().manual_seed(derive_seed(cfg.seed, iteration, 0, 4)))
        first = _steps_after(iteration - 1, self.iterations, self.total_steps) if iteration else 0
        for u in range(_steps_after(iteration, self.iterations, self.total_steps) - first):
            chunk = u % (B // mb)
            probs = order[chunk * mb:(chunk + 1) * mb].to(self.device)
            rows = (probs[:, None] * G + torch.arange(G, device=self.device)).flatten()
            batch = samples[rows]
            batch["group"] = torch.arange(mb, device=self.device).repeat_interleave(G)
            yield batch, td[probs].select("points", "anchors"), stats
        self.counters["iteration"] = iteration + 1

    def sample(self, td, points: torch.Tensor, generator: torch.Generator) -> TensorDict:
        """The G samples of each problem of ``td`` (rows b·G … b·G + G − 1 of problem b; ``points`` its clouds
        repeated G times): a TensorDict with at least ``anchors`` (radians), here of
        :func:`agents.train.rewards.demo_goal_samples`."""
        cfg = self.cfg
        anchors = demo_goal_samples(self.policy, td["points"], td["q_start"], td["anchors"][:, -1], cfg.group_size,
                                    cfg.num_steps, generator, cfg.eps)
        return TensorDict({"anchors": anchors}, batch_size=[len(points)])

    def seed_objective(self, step: int) -> None:
        """Reseed the objective's own draws for ``step`` (none by default)."""

    def compute_loss(self, batch, step: int) -> dict:
        samples, expert, stats = batch
        self.seed_objective(step)
        out = dict(self.loss(samples).items())
        if self.expert_fm is not None:
            self.expert_fm.generator.manual_seed(derive_seed(self.cfg.seed, step, 0, 3))
            fm_out = self.expert_fm(expert)
            out.update(loss_fm=fm_out["loss_fm"], loss_kin=fm_out["loss_kin"])
        return {**out, **stats}


@dataclass
class RWRSettings:
    """The ``rwr`` section (agents.objectives.RWRLoss): ``beta`` weight temperature, ``weight_clip`` w_max,
    ``std_eps`` δ (m), ``num_mc`` draws of (t, x_0) per sample, ``normalize_weights`` per group."""

    beta: float = 1.0
    weight_clip: float = 100.0
    std_eps: float = 0.01
    num_mc: int = 1
    normalize_weights: bool = True

    def __post_init__(self):
        for key in ("beta", "weight_clip", "std_eps"):
            setattr(self, key, check_float(f"rwr.{key}", getattr(self, key), 0.0))
        check_int("rwr.num_mc", self.num_mc, 1)
        check_bool("rwr.normalize_weights", self.normalize_weights)


class RWR(OnlineFineTuning):
    """Reward-weighted flow matching on deterministic-sampler samples (module docstring)."""

    name = "rwr"
    Settings = RWRSettings
    LOSS_TERMS = ("rwr", "fm", "kin")

    def build_loss(self):
        from agents.objectives import RWRLoss

        s = self.settings
        return RWRLoss(self.policy, s.beta, s.weight_clip, s.std_eps, s.normalize_weights, s.num_mc,
                       seed=self.cfg.seed, **self.fm_kwargs())

    def seed_objective(self, step: int) -> None:
        self.loss.generator.manual_seed(derive_seed(self.cfg.seed, step, 0, 2))


@dataclass
class PPOSettings:
    """The ``ppo`` section (agents.objectives.FlowPPOLoss): ``sigma`` per-step noise (one value or one per step,
    normalised units), ``clip_epsilon``, ``kl_coef``, ``log_prob_reduction``, ``advantage_clip``, ``std_eps``."""

    sigma: float | list = 0.05
    clip_epsilon: float = 0.01
    kl_coef: float = 0.0
    log_prob_reduction: str = "mean"
    advantage_clip: float = 5.0
    std_eps: float = 0.01

    def __post_init__(self):
        from agents.objectives.flow_ppo import LOG_PROB_REDUCTIONS

        if isinstance(self.sigma, (list, tuple)):
            self.sigma = [check_float("ppo.sigma", s, 0.0, 1.0) for s in self.sigma]
        else:
            self.sigma = check_float("ppo.sigma", self.sigma, 0.0, 1.0)
        for key in ("clip_epsilon", "kl_coef", "advantage_clip", "std_eps"):
            setattr(self, key, check_float(f"ppo.{key}", getattr(self, key), 0.0))
        check_choice("ppo.log_prob_reduction", self.log_prob_reduction, LOG_PROB_REDUCTIONS)


class PPO(OnlineFineTuning):
    """PPO-clip over the noisy flow chain with group-relative advantages (module docstring)."""

    name = "ppo"
    Settings = PPOSettings
    LOSS_TERMS = ("objective", "kl", "fm", "kin")

    def build_loss(self):
        from agents.objectives import FlowPPOLoss

        s, cfg = self.settings, self.cfg
        return FlowPPOLoss(self.policy, s.sigma, cfg.num_steps, s.clip_epsilon, s.kl_coef, s.log_prob_reduction,
                           s.advantage_clip, s.std_eps, cfg.eps)

    def sample(self, td, points: torch.Tensor, generator: torch.Generator) -> TensorDict:
        G = self.cfg.group_size
        return self.loss.sample(points, td["q_start"].repeat_interleave(G, 0),
                                td["anchors"][:, -1].repeat_interleave(G, 0), generator)
