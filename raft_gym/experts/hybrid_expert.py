"""The hybrid expert (benchmark spec §3.2), rebuilt from open parts: a task-space plan for a floating gripper,
tracked by a reactive joint-space controller, retimed and verified.

MπNets' hybrid expert tracks an SE(3) AIT* plan with NVIDIA Lula's geometric fabrics (closed Isaac Sim code).
This module is an **open re-implementation, not Lula**: the controller is
:class:`raft_gym.experts.fabric_controller.FabricController` (RMPflow-style attractor + sphere repulsion +
joint-limit barrier + damping), so its demonstrations resemble, but are not, upstream's.

Pipeline of :meth:`HybridExpert.solve_batch` (:meth:`solve` is a batch of one):

1. **Task-space plan** (:meth:`HybridExpert.plan_task_space`): OMPL ``SE3StateSpace`` for the right_gripper
   frame, position bounds ``bounds`` (x, y ∈ [−1, 1] as upstream; z ∈ [0, 1]: the scenes have no floor, and a
   gripper path under a table is one the arm cannot follow), planner RRTConnect / BIT* / AORRTC (the bindings
   have no AIT*), stopped at the first exact solution or ``time_limit``. Validity: the hand and finger spheres
   of the conservative collision-sphere set, posed by the gripper frame, against the scene — valid iff their
   clearance ≥ min(``margin``, clearance at the start, clearance at the goal) − 1 µm (the spheres over-cover the
   meshes by up to ~3 cm and problem poses often sit that close to a surface; the controller and pybullet
   decide the rest). Motions are checked in one batched sphere pass (position step ≤ ``position_resolution``
   m, rotation step ≤ ``rotation_resolution`` rad). Then OMPL ``reduceVertices`` + ``partialShortcutPath`` +
   ``smoothBSpline`` and ``interpolate`` to ``num_task_waypoints`` (300) poses.
2. **Tracking**: all plans of the batch at once by the controller (dt = 5 ms, upstream's look-ahead schedule).
3. **Retiming**: the tracked joint path is thinned to configurations ``downsample_step`` rad apart (joint-space
   arc length; ends kept), then :func:`raft_gym.experts.timing.retime` to ``num_waypoints`` (50) samples
   equally spaced in time under the velocity / acceleration limits.
4. **Rejection** (upstream's ``verify_trajectory`` codes): ``miss`` (final gripper position > ``max_miss`` =
   5 cm from the planned final pose), ``high jerk`` (some |third finite difference| of the 50 samples >
   ``max_jerk`` = 0.15 rad), ``self collision`` (sphere self-collision model at the samples), ``collision`` /
   bullet self collision (:class:`raft_gym.sim.BulletVerifier` at ``verify_resolution``), ``joint limit``
   (real limits ± 1e−5). A rejected query has ``success`` False and a ``reason``; it is never returned as a
   demonstration. The reached pose FK(q_49) is the demonstration's goal (hindsight goal revision, §4.2).

Measured (``benchmarks/bench_experts.py --per-type 2``: 6 problems per family, 2 per problem type, seeds 0–1,
shared 2-core CPU, one torch thread; global expert on the same problems for comparison; measured before the
1 µm threshold slack, whose absence failed two dresser plans as 'Invalid start/goal'): accepted tabletop 6/6,
cubby 1/6, merged cubby 2/6, dresser 0/6 (global 6, 5, 6, 4); 0.14 / 0.03 / 0.09 / 0 demos/s per core
(global 4.1 / 0.76 / 1.3 / 0.55); mean EE path length of accepted demos 0.44 / 0.58 / 0.71 m (global 0.67 / 2.1 /
1.7 m); EE SPARC −1.66 / −1.68 / −2.19 (global −1.86 / −2.20 / −2.11). Failures: misses (the controller stalls
at joint limits or in narrow pockets), pybullet contacts and sphere self collisions. Tracking dominates the run
time (≈ 70 % for dressers, planning ≈ 28 %). Cost at the split builder's settings (``benchmarks/bench_hybrid_cost.py``,
a3f48b4 → c05c1cb, shared 2-core CPU, one thread; same verdicts, reasons and demos bit for bit): dresser
1.3–1.4× less CPU per problem (tracking + verification 1.2–1.5×), merged cubby 1.25×, cubby / tabletop 1.0–1.2×.

Determinism: OMPL is seeded per query (``ompl.util.RNG.setSeed``) and the controller has no randomness; as for
the global expert, whether the first exact plan comes before ``time_limit`` depends on the machine's speed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from raft_gym.experts.fabric_controller import FabricController
from raft_gym.experts.global_expert import PybulletExpert
from raft_gym.experts.ompl_tools import PLANNERS, ompl_modules, seeded_ompl, set_bounds, setup_planner
from raft_gym.experts.timing import retime
from raft_gym.geometry.sdf import PreparedScene, prepare_scene, scene_sdf
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, fk, link_poses
from raft_gym.robot.spheres import load_collision_spheres, load_self_collision_spheres
from raft_gym.scene.primitives import Primitives
from raft_gym.sim.verifier import orientation_error_deg
from raft_gym.validate import check_choice, check_int, check_number, check_positive_numbers, check_seed

__all__ = ["HybridExpert", "HybridResult", "GripperChecker", "gripper_spheres"]
GRIPPER_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def gripper_spheres() -> torch.Tensor:
    """(G, 4) float64: the hand and finger spheres of the conservative collision set in the right_gripper
    frame (centre xyz, radius), fingers at FINGER_OPENING. The frames are rigidly attached, so any q gives them."""
    model = load_collision_spheres()
    q = NEUTRAL[None]
    poses = link_poses(q)
    inv = torch.linalg.inv(fk(q)[0])
    rows = []
    for name in GRIPPER_LINKS:
        mask = model.link_index == model.link_names.index(name)
        local = model.local_centers[mask]
        world = local @ poses[name][0, :3, :3].T + poses[name][0, :3, 3]
        rows.append(torch.cat([world @ inv[:3, :3].T + inv[:3, 3], model.radii[mask, None]], 1))
    return torch.cat(rows)


def _quat_to_matrix(quats: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of (N, 4) quaternions (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(quats, dtype=np.float64).T
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def _matrix_to_quat(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return np.array([w, x, y, z])


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) on the short arc q0 → q1 at fractions t (N,)."""
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    theta = math.acos(min(1.0, dot))
    if theta < 1e-6:
        out = q0 + t[:, None] * (q1 - q0)
    else:
        out = (np.sin((1 - t) * theta)[:, None] * q0 + np.sin(t * theta)[:, None] * q1) / math.sin(theta)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class GripperChecker:
    """Sphere clearance of the floating gripper (:func:`gripper_spheres`) posed in one scene."""

    def __init__(self, obstacles, dtype: torch.dtype = torch.float64, device="cpu"):
        prims = obstacles if isinstance(obstacles, Primitives) else Primitives.from_scene(list(obstacles))
        self.scene: PreparedScene = prepare_scene(prims.to(device, dtype), dtype, device)
        spheres = gripper_spheres().to(device=device, dtype=dtype)
        self.centers, self.radii = spheres[:, :3], spheres[:, 3]
        self.calls = self.poses = 0

    def clearance(self, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """(N,) min over spheres of sdf − r for gripper poses (N, 3) positions and (N, 3, 3) rotations."""
        self.calls += 1
        self.poses += len(positions)
        p = torch.as_tensor(positions, dtype=self.centers.dtype, device=self.centers.device)
        r = torch.as_tensor(rotations, dtype=self.centers.dtype, device=self.centers.device)
        c = self.centers @ r.transpose(-1, -2) + p[:, None]  # (N, G, 3)
        d = scene_sdf(c.reshape(1, -1, 3), self.scene).reshape(c.shape[:2]) - self.radii
        return d.amin(1).cpu().numpy()


@dataclass
class HybridResult:
    """Outcome of one query. On success ``trajectory`` (50, 7) float64 equally spaced in ``times`` over
    ``duration`` s from q_start; ``reached_pose`` (4, 4) = FK(trajectory[−1]) (the hindsight goal). Always when
    the plan exists: ``task_path`` (W, 4, 4) the gripper plan; after tracking ``tracked_path`` (T, 7),
    ``position_error`` (m) / ``orientation_error`` (deg) of the final configuration to the problem's goal."""

    success: bool
    seed: int
    trajectory: np.ndarray | None = None
    times: np.ndarray | None = None
    duration: float | None = None
    reached_pose: np.ndarray | None = None
    task_path: np.ndarray | None = None
    tracked_path: np.ndarray | None = None
    position_error: float | None = None
    orientation_error: float | None = None
    planning_time: float = 0.0
    reason: str | None = None
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def _state_pose(state) -> tuple[np.ndarray, np.ndarray]:
    rot = state.rotation()
    return np.array([state.getX(), state.getY(), state.getZ()]), np.array([rot.w, rot.x, rot.y, rot.z])


class HybridExpert(PybulletExpert):
    """Task-space plan + reactive tracking + retiming + verification (module docstring).

    ``planner`` in PLANNERS, ``time_limit`` s of OMPL per plan; ``controller`` a FabricController (default
    settings if None); ``dtype`` / ``device`` of the controller; the rest as named in the module docstring.
    """

    def __init__(self, planner: str = "rrtconnect", time_limit: float = 5.0, num_task_waypoints: int = 300,
                 num_waypoints: int = 50, margin: float = 0.01, position_resolution: float = 0.01,
                 rotation_resolution: float = 0.05, bounds=((-1.0, 1.0), (-1.0, 1.0), (0.0, 1.0)),
                 downsample_step: float = 0.05, max_deviation: float = 0.02, max_miss: float = 0.05,
                 max_jerk: float = 0.15, verify_resolution: float = 0.005, seed: int = 0,
                 controller: FabricController | None = None, dtype: torch.dtype = torch.float64,
                 device: str | torch.device = "cpu"):
        check_choice("planner", planner, PLANNERS)
        check_positive_numbers({"time_limit": time_limit, "position_resolution": position_resolution,
                                "rotation_resolution": rotation_resolution, "downsample_step": downsample_step,
                                "max_miss": max_miss, "max_jerk": max_jerk, "verify_resolution": verify_resolution})
        margin, max_deviation = check_number("margin", margin, minimum=0), check_number("max_deviation",
                                                                                       max_deviation, minimum=0)
        num_task_waypoints = check_int("num_task_waypoints", num_task_waypoints, 2)
        num_waypoints = check_int("num_waypoints", num_waypoints, 2)
        b = np.asarray(bounds, dtype=np.float64)
        if b.shape != (3, 2) or not np.isfinite(b).all() or (b[:, 0] >= b[:, 1]).any():
            raise ValueError(f"bounds must be three (low, high) pairs with low < high, got {bounds!r}")
        if controller is not None and not isinstance(controller, FabricController):
            raise ValueError(f"controller must be a FabricController, got {type(controller).__name__}")
        self.planner, self.time_limit = planner, float(time_limit)
        self.num_task_waypoints, self.num_waypoints = num_task_waypoints, num_waypoints
        self.margin, self.position_resolution = float(margin), float(position_resolution)
        self.rotation_resolution, self.bounds = float(rotation_resolution), b
        self.downsample_step, self.max_deviation = float(downsample_step), float(max_deviation)
        self.max_miss, self.max_jerk = float(max_miss), float(max_jerk)
        self.verify_resolution = float(verify_resolution)
        self.seed = check_seed(seed)
        self.controller = FabricController() if controller is None else controller
        self.dtype, self.device = dtype, torch.device(device)
        self.last_result: HybridResult | None = None

    # ------------------------------------------------------------------ task-space planning
    def plan_task_space(self, obstacles, start_pose, goal_pose, seed: int | None = None,
                        stats: dict | None = None) -> tuple[np.ndarray | None, str]:
        """(poses (num_task_waypoints, 4, 4) or None, OMPL status) of a floating-gripper plan."""
        seed = self.seed if seed is None else check_seed(seed)
        start, goal = (self._pose(p, name) for p, name in ((start_pose, "start_pose"), (goal_pose, "goal_pose")))
        checker = GripperChecker(obstacles)
        ends = checker.clearance(np.stack([start[:3, 3], goal[:3, 3]]), np.stack([start[:3, :3], goal[:3, :3]]))
        threshold = min(self.margin, float(ends.min())) - 1e-6  # 1 µm: the ends' quaternion round trip
        with seeded_ompl(seed) as (ob, og):
            space = ob.SE3StateSpace()
            set_bounds(space, np.minimum(self.bounds[:, 0], np.minimum(start[:3, 3], goal[:3, 3])),
                        np.maximum(self.bounds[:, 1], np.maximum(start[:3, 3], goal[:3, 3])))
            ss = og.SimpleSetup(space)
            si = ss.getSpaceInformation()

            def state_valid(state) -> bool:
                p, q = _state_pose(state)
                return bool(checker.clearance(p[None], _quat_to_matrix(q[None]))[0] >= threshold)

            ss.setStateValidityChecker(state_valid)
            validator = _motion_validator_class()(si, self, checker, threshold)
            si.setMotionValidator(validator)
            s, g = si.allocState(), si.allocState()
            for state, pose in ((s, start), (g, goal)):
                state.setXYZ(*map(float, pose[:3, 3]))
                w, x, y, z = _matrix_to_quat(pose[:3, :3])
                rot = state.rotation()
                rot.w, rot.x, rot.y, rot.z = float(w), float(x), float(y), float(z)
            ss.setStartAndGoalStates(s, g)
            ptc = setup_planner(ss, self.planner, self.time_limit)
            status = ss.solve(ptc).asString()
            if not ss.haveExactSolutionPath():
                return None, status
            path = ss.getSolutionPath()
            simplifier = og.PathSimplifier(si)
            simplifier.reduceVertices(path)
            simplifier.partialShortcutPath(path)
            simplifier.smoothBSpline(path)
            path.interpolate(self.num_task_waypoints)  # adds states only: a longer path keeps its count
            states = path.getStates()
            keep = np.round(np.linspace(0, len(states) - 1, self.num_task_waypoints)).astype(int)
            poses = np.tile(np.eye(4), (self.num_task_waypoints, 1, 1))
            for k, i in enumerate(keep):
                p, q = _state_pose(states[i])
                poses[k, :3, 3], poses[k, :3, :3] = p, _quat_to_matrix(q[None])[0]
            ss.clear()
        if stats is not None:
            stats.update(task_checker_calls=checker.calls, task_checker_poses=checker.poses,
                         task_threshold=threshold)
        poses[0], poses[-1] = start, goal
        return poses, status

    def _motion_valid(self, checker: GripperChecker, threshold: float, p0, q0, p1, q1) -> bool:
        angle = 2 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))
        n = max(1, math.ceil(max(np.linalg.norm(p1 - p0) / self.position_resolution,
                                 angle / self.rotation_resolution)))
        t = np.arange(1, n + 1) / n
        return bool((checker.clearance(p0 + t[:, None] * (p1 - p0), _quat_to_matrix(_slerp(q0, q1, t))) >=
                     threshold).all())

    @staticmethod
    def _pose(pose, name: str) -> np.ndarray:
        pose = np.asarray(torch.as_tensor(pose).detach().cpu(), dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all() or \
                not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
            raise ValueError(f"{name} must be a finite rigid (4, 4) pose, got shape {pose.shape}")
        return pose

    # ------------------------------------------------------------------ queries
    def plan(self, query, seed: int | None = None) -> HybridResult | None:
        """The accepted result of :meth:`solve`, or None (see :attr:`last_result` for the reason)."""
        result = self.solve(query, seed)
        return result if result.success else None

    def solve(self, query, seed: int | None = None) -> HybridResult:
        """One query: a PlanningProblem or a tuple (obstacles, q_start, goal_pose (4, 4))."""
        return self.solve_batch([query], None if seed is None else [seed])[0]

    def _unpack(self, query):
        if isinstance(query, PlanningProblem):
            return query.obstacles, query.q_start, query.goal_pose
        if isinstance(query, (tuple, list)) and len(query) == 3:
            obstacles, q_start, goal = query
            q_start = np.asarray(torch.as_tensor(q_start).detach().cpu(), dtype=np.float64)
            if q_start.shape != (7,) or not np.isfinite(q_start).all():
                raise ValueError(f"q_start must be a finite (7,) configuration, got shape {q_start.shape}")
            return list(obstacles), q_start, self._pose(goal, "goal_pose")
        raise ValueError("query must be a PlanningProblem or a tuple (obstacles, q_start, goal_pose)")

    def solve_batch(self, queries, seeds=None) -> list[HybridResult]:
        """Plan every query, track all plans in one batched controller run, retime and verify each."""
        queries = list(queries)
        if not queries:
            raise ValueError("solve_batch needs at least one query")
        unpacked = [self._unpack(q) for q in queries]
        seeds = [self.seed] * len(queries) if seeds is None else [check_seed(s) for s in seeds]
        if len(seeds) != len(queries):
            raise ValueError(f"got {len(seeds)} seeds for {len(queries)} queries")
        results, tracked = [], []
        lim = JOINT_LIMITS.numpy()
        for (obstacles, q_start, goal), seed in zip(unpacked, seeds):
            result = HybridResult(success=False, seed=seed)
            results.append(result)
            t = time.perf_counter()
            if ((q_start < lim[:, 0] - 1e-6) | (q_start > lim[:, 1] + 1e-6)).any():
                result.reason = "q_start is outside the joint limits"
                continue
            start = fk(torch.as_tensor(q_start)).numpy()
            poses, status = self.plan_task_space(obstacles, start, goal, seed, result.stats)
            result.planning_time = result.timings["task_plan"] = time.perf_counter() - t
            if poses is None:
                result.reason = f"no exact task-space plan within {self.time_limit:g} s ({status})"
                continue
            result.task_path = poses
            tracked.append(len(results) - 1)
        if tracked:
            self._track(results, unpacked, tracked)
        self.last_result = results[-1]
        return results

    def _track(self, results: list[HybridResult], unpacked: list, indices: list[int]) -> None:
        t = time.perf_counter()
        q0 = torch.as_tensor(np.stack([unpacked[i][1] for i in indices]), dtype=self.dtype, device=self.device)
        wp = torch.as_tensor(np.stack([results[i].task_path for i in indices]), dtype=self.dtype, device=self.device)
        track = self.controller.track(q0, wp, [unpacked[i][0] for i in indices])
        share = (time.perf_counter() - t) / len(indices)
        for k, i in enumerate(indices):
            result, (obstacles, _, goal) = results[i], unpacked[i]
            result.timings["track"] = share
            result.planning_time += share
            path = track.paths[k].detach().cpu().double().numpy()
            result.tracked_path = path
            result.stats.update(track_steps=int(track.steps[k]), track_reached=bool(track.reached[k]),
                                track_min_clearance=float(track.min_clearance[k]))
            t = time.perf_counter()
            self._finish(result, obstacles, goal, path)
            result.timings["verify"] = time.perf_counter() - t
            result.planning_time += result.timings["verify"]

    def _finish(self, result: HybridResult, obstacles, goal: np.ndarray, path: np.ndarray) -> None:
        end = fk(torch.as_tensor(path[-1])).numpy()
        result.position_error = float(np.linalg.norm(end[:3, 3] - goal[:3, 3]))
        result.orientation_error = float(orientation_error_deg(end[:3, :3], goal[:3, :3]))
        if np.linalg.norm(end[:3, 3] - result.task_path[-1, :3, 3]) > self.max_miss:
            result.reason = f"miss: the tracked gripper ends {100 * result.position_error:.1f} cm from the goal"
            return
        traj, times = retime(_thin(path, self.downsample_step), self.num_waypoints, max_deviation=self.max_deviation)
        jerk = np.abs(np.diff(traj, 3, axis=0)).max(initial=0.0)
        if jerk > self.max_jerk:
            result.reason = f"high jerk: a third difference of {jerk:.3f} rad > {self.max_jerk} rad"
            return
        lim = JOINT_LIMITS.numpy()
        if ((traj < lim[:, 0] - 1e-5) | (traj > lim[:, 1] + 1e-5)).any():
            result.reason = "joint limit: the trajectory leaves the real joint limits"
            return
        if bool((load_self_collision_spheres().self_distance(torch.as_tensor(traj)) < 0).any()):
            result.reason = "self collision (sphere model)"
            return
        self.verifier.set_scene(obstacles)
        check = self.verifier.check_trajectory(traj, resolution=self.verify_resolution)
        if check.generator_violation:
            what = [name for name, bad in (("collision", check.in_collision),
                                           ("self collision", check.in_self_collision),
                                           ("joint limit", check.violates_joint_limits)) if bad]
            result.reason = f"verification failed: {', '.join(what) or 'low-detail bullet contact'}"
            return
        result.trajectory, result.times, result.duration = traj, times, float(times[-1])
        result.reached_pose = fk(torch.as_tensor(traj[-1])).numpy()
        result.success = True


def _thin(path: np.ndarray, step: float) -> np.ndarray:
    """Configurations of ``path`` (T, 7) at least ``step`` rad of joint-space arc length apart (ends kept)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    keep = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1], step)))
    return np.concatenate([path[keep], path[-1:]]) if keep[-1] != len(path) - 1 else path[keep]


def _motion_validator_class():
    ob = ompl_modules()[0]

    class _Validator(ob.MotionValidator):
        def __init__(self, si, expert: HybridExpert, checker: GripperChecker, threshold: float):
            super().__init__(si)
            self.expert, self.checker, self.threshold = expert, checker, threshold

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802  (OMPL's name)
            (p0, q0), (p1, q1) = _state_pose(s1), _state_pose(s2)
            return self.expert._motion_valid(self.checker, self.threshold, p0, q0, p1, q1)

    return _Validator
