"""A classical planner that sees only the observation: OMPL in joint space on the geometry reconstructed from the
observed point cloud (the reference a learned point-cloud planner is compared with).

Inputs: the observed points (P, 4) (only label-1 obstacle rows are used, :class:`PointCloudGeometry`), q_start and
the goal pose of ``right_gripper`` — never the scene's primitives. Pipeline (the global expert's, with the
validity checker and the final check replaced, :class:`raft_gym.experts.GlobalExpert`):

1. Goal configuration: the IK solution of the goal pose nearest to q_start (:func:`raft_gym.robot.solve_ik`)
   that :meth:`PointCloudChecker.endpoint_valid` accepts.
2. OMPL RRTConnect in the joint limits (shrunk by 1e−3), stopped at the first exact solution or ``time_limit``
   (1 s), every motion checked by one batched :meth:`PointCloudChecker.path_valid` call.
3. OMPL simplification (reduceVertices + partialShortcutPath) through the same checker, then the time
   parametrisation resampled to ``num_waypoints`` (50) configurations, starting exactly at q_start and ending
   exactly at the IK goal.
4. Final check of the 50 waypoints' polyline by the same checker (the planner cannot verify against a scene it
   does not have); a failure retries with the corner blends quartered, then sharp corners (the polyline is then
   the simplified path itself); otherwise the query fails.

Validity (:class:`PointCloudChecker`): with the cloud clearance c(q) = min_i ‖c_i(q) − nearest obstacle point‖ − r_i
over the robot's conservative collision spheres (:func:`raft_gym.geometry.reconstruct.configuration_clearance`)
and the self gap of MπNets' self-collision spheres, q is free iff

    c(q) ≥ threshold − max_e a_e · max(0, 1 − ‖q − e‖ / endpoint_radius)   and   self_gap(q) ≥ self_margin,

e ∈ {q_start, q_goal}, a_e = clip(threshold − c(e), 0, endpoint_tolerance) (+ 0.1 mm). Why:

* ``threshold`` (5 mm): the cloud only samples the surfaces (median spacing 1.2–1.9 cm), so c overestimates the
  true sphere clearance between samples; measured on 12 mini-split problems (3 per family, seed 0, scored by the
  env with pybullet; the 1 s budget makes counts vary by ±1 with the machine's load): threshold 0 → 10 plans, one
  of them in collision; 5 mm → 9–10 plans, none in collision; 1 cm → 8 plans, none in collision.
* the endpoint relaxation: the problems' collision-free starts and goals often sit inside the spheres'
  over-cover (a few mm to ~3 cm): on the mini split (4096 observed points) c(q_start) < 0 for 8 % of the problems
  (down to −1.5 cm) and c(q_goal) < 0 for 15 % (down to −1.7 cm), so a fixed threshold would reject them as OMPL
  start / goal states. Near an endpoint the requirement is relaxed to that endpoint's own clearance and recovers
  linearly within ``endpoint_radius`` (0.3 rad) of it; an IK goal is accepted with c ≥ threshold −
  ``endpoint_tolerance`` (2 cm).
* ``self_margin`` (0): the self gap is that of MπNets' self-collision spheres (spec §7.2), whose rule is
  gap ≥ 0; some pair is always close (over 2,000 uniform configurations the largest gap is 6 mm), so a margin
  of 1 cm would reject every configuration.

A motion is sampled at ``validity_resolution`` (0.05 rad max joint step) and, around samples within ``band``
(3 cm) of their requirement, again at ``band_resolution`` (0.01 rad), as the global expert's checker does; the
self check is skipped for motions already rejected by the cloud. Cost (shared 2-core CPU): ≈ 0.1–0.2 ms per
configuration (kd-tree query of 51 sphere centres, sphere chains, self gap), so the 1 s budget allows ≈ 100–250
motion checks; under load fewer.

Measured on the whole bundled mini split (60 problems, seed 0, ``raft-gym evaluate --references pointcloud_ompl``,
pybullet scoring, shared 2-core CPU): 47 plans found, 41 successes (68 %: tabletop 18/20, cubby 8/10, merged cubby
9/10, dresser 6/20), 6 found plans in collision with the true scene (the cloud's blind spots between samples),
0.48 s mean per found plan, 0.60 s over all problems (the global expert on the true scene, 2 s budget: 53 / 53).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from raft_gym.experts.config_checker import check_configs, densify_path, interpolate_motion, segments_around
from raft_gym.experts.global_expert import ExpertResult, GlobalExpert, ik_goal
from raft_gym.geometry.reconstruct import PointCloudGeometry, configuration_clearance
from raft_gym.robot.spheres import load_collision_spheres, load_self_collision_spheres
from raft_gym.scene.primitives import quat_to_rotation
from raft_gym.validate import check_number, check_positive, check_seed

__all__ = ["PointCloudChecker", "PointCloudExpert", "ENDPOINT_SLACK"]

ENDPOINT_SLACK = 1e-4  # m


def _check_settings(threshold, endpoint_tolerance, endpoint_radius, self_margin, resolution) -> None:
    for name, value in (("threshold", threshold), ("self_margin", self_margin)):
        check_number(name, value)
    check_number("endpoint_tolerance", endpoint_tolerance, minimum=0)
    for name, value in (("endpoint_radius", endpoint_radius), ("resolution", resolution)):
        check_positive(name, value)


class PointCloudChecker:
    """Validity of configurations and joint-space motions from a :class:`PointCloudGeometry` and the robot's own
    sphere models (module doc): the interface the OMPL pipeline of :class:`GlobalExpert` uses
    (``valid``, ``all_valid``, ``path_valid``, ``stats``), plus the endpoint relaxation
    (:meth:`endpoint_valid`, :meth:`set_endpoints`). ``device`` / ``dtype`` of the sphere computations."""

    def __init__(self, geometry: PointCloudGeometry, threshold: float = 0.005, endpoint_tolerance: float = 0.02,
                 endpoint_radius: float = 0.3, self_margin: float = 0.0, resolution: float = 0.05,
                 band_resolution: float = 0.01, band: float = 0.03, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32):
        if not isinstance(geometry, PointCloudGeometry):
            raise ValueError(f"geometry must be a PointCloudGeometry, got {type(geometry).__name__}")
        _check_settings(threshold, endpoint_tolerance, endpoint_radius, self_margin, resolution)
        _check_settings(0.0, band, 1.0, 0.0, band_resolution)
        self.geometry, self.threshold, self.self_margin = geometry, float(threshold), float(self_margin)
        self.endpoint_tolerance, self.endpoint_radius = float(endpoint_tolerance), float(endpoint_radius)
        self.resolution, self.band_resolution, self.band = float(resolution), float(band_resolution), float(band)
        self.device, self.dtype = torch.device(device), dtype
        self.scene_spheres, self.self_spheres = load_collision_spheres(), load_self_collision_spheres()
        self._ends = torch.zeros(0, 7, dtype=dtype, device=self.device)
        self._allowance = torch.zeros(0, dtype=dtype, device=self.device)
        self._counts = dict(calls=0, configs=0, self_configs=0)
        self._time = 0.0

    def _tensor(self, q: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(q).to(self.device, self.dtype)

    def _clearance(self, qt: torch.Tensor) -> torch.Tensor:
        """Cloud clearance (N,), resolved up to 1 cm + band above the threshold (the bounded search prunes
        farther points; the extra keeps the cap's rounding away from every comparison)."""
        self._counts["configs"] += len(qt)
        cap = max(self.threshold, 0.0) + self.band + 0.01
        return configuration_clearance(self.geometry, qt, self.scene_spheres, max_clearance=cap)

    def _self_free(self, qt: torch.Tensor) -> torch.Tensor:
        self._counts["self_configs"] += len(qt)
        return self.self_spheres.self_distance(qt) >= self.self_margin

    def _required(self, qt: torch.Tensor) -> torch.Tensor:
        """(N,) the clearance each configuration needs: the threshold, relaxed near the endpoints."""
        required = torch.full(qt.shape[:1], self.threshold, dtype=qt.dtype, device=qt.device)
        if len(self._ends):
            near = (1 - torch.cdist(qt, self._ends) / self.endpoint_radius).clamp(min=0)      # (N, K)
            required = required - (near * self._allowance).amax(-1)
        return required

    def endpoint_valid(self, q) -> np.ndarray:
        """(N,) bool: q[n] may be a start or goal: cloud clearance ≥ threshold − endpoint_tolerance and self
        gap ≥ self_margin."""
        t = time.perf_counter()
        self._counts["calls"] += 1
        qt = self._tensor(check_configs(q))
        out = (self._clearance(qt) >= self.threshold - self.endpoint_tolerance) & self._self_free(qt)
        self._time += time.perf_counter() - t
        return out.cpu().numpy()

    def set_endpoints(self, q) -> None:
        """Relax the threshold around the configurations q (K, 7) (the start and the goal): endpoint e with
        clearance c_e gets the allowance a_e = clip(threshold − c_e, 0, endpoint_tolerance) + ENDPOINT_SLACK (so
        that e itself passes despite float rounding), and any q must then satisfy
        clearance(q) ≥ threshold − max_e a_e · max(0, 1 − ‖q − e‖ / endpoint_radius)."""
        qt = self._tensor(check_configs(q))
        self._ends = qt
        self._allowance = (self.threshold - self._clearance(qt)).clamp(0, self.endpoint_tolerance) + ENDPOINT_SLACK

    def _check(self, q: np.ndarray, early_exit: bool) -> tuple[np.ndarray, np.ndarray]:
        """(free (N,), near (N,)) of configurations q (N, 7): near = free with scene clearance < required + band.
        With ``early_exit`` the self check is skipped once a scene collision is found (free all False)."""
        qt = self._tensor(q)
        clear, required = self._clearance(qt), self._required(qt)
        free = clear >= required
        if early_exit and not bool(free.all()):
            return np.zeros(len(q), bool), np.zeros(len(q), bool)
        free &= self._self_free(qt)
        return free.cpu().numpy(), (free & (clear < required + self.band)).cpu().numpy()

    def valid(self, q) -> np.ndarray:
        """(N,) bool: configuration q[n] of q (N, 7) is free (module doc)."""
        t = time.perf_counter()
        self._counts["calls"] += 1
        out = self._check(check_configs(q), early_exit=False)[0]
        self._time += time.perf_counter() - t
        return out

    def all_valid(self, q) -> bool:
        """Every configuration of q (N, 7) is free."""
        return bool(self.valid(q).all())

    def path_valid(self, path, include_start: bool = False) -> bool:
        """The piecewise-linear joint path (K, 7) is free: sampled at ``resolution`` (max joint step, rad), and
        around every sample closer than ``band`` to its required clearance the neighbouring segments are
        sampled again at ``band_resolution``. The first waypoint is checked only if ``include_start`` (OMPL's
        convention: a motion's start is valid)."""
        t = time.perf_counter()
        self._counts["calls"] += 1
        try:
            full = densify_path(check_configs(path), self.resolution)
            first = 0 if include_start else 1
            if len(full) <= first:
                return True
            free, near = self._check(full[first:], early_exit=True)
            if not free.all():
                return False
            if not near.any():
                return True
            ends = segments_around(near, first, len(full))
            if len(ends) == 0:
                return True
            fine = np.concatenate([interpolate_motion(full[k - 1], full[k], self.band_resolution) for k in ends])
            return bool(self._check(fine, early_exit=True)[0].all())
        finally:
            self._time += time.perf_counter() - t

    def stats(self) -> dict:
        return {**self._counts, "checker_time": self._time}


def _goal_matrix(goal_pose) -> np.ndarray:
    """(4, 4) pose, or (7,) xyz + quaternion (w, x, y, z) (renormalised), → (4, 4) float64."""
    pose = np.asarray(goal_pose, dtype=np.float64)
    if pose.shape == (4, 4) and np.isfinite(pose).all():
        return pose
    if pose.shape == (7,) and np.isfinite(pose).all() and 0.5 < np.linalg.norm(pose[3:]) < 1.5:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = quat_to_rotation(pose[3:] / np.linalg.norm(pose[3:])), pose[:3]
        return out
    raise ValueError(f"goal_pose must be a finite (4, 4) pose or (7,) xyz + unit quaternion wxyz, got shape "
                     f"{pose.shape}")


class PointCloudExpert(GlobalExpert):
    """OMPL joint-space planner on the observed point cloud (module doc). Arguments as
    :class:`GlobalExpert` (default ``time_limit`` 1 s, RRTConnect, 50 waypoints), plus the
    :class:`PointCloudChecker` settings (``threshold``, ``endpoint_tolerance``, ``endpoint_radius``,
    ``self_margin``; ``validity_resolution`` is its motion resolution) and ``geometry_kwargs`` for
    :class:`PointCloudGeometry` (``margin``, ``backend``)."""

    def __init__(self, planner: str = "rrtconnect", time_limit: float = 1.0, validity_resolution: float = 0.05,
                 band_resolution: float = 0.01,
                 threshold: float = 0.005, endpoint_tolerance: float = 0.02, endpoint_radius: float = 0.3,
                 self_margin: float = 0.0, shortcut_steps: int = 50, max_deviation: float = 0.1,
                 num_waypoints: int = 50, seed: int = 0, device: str | torch.device = "cpu",
                 planner_range: float | None = None, geometry_kwargs: dict | None = None):
        super().__init__(planner=planner, time_limit=time_limit, validity_resolution=validity_resolution,
                         band_resolution=band_resolution, verify_resolution=band_resolution,
                         shortcut_steps=shortcut_steps, max_deviation=max_deviation, num_waypoints=num_waypoints,
                         seed=seed, device=device, planner_range=planner_range)
        _check_settings(threshold, endpoint_tolerance, endpoint_radius, self_margin, validity_resolution)
        self.checker_settings = dict(threshold=float(threshold), endpoint_tolerance=float(endpoint_tolerance),
                                     endpoint_radius=float(endpoint_radius), self_margin=float(self_margin))
        self.geometry_kwargs = dict(geometry_kwargs or {})

    def checker(self, points) -> PointCloudChecker:
        """The validity checker of an observation's points (P, 4) (label-1 rows) or obstacle points (P, 3)."""
        pts = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] not in (3, 4):
            raise ValueError(f"points must be (P, 4) observation rows or (P, 3) obstacle points, got {pts.shape}")
        kwargs = dict(device=self.device, **self.geometry_kwargs)
        geometry = PointCloudGeometry.from_observation(pts, **kwargs) if pts.shape[1] == 4 else \
            PointCloudGeometry(pts, **kwargs)
        return PointCloudChecker(geometry, resolution=self.validity_resolution, band_resolution=self.band_resolution,
                                 device=self.device, **self.checker_settings)

    def _goal_from_ik(self, checker: PointCloudChecker, q_start, goal_pose, seed: int):
        """The IK solution nearest q_start that :meth:`PointCloudChecker.endpoint_valid` accepts (None if
        none); the checker is then relaxed around q_start and it."""
        q_goal = ik_goal(goal_pose, q_start, checker.endpoint_valid, seed)
        if q_goal is not None:
            checker.set_endpoints(np.stack([q_start, q_goal]))
        return q_goal

    def solve(self, query, seed: int | None = None) -> ExpertResult:
        """Plan ``query`` = (points, q_start (7,), goal pose ((4, 4) or (7,) xyz + wxyz)) from the observation
        alone. An unsolved query gives ``success`` False with a ``reason``; bad input raises ValueError."""
        if not isinstance(query, (tuple, list)) or len(query) != 3:
            raise ValueError("query must be a tuple (points, q_start, goal_pose) of one observation")
        points, q_start, goal_pose = query
        q_start = np.asarray(q_start.detach().cpu() if isinstance(q_start, torch.Tensor) else q_start, np.float64)
        if q_start.shape != (7,) or not np.isfinite(q_start).all():
            raise ValueError(f"q_start must be a finite (7,) configuration, got shape {q_start.shape}")
        goal = _goal_matrix(goal_pose)
        seed = self.seed if seed is None else check_seed(seed)
        t_total = time.perf_counter()
        return self._solve_with(self.checker(points), q_start, None, goal, seed, t_total)

    def _verify(self, checker: PointCloudChecker, traj: np.ndarray) -> str | None:
        """None when the cloud checker accepts the 50-waypoint polyline of ``traj`` (module doc, step 4)."""
        if checker.path_valid(traj, include_start=True):
            return None
        return "the timed path leaves the point-cloud free space"
