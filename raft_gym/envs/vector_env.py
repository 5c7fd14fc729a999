"""``PlanningVectorEnv``: B one-step planning episodes as one batched torch computation (``gymnasium.make_vec``)."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from raft_gym import engine
from raft_gym.envs import common
from raft_gym.problems import PlanningProblem

__all__ = ["PlanningVectorEnv", "RenderedFrames"]


class RenderedFrames(Sequence):
    """The envs' frames as a read-only sequence that renders env i when first indexed (so ``render()[0]`` costs
    one image, whatever ``num_envs``)."""

    def __init__(self, env: "PlanningVectorEnv"):
        self._env, self._frames = env, {}

    def __len__(self) -> int:
        return self._env.num_envs

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        i = range(len(self))[i]
        if i not in self._frames:
            self._frames[i] = self._env.render_env(i)
        return self._frames[i]


class PlanningVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~raft_gym.envs.planning_env.PlanningEnv` (same kwargs, same spaces per env,
    same scoring code) stepped as one batch on ``device``.

    Step: actions (B, num_anchors, 7) → anchor 0 of every env pinned to its q_start → one spline call on
    (B, N, 7) → one :func:`~raft_gym.geometry.clearance.min_clearance` over the stacked scenes
    (``Primitives.stack``) and batched FK for the errors, in chunks of ``engine.SCORE_CHUNK`` envs. With
    ``verify="spheres"`` every flag is batched too; with ``verify="bullet"`` (default) the pybullet check loops a
    single reused :class:`~raft_gym.sim.BulletVerifier` over the envs (≈ 10–20 ms per env on a CPU core).

    Autoreset is DISABLED (``metadata["autoreset_mode"]`` and the ``autoreset_mode`` attribute, as TorchRL's
    ``GymWrapper`` reads it): every step terminates every env; the caller resets with
    ``reset(options={"reset_mask": mask})`` (a (B,) numpy bool array, at least one True), which redraws only the
    masked envs' problems (the others keep theirs) and returns the whole batch. Stepping an env again without a
    reset scores another plan for the same problem. Options, applied to the envs being reset:
    ``"problem"`` (one PlanningProblem for all of them — G samples of one problem for group-relative RL),
    ``"problems"`` (one each) or ``"problem_index"`` (an int or one per env; split only).

    ``info`` is a dict of (B,) arrays with the keys of :data:`engine.INFO_DTYPES`, each with an all-True
    ``"_key"`` mask. ``render()`` returns a :class:`RenderedFrames` sequence (Gymnasium's one frame per env)
    that renders lazily, from the env state at indexing time: ``env.render()[0]`` is the first env's (H, W, 3)
    uint8 image.

    Memory, bounded and linear in B (measured at B = 1024, P = 6144: ≈ 0.55 GiB over the process baseline):
    the observation buffer B · (P · 4 + 14) · 4 bytes (96 MiB) and one copy per returned observation; the
    batched observation space, whose gymnasium Box stores low / high arrays of the buffer's size plus bool
    masks (≈ 2.5 × the buffer); a step's temporaries, bounded by scoring ``engine.SCORE_CHUNK`` trajectories at
    a time (≈ 30 MiB for the sphere self-collision check of 16 × 50 configurations; the spline of all B,
    (B, H, 7) float64, is 2.8 MiB at H = 50); a reset's point-cloud draw, ``common.OBS_CHUNK`` scenes at a time
    (≈ 100 MiB), written straight into the buffer. Procedural problem sampling (``split=None``) runs per env
    (≈ 0.05–1 s each); large batches should use a problems file.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4, "autoreset_mode": AutoresetMode.DISABLED}

    def __init__(self, num_envs: int, device: str | torch.device = "cpu", **kwargs):
        if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"device must name a torch device, got {device!r} ({e})") from None
        self.config = common.EnvConfig.from_kwargs(**kwargs)
        self.num_envs = int(num_envs)
        self.render_mode = self.config.render_mode
        self.autoreset_mode = AutoresetMode.DISABLED
        self.single_observation_space = common.observation_space(self.config)
        self.single_action_space = common.action_space(self.config)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._source = common.ProblemSource(self.config)
        self._batch = engine.ProblemBatch(self.num_envs, self.device)
        self._verifier = engine.SceneVerifier()
        n, P = self.num_envs, self.config.num_points
        self._obs = {"points": np.zeros((n, P, 4), np.float32), "q_start": np.zeros((n, 7), np.float32),
                     "goal_pose": np.zeros((n, 7), np.float32)}
        self.problem_indices = np.full(n, -1, np.int64)
        self._trajectories: np.ndarray | None = None
        self._stepped = np.zeros(n, bool)

    # ------------------------------------------------------------------ properties
    @property
    def problems(self) -> list[PlanningProblem | None]:
        """The envs' current problems (privileged), one per env."""
        return list(self._batch.problems)

    @property
    def split_problems(self) -> list[PlanningProblem] | None:
        """The split's problems (after the scene / problem type filter), or None for procedural sampling."""
        return self._source.problems

    @property
    def trajectories(self) -> np.ndarray | None:
        """The last step's dense trajectories (B, num_waypoints, 7) float64 (None before a step)."""
        return None if self._trajectories is None else self._trajectories.copy()

    def _observation(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be an int or None (one seed seeds the whole batch), got {seed!r}")
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"reset_mask", "problem", "problems", "problem_index"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: 'reset_mask', 'problem', 'problems', "
                             f"'problem_index'")
        mask = self._reset_mask(options.pop("reset_mask", None))
        if seed is not None:
            self._source.restart()
        envs = np.flatnonzero(mask)
        chosen = self._source.select(self.np_random, len(envs), options)
        common.observe([p for p, _ in chosen], self.np_random, self.config, self._obs["points"], envs, self.device,
                       self._verifier)
        for env, (problem, index) in zip(envs, chosen):
            self._batch.set(int(env), problem)
            self.problem_indices[env] = index
            self._obs["q_start"][env] = problem.q_start.astype(np.float32)
            self._obs["goal_pose"][env] = problem.goal_pose7.astype(np.float32)
        self._stepped[envs] = False
        return self._observation(), {}

    def _reset_mask(self, mask) -> np.ndarray:
        if mask is None:
            return np.ones(self.num_envs, bool)
        if isinstance(mask, torch.Tensor):
            mask = mask.detach().cpu().numpy()
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), got "
                             f"{mask.dtype} {mask.shape}")
        if not mask.any():
            raise ValueError("options['reset_mask'] must contain at least one True")
        return mask

    def step(self, actions):
        anchors = engine.check_actions(actions, self.action_space.shape)
        t = self._batch.tensors()
        traj, pin_error = engine.trajectories(anchors, t["q_start"], self.config.num_waypoints)
        scores = engine.score(traj, self._batch, self.config.verify, self._verifier)
        scores["start_pin_error"] = pin_error.astype(np.float32)
        info = {}
        for k, v in scores.items():
            info[k], info[f"_{k}"] = v, np.ones(self.num_envs, bool)
        self._trajectories = traj.cpu().numpy()
        self._stepped[:] = True
        rewards = engine.reward(scores, self.config.reward)
        return (self._observation(), rewards, np.ones(self.num_envs, bool), np.zeros(self.num_envs, bool), info)

    def render_env(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 image of env ``index``: its last trajectory's overlay with the goal axes, or its start
        configuration when it has not been stepped since its reset."""
        problem = self._batch.problems[index]
        if problem is None:
            raise ValueError("call reset() before render()")
        traj = self._trajectories[index] if self._stepped[index] else None
        return engine.render_image(self._verifier, problem, traj)

    def render(self) -> RenderedFrames | None:
        if self.render_mode is None:
            return None
        return RenderedFrames(self)

    def close_extras(self, **kwargs) -> None:
        self._verifier.close()
