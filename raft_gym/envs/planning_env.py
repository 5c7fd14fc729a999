"""``RaftGym/FrankaPlanning-v0``: one Franka motion-planning problem per episode, solved in one step."""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from raft_gym import engine
from raft_gym.envs import common
from raft_gym.problems import PlanningProblem

__all__ = ["PlanningEnv"]


class PlanningEnv(gym.Env):
    """
    ## Description

    A one-step motion-planning environment for a 7-DoF Franka Panda on the MπNets benchmark distribution
    (tabletops, cubbies, merged cubbies and dressers). Each episode poses one planning problem: a static scene
    of cuboids and cylinders, a start configuration and a goal pose of the gripper frame ``right_gripper``.
    The agent answers with a whole plan at once, as ``num_anchors`` joint-space anchors; the environment
    reconstructs the dense trajectory with a natural cubic spline through them
    (:func:`raft_gym.geometry.spline.interpolate`) and scores it. This is the setting of NeurRAFT, whose
    planner predicts the anchors with a flow model conditioned on the point cloud.

    ```python
    import gymnasium as gym
    import raft_gym  # registers RaftGym/FrankaPlanning-v0

    env = gym.make("RaftGym/FrankaPlanning-v0", scene="cubby", verify="spheres")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ```

    ## Action Space

    `Box(low, high, (num_anchors, 7), float32)`: joint angles (rad) of the anchors, bounded by the real joint
    limits (:data:`raft_gym.robot.JOINT_LIMITS`). Anchor 0 is pinned to `q_start` by the environment (the
    distance it was moved is reported as `start_pin_error`); the last anchor is the chosen goal
    configuration. Anchors outside the limits are not an error: the step flags `joint_limit_violation`
    (waypoints checked against the published limits) and never counts as a success. Non-finite values, a
    wrong shape or a non-floating dtype raise `ValueError` and leave the environment usable.

    ## Observation Space

    `Dict` of float32 arrays, all with finite bounds:

    * `points` (P, 4): xyz (m, robot base frame, within ±16 m) + label: 2048 robot surface points at
      `q_start` (label 0), 4096 obstacle points (label 1) and, with `target_points=True`, 128 points of a
      gripper at the goal pose (label 2); P = 6144 or 6272.
    * `q_start` (7,): the start configuration (rad).
    * `goal_pose` (7,): the goal position xyz (m) + unit quaternion (w, x, y, z), w ≥ 0.

    With `observation="full"` the obstacle points are sampled on the primitives' surfaces (benchmark spec
    §5.2); with `"partial"` they are the back-projected depth image of the MπNets camera of the scene family
    (:meth:`raft_gym.scene.camera.CameraConfig.mpinets`, robot pixels masked), optionally with a `noise` model.
    The scene primitives themselves are privileged: `env.unwrapped.problem` (a
    :class:`raft_gym.problems.PlanningProblem`).

    ## Rewards

    The signed clearance `d_min` (m) of the trajectory: the minimum over waypoints of the signed distance
    between the robot's conservative collision-sphere model and the true scene, negative = penetration depth
    (:func:`raft_gym.geometry.clearance.min_clearance`). Clearance alone does not see the joint limits or self
    collisions; `reward="rule"` subtracts :data:`raft_gym.engine.RULE_PENALTY` (10 m) from `d_min` for a
    trajectory that violates the joint limits or self-collides under MπNets' rule, so that every such plan ranks
    below every plan of the same problem that respects both (:func:`raft_gym.engine.reward`); `info` carries the
    flags either way.

    ## Starting State

    A problem drawn at `reset`: with `split=None`, sampled procedurally
    (:func:`raft_gym.problems.sample_problem`) from the environment's `np_random` (scene family and problem type
    drawn uniformly when "mixed"); with a split, the next problem of the file (`problem_order="sequential"`,
    restarted by a seeded reset) or a random one. `reset(options={"problem": p})` replays a given problem and
    `reset(options={"problem_index": i})` the split's i-th one — e.g. to draw G samples for one problem in
    group-relative RL. The observed points are redrawn at every reset from `np_random`.

    ## Episode End

    Every step ends the episode: `terminated=True`, `truncated=False`. The returned observation is the same
    problem's observation; it is never bootstrapped from. The step's `info` holds numpy scalars:
    `min_clearance` (d_min, m: the reward when `reward="clearance"`), `success` (MπNets' evaluator rule at the
    50 waypoints: position error
    < 1 cm, orientation error < 15°, final gripper inside the target volume and outside the negative volumes,
    no scene collision, self collision or joint-limit violation), `success_dense` (the same rule also on the
    straight joint-space segments between waypoints, every 0.01 rad), `success_robometrics` (position < 1 cm
    and no violation), `collision`, `self_collision`, `joint_limit_violation`, `position_error` (m),
    `orientation_error` (deg), `in_target_volume`, `in_negative_volume`, `ee_path_length` (m) and
    `start_pin_error` (rad). With `verify="bullet"` (default) the flags are MπNets' rule
    (:class:`raft_gym.sim.BulletVerifier`, one per environment, reused): scene collision when the low- AND
    the high-detail bullet Franka penetrate an obstacle, self collision when the high-detail bullet model OR
    MπNets' self-collision spheres say so, the published joint limits ± 1e-5. With `verify="spheres"` scene
    collision is `d_min < 0` of our conservative spheres (faster, stricter than the rule) and the self and
    limit terms are the rule's.

    ## Arguments

    * `scene="mixed"`: "tabletop", "cubby", "merged_cubby", "dresser" or "mixed".
    * `problem_type="mixed"`: "task_oriented", "neutral_start", "neutral_goal" or "mixed".
    * `split=None`: None (procedural sampling), a bundled split name (`"mini"`, the paper's `"global_solvable"`,
      `"hybrid_solvable"`, `"both_solvable"` and their `*_mini`: see
      :func:`raft_gym.data.splits.available_splits`; the checksum is verified) or a problems file in any format
      of :mod:`raft_gym.formats` (ours, robometrics / cuRobo YAML, mpinets-json, MπNets' test pickles, detected by
      content); filtered to `scene` / `problem_type` unless "mixed".
    * `problems=None`: a problems file (any format, as for `split`), the same as passing it as `split`; give one
      of the two.
    * `problem_order="sequential"`: "sequential" or "random" (split only).
    * `num_anchors=8`, `num_waypoints=50`: ints ≥ 2.
    * `verify="bullet"`: "bullet" or "spheres".
    * `reward="clearance"`: "clearance" (d_min) or "rule" (d_min − 10 m on a joint-limit or self-collision
      violation; see Rewards).
    * `target_points=False`: add the goal-gripper points (label 2).
    * `observation="full"`: "full" or "partial"; `noise=None`: a :class:`raft_gym.scene.camera.NoiseModel`
      (partial only).
    * `render_mode=None`: None or "rgb_array": `render()` gives an (H, W, 3) uint8 image, the overlay of the
      last trajectory with the goal axes, or the start configuration before any step.

    Unknown kwargs or values raise `ValueError` listing the valid ones. No `max_episode_steps` is registered
    (a `TimeLimit` of 1 would also report `truncated`). A natively batched version is
    :class:`raft_gym.envs.vector_env.PlanningVectorEnv` (`gymnasium.make_vec`).

    ## Version History

    * v0: Initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, **kwargs):
        self.config = common.EnvConfig.from_kwargs(**kwargs)
        self.render_mode = self.config.render_mode
        self.observation_space = common.observation_space(self.config)
        self.action_space = common.action_space(self.config)
        self._source = common.ProblemSource(self.config)
        self._batch = engine.ProblemBatch(1, "cpu")
        self._verifier = engine.SceneVerifier()
        self._obs: dict[str, np.ndarray] | None = None
        self._trajectory: np.ndarray | None = None
        self.problem_index = -1

    # ------------------------------------------------------------------ properties
    @property
    def problem(self) -> PlanningProblem | None:
        """The current problem (privileged: scene primitives, volumes, the sampler's goal configuration)."""
        return self._batch.problems[0]

    @property
    def split_problems(self) -> list[PlanningProblem] | None:
        """The split's problems (after the scene / problem type filter), or None for procedural sampling."""
        return self._source.problems

    @property
    def trajectory(self) -> np.ndarray | None:
        """The last step's dense trajectory (num_waypoints, 7) float64 (None before a step of this problem)."""
        return None if self._trajectory is None else self._trajectory.copy()

    def _observation(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = {} if options is None else options
        if not isinstance(options, dict) or set(options) - {"problem", "problem_index"}:
            raise ValueError(f"options may hold 'problem' (a PlanningProblem) or 'problem_index' (int), got "
                             f"{options if not isinstance(options, dict) else sorted(options)}")
        if seed is not None:
            self._source.restart()
        [(problem, index)] = self._source.select(self.np_random, 1, options)
        points = np.empty((1, self.config.num_points, 4), np.float32)
        common.observe([problem], self.np_random, self.config, points, [0], verifier=self._verifier)
        self._batch.set(0, problem)
        self.problem_index = index
        self._obs = {"points": points[0], "q_start": problem.q_start.astype(np.float32),
                     "goal_pose": problem.goal_pose7.astype(np.float32)}
        self._trajectory = None
        return self._observation(), {}

    def step(self, action):
        if self._obs is None:
            raise ValueError("call reset() before step()")
        anchors = engine.check_actions(action, self.action_space.shape)[None]
        traj, pin_error = engine.trajectories(anchors, self._batch.tensors()["q_start"], self.config.num_waypoints)
        scores = engine.score(traj, self._batch, self.config.verify, self._verifier)
        scores["start_pin_error"] = pin_error.astype(np.float32)
        info = {k: v[0] for k, v in scores.items()}
        self._trajectory = traj[0].cpu().numpy()
        return self._observation(), float(engine.reward(scores, self.config.reward)[0]), True, False, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self.problem is None:
            raise ValueError("call reset() before render()")
        return engine.render_image(self._verifier, self.problem, self._trajectory)

    def close(self):
        self._verifier.close()
