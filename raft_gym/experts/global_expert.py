"""The global expert (benchmark spec §3.1): an OMPL plan in joint space, smoothed, timed and re-verified.

Pipeline of :meth:`GlobalExpert.solve`:

1. Goal configuration: ``problem.q_goal`` when present, else the collision-free IK solution nearest to
   q_start (:func:`raft_gym.robot.solve_ik`, validity by :class:`ConfigChecker`).
2. OMPL ``RealVectorStateSpace(7)``, bounds = the real joint limits shrunk by 1e−3 (widened to contain
   q_start / q_goal when those lie in the shrunk margin), planner RRTConnect, BIT* or AORRTC, stopped at
   the first exact solution or at ``time_limit``.
3. Validity = :class:`ConfigChecker` (our sphere models, pybullet only where the spheres are unsure); a
   motion is checked by :class:`BatchedMotionValidator` in *one* call with one batched sphere pass over all
   its interpolated configurations (max joint step ≤ ``validity_resolution`` rad), instead of one Python
   callback per state (the per-call overhead dominates: measured ≈ 1.5 ms for 1 configuration, ≈ 3.5 ms for
   50, on the shared 2-core CPU).
4. OMPL simplification through the same validator: ``reduceVertices`` and ``partialShortcutPath``
   (``smoothBSpline`` optional: it costs one call per new state), then
   :func:`raft_gym.experts.timing.time_parametrize` (corner blends of ``max_deviation`` rad) resampled to
   ``num_waypoints`` configurations equally spaced in time.
5. Every output is verified by :class:`raft_gym.sim.BulletVerifier` (robot meshes, scene + self collision,
   limits) at ``verify_resolution`` (finer than the planner's resolutions; the high-detail self query skipped
   where the checker's self spheres vouch for it, :data:`raft_gym.experts.config_checker.VOUCHED_SELF_GAP`).
   A failure retries the time parametrisation with the blend deviation quartered, then with sharp corners
   (stops aligned to samples: the 50 waypoints' polyline is then the simplified path itself); if that fails
   too the query is dropped, with the reason in :attr:`ExpertResult.reason`, never returned as a success.

Measured (RRTConnect, defaults, 40 sampled problems: 10 per family, 6 task-oriented + 2 + 2 neutral, shared
2-core CPU): 36 verified within the 2 s limit (tabletop 10, cubby 9, merged cubby 10, dresser 7; 36 with 5 s,
37 with 20 s); 0.19 s CPU per verified demo on the solved problems (OMPL solve 0.08, simplification 0.055,
timing 0.008, pybullet verification 0.034; validator calls ≈ 72, 1.7 ms each, 92 % of it in the sphere
pass), 0.41 s per verified demo counting the time spent on the unsolved ones. With 5 s, BIT* verified 32
and AORRTC 37 of the 40, at 2× and 3.7× RRTConnect's CPU per solved problem.

Cost (issue 16, ``benchmarks/bench_expert_cost.py``, one thread, CPU seconds, the shared 2-core box at load
3.7–7.5; docs/RESULTS.md): the same verdicts and the same trajectories as a3f48b4 (bit for bit on its 22 fixed
solvable problems), 0.10–0.16 s CPU per verified demo there against 0.31–0.41 s at a3f48b4 (2.5–3.1×) and
0.22–0.26 s at c9a7d4e (before MπNets' rule; 1.6–2.2×). The sphere passes run as compiled float64 screens
(:mod:`raft_gym.geometry.sphere_kernel`; the torch pass decides only values within 2e-5 m of a threshold), the
generator's rule skips the high-detail model after a low-detail contact, and earlier (9dc587e → a3f48b4)
MπNets' link6–hand sphere pair, always within 6 mm, stopped sending every state to pybullet
(:data:`raft_gym.experts.config_checker.RIGID_SELF_PAIR`: bullet never reports it) and RRT-Connect's state
check moved into the motion's one batched check. What remains per solved problem: the final pybullet
verification ≈ 45 %, OMPL with its motion checks ≈ 30 % (pybullet in the bands ≈ 13 %), retiming ≈ 11 %.

Determinism: ``ompl.util.RNG.setSeed`` is called before any OMPL object of a query is created, so the
planner's and simplifier's generators (created per query) replay exactly for a given seed. Caveats: OMPL
logs an error when the seed is changed after its first use (silenced here; it only concerns generators
created earlier, and none are reused). The planner stops at its first exact solution, so the result does
not depend on timing — but whether that solution comes before ``time_limit`` does (machine speed; with
``clock="wall"`` also the machine's load).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from raft_gym.experts.config_checker import ConfigChecker
from raft_gym.experts.ompl_tools import CLOCKS, PLANNERS, ompl_modules, seeded_ompl, set_bounds, setup_planner
from raft_gym.experts.timing import time_parametrize
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, solve_ik
from raft_gym.sim.verifier import BulletVerifier, interpolate_segments
from raft_gym.validate import check_choice, check_int, check_number, check_positive_numbers, check_seed

__all__ = ["ExpertResult", "GlobalExpert", "PybulletExpert", "BatchedMotionValidator", "BOUNDS_MARGIN", "ik_goal"]

BOUNDS_MARGIN = 1e-3  # rad, spec §3.1
MERGE_STATE_CHECKS = True


@dataclass
class ExpertResult:
    """Outcome of one query. On success ``trajectory`` (H, 7) float64 equally spaced in ``times`` (H,) over
    ``duration`` s, starting exactly at q_start and ending exactly at ``q_goal``; ``raw_path`` (the planner's
    states) and ``path`` (after simplification) are (M, 7); ``max_deviation`` is the corner-blend deviation of
    the retry that passed, so ``trajectory`` is ``time_parametrize(path, max_deviation=max_deviation)
    .aligned(H - 1).resample(H)[0]`` bit for bit (what compact shards store instead of it). On failure
    ``reason`` says which step failed and the fields of the steps not reached are None. ``planning_time`` is the
    OMPL solve time (s); ``timings`` the wall time (s) of every step; ``stats`` the validity / motion call
    counts."""

    success: bool
    planner: str
    reason: str | None = None
    trajectory: np.ndarray | None = None
    times: np.ndarray | None = None
    duration: float | None = None
    planning_time: float | None = None
    raw_path: np.ndarray | None = None
    path: np.ndarray | None = None
    max_deviation: float | None = None
    q_goal: np.ndarray | None = None
    seed: int | None = None
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def ik_goal(goal_pose, q_start: np.ndarray, valid, seed: int) -> np.ndarray | None:
    """The IK solution (7,) of ``goal_pose`` nearest q_start that ``valid`` ((N, 7) array → (N,) bool) accepts,
    or None (:func:`raft_gym.robot.solve_ik`)."""
    ik = solve_ik(torch.as_tensor(goal_pose, dtype=torch.float64), num_solutions=1,
                  reference=torch.as_tensor(q_start),
                  collision_fn=lambda q: torch.from_numpy(~valid(q.double().cpu().numpy())), seed=seed)
    if not bool(ik.valid[0, 0]):
        return None
    return ik.q[0, 0].double().numpy().copy()


class PybulletExpert:
    """An expert that owns a pybullet verifier, opened on first use and released by :meth:`close` (or at the end
    of a ``with`` block; a later query opens a new one)."""

    _verifier: BulletVerifier | None = None

    @property
    def verifier(self) -> BulletVerifier:
        """The pybullet verifier of this expert's checks."""
        if self._verifier is None:
            self._verifier = BulletVerifier()
        return self._verifier

    def close(self) -> None:
        """Release the pybullet client (a later query opens a new one)."""
        if self._verifier is not None:
            self._verifier.close()
            self._verifier = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _state_to_numpy(state) -> np.ndarray:
    return np.array([state[i] for i in range(7)])


def _motion_validator_class():
    ob = ompl_modules()[0]

    class _Validator(ob.MotionValidator):
        def __init__(self, si, checker: ConfigChecker, include_start: bool = False):
            super().__init__(si)
            self.checker, self.include_start = checker, include_start
            self.valid_count = self.invalid_count = 0

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802  (OMPL's name)
            ok = self.checker.path_valid(np.stack([_state_to_numpy(s1), _state_to_numpy(s2)]), self.include_start)
            if ok:
                self.valid_count += 1
            else:
                self.invalid_count += 1
            return ok

    return _Validator


def BatchedMotionValidator(si, checker: ConfigChecker, include_start: bool = False):  # noqa: N802  (a factory)
    """An ``ompl.base.MotionValidator`` that checks the segment s1 → s2 (s1 assumed valid, as OMPL's
    discrete validator does, unless ``include_start``) by one :meth:`ConfigChecker.path_valid` call (one batched
    sphere pass). It counts ``valid_count`` / ``invalid_count``; keep a Python reference while OMPL uses it."""
    return _motion_validator_class()(si, checker, include_start)


class GlobalExpert(PybulletExpert):
    """OMPL joint-space expert: our sphere checker, simplification, time parametrisation, pybullet verification.

    ``planner`` in PLANNERS; ``time_limit`` s of OMPL solve per query (2 s: see the measurements above); ``validity_resolution`` (rad, max joint
    step) of motion checks, ``band_resolution`` where pybullet decides (see :class:`ConfigChecker`),
    ``verify_resolution`` of the final pybullet check (finer than ``validity_resolution``);
    ``shortcut_steps`` of OMPL's ``partialShortcutPath`` after ``reduceVertices`` (0: no simplification),
    ``smooth_bspline`` adds OMPL's ``smoothBSpline`` (smoother, ~5× the simplification cost: one validator
    call per new state); ``max_deviation`` the corner blends of the time parametrisation; ``num_waypoints``
    of the output; ``seed`` the default query seed; ``device`` of the sphere checks; ``planner_range``
    the RRTConnect / AORRTC extension length (rad, L2; None: OMPL's 0.2 × the space's extent);
    ``clock`` of ``time_limit``: "wall" (OMPL's timer, MπNets' semantics) or "cpu" (this process's CPU time: a
    query gets the same work however loaded the machine is); ``checker_kwargs`` go to :class:`ConfigChecker`
    (bands and margins).
    """

    def __init__(self, planner: str = "rrtconnect", time_limit: float = 2.0, validity_resolution: float = 0.05,
                 band_resolution: float = 0.01, verify_resolution: float = 0.005, shortcut_steps: int = 50,
                 smooth_bspline: bool = False, max_deviation: float = 0.1, num_waypoints: int = 50, seed: int = 0,
                 device: str | torch.device = "cpu", planner_range: float | None = None, clock: str = "wall",
                 checker_kwargs: dict | None = None):
        check_choice("planner", planner, PLANNERS)
        check_choice("clock", clock, CLOCKS)
        check_positive_numbers({"time_limit": time_limit, "validity_resolution": validity_resolution,
                                "planner_range": 1.0 if planner_range is None else planner_range})
        for name, value in (("band_resolution", band_resolution), ("verify_resolution", verify_resolution)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= validity_resolution:
                raise ValueError(f"{name} must be in (0, validity_resolution = {validity_resolution}], got {value!r}")
        if verify_resolution >= validity_resolution:
            raise ValueError(f"verify_resolution must be finer than validity_resolution = {validity_resolution}, "
                             f"got {verify_resolution!r}")
        max_deviation = check_number("max_deviation", max_deviation, minimum=0)
        num_waypoints, shortcut_steps = check_int("num_waypoints", num_waypoints, 2), check_int("shortcut_steps",
                                                                                                 shortcut_steps, 0)
        self.planner, self.time_limit = planner, float(time_limit)
        self.validity_resolution, self.band_resolution = float(validity_resolution), float(band_resolution)
        self.verify_resolution = float(verify_resolution)
        self.shortcut_steps, self.smooth_bspline = shortcut_steps, bool(smooth_bspline)
        self.max_deviation, self.num_waypoints = float(max_deviation), num_waypoints
        self.seed, self.device = check_seed(seed), torch.device(device)
        self.planner_range, self.clock = None if planner_range is None else float(planner_range), clock
        self.checker_kwargs = dict(checker_kwargs or {})
        self.last_result: ExpertResult | None = None

    # ------------------------------------------------------------------ queries
    def plan(self, query, seed: int | None = None) -> ExpertResult | None:
        """The verified result of :meth:`solve`, or None on failure (see :attr:`last_result` for the reason)."""
        result = self.solve(query, seed)
        return result if result.success else None

    def solve(self, query, seed: int | None = None) -> ExpertResult:
        """Plan ``query``: a :class:`PlanningProblem` or a tuple (obstacles, q_start, q_goal). An unsolvable
        query gives ``success`` False with a ``reason``; bad input raises ValueError."""
        obstacles, q_start, q_goal, goal_pose = self._unpack(query)
        seed = self.seed if seed is None else check_seed(seed)
        t_total = time.perf_counter()
        self.verifier.set_scene(obstacles)
        checker = ConfigChecker(obstacles, verifier=self.verifier, device=self.device,
                                resolution=self.validity_resolution, band_resolution=self.band_resolution,
                                **self.checker_kwargs)
        return self._solve_with(checker, q_start, q_goal, goal_pose, seed, t_total)

    def _solve_with(self, checker, q_start, q_goal, goal_pose, seed: int, t_total: float) -> ExpertResult:
        """The result of the pipeline with ``checker``: ``timings["total"]`` counts from ``t_total``, the
        checker's stats are added and it becomes :attr:`last_result`, also when a step raises."""
        result = ExpertResult(success=False, planner=self.planner, seed=seed)
        try:
            self._run(result, checker, q_start, q_goal, goal_pose, seed)
        finally:
            result.timings["total"] = time.perf_counter() - t_total
            result.stats.update(checker.stats())
            self.last_result = result
        return result

    def _unpack(self, query):
        if isinstance(query, PlanningProblem):
            return query.obstacles, query.q_start, query.q_goal, query.goal_pose
        if isinstance(query, (tuple, list)) and len(query) == 3:
            obstacles, q_start, q_goal = query
            q_start, q_goal = (np.asarray(torch.as_tensor(q).detach().cpu(), dtype=np.float64)
                               for q in (q_start, q_goal))
            for name, q in (("q_start", q_start), ("q_goal", q_goal)):
                if q.shape != (7,) or not np.isfinite(q).all():
                    raise ValueError(f"{name} must be a finite (7,) configuration, got shape {q.shape}")
            return list(obstacles), q_start, q_goal, None
        raise ValueError("query must be a PlanningProblem or a tuple (obstacles, q_start, q_goal)")

    def _run(self, result: ExpertResult, checker: ConfigChecker, q_start, q_goal, goal_pose, seed: int) -> None:
        if q_goal is None:
            t = time.perf_counter()
            q_goal = self._goal_from_ik(checker, q_start, goal_pose, seed)
            result.timings["ik"] = time.perf_counter() - t
            if q_goal is None:
                result.reason = "no collision-free IK solution for the goal pose"
                return
        result.q_goal = q_goal
        limits = JOINT_LIMITS.numpy()
        for name, q in (("q_start", q_start), ("q_goal", q_goal)):
            if ((q < limits[:, 0]) | (q > limits[:, 1])).any():
                result.reason = f"{name} is outside the joint limits"
                return
            if not checker.all_valid(q[None]):
                result.reason = f"{name} is in collision"
                return
        status = self._ompl_plan(result, checker, q_start, q_goal, seed)
        if result.path is None:
            cpu = " of CPU" if self.clock == "cpu" else ""
            result.reason = f"no exact solution within {self.time_limit:g} s{cpu} ({status})"
            return
        self._time_and_verify(result, checker, result.path)

    def _goal_from_ik(self, checker: ConfigChecker, q_start, goal_pose, seed: int):
        return ik_goal(goal_pose, q_start, checker.valid, seed)

    def _ompl_plan(self, result: ExpertResult, checker: ConfigChecker, q_start, q_goal, seed: int) -> str:
        """OMPL set-up, solve and simplification; fills raw_path / path on success, returns the status."""
        timings, stats = result.timings, result.stats
        t = time.perf_counter()
        with seeded_ompl(seed) as (ob, og):
            space = ob.RealVectorStateSpace(7)
            set_bounds(space, np.minimum(JOINT_LIMITS[:, 0].numpy() + BOUNDS_MARGIN, np.minimum(q_start, q_goal)),
                        np.maximum(JOINT_LIMITS[:, 1].numpy() - BOUNDS_MARGIN, np.maximum(q_start, q_goal)))
            ss = og.SimpleSetup(space)
            si = ss.getSpaceInformation()
            # RRT-Connect checks a state only right before a motion from it (goal tree: isValid(s) && checkMotion(s,
            # t)): with the start in the motion's one batched check the verdicts are the same, one call fewer
            merged = self.planner == "rrtconnect" and MERGE_STATE_CHECKS
            ss.setStateValidityChecker((lambda state: True) if merged else
                                       (lambda state: checker.all_valid(_state_to_numpy(state)[None])))
            validator = BatchedMotionValidator(si, checker, include_start=merged)
            si.setMotionValidator(validator)
            start, goal = si.allocState(), si.allocState()
            for i in range(7):
                start[i], goal[i] = float(q_start[i]), float(q_goal[i])
            ss.setStartAndGoalStates(start, goal)
            ptc = setup_planner(ss, self.planner, self.time_limit, self.planner_range, self.clock)
            timings["setup"] = time.perf_counter() - t
            t = time.perf_counter()
            status = ss.solve(ptc).asString()
            result.planning_time = timings["plan"] = time.perf_counter() - t
            stats.update(plan_motions=validator.valid_count + validator.invalid_count,
                         plan_invalid_motions=validator.invalid_count, plan_checker_calls=checker.stats()["calls"])
            if not ss.haveExactSolutionPath():
                return status
            path = ss.getSolutionPath()
            raw = np.stack([_state_to_numpy(s) for s in path.getStates()])
            t = time.perf_counter()
            if self.shortcut_steps:
                simplifier = og.PathSimplifier(si)
                simplifier.reduceVertices(path)
                simplifier.partialShortcutPath(path, self.shortcut_steps, max(1, self.shortcut_steps // 4))
                if self.smooth_bspline:
                    simplifier.smoothBSpline(path)
            timings["simplify"] = time.perf_counter() - t
            stats["simplify_motions"] = validator.valid_count + validator.invalid_count - stats["plan_motions"]
            simplified = np.stack([_state_to_numpy(s) for s in path.getStates()])
            ss.clear()
        raw[0], raw[-1], simplified[0], simplified[-1] = q_start, q_goal, q_start, q_goal
        result.raw_path, result.path = raw, simplified
        return status

    def _time_and_verify(self, result: ExpertResult, checker, path: np.ndarray) -> None:
        """Time ``path``, resample it and verify it (:meth:`_verify`): blends of max_deviation, then a quarter of
        it, then sharp corners (the samples' polyline is then the path itself); the first that passes wins."""
        timings = result.timings
        deviations = [self.max_deviation, self.max_deviation / 4, 0.0] if self.max_deviation > 0 else [0.0]
        timings["retime"] = timings["verify"] = 0.0
        for attempt, deviation in enumerate(deviations):
            t = time.perf_counter()
            timed = time_parametrize(path, max_deviation=deviation).aligned(self.num_waypoints - 1)
            result.stats["retime_attempts"] = attempt + 1
            if not np.isfinite(timed.duration):   # a rare degenerate profile (see TimedPath): this retry fails
                timings["retime"] += time.perf_counter() - t
                reason = f"time parametrisation failed (non-finite duration at max_deviation {deviation:g})"
                continue
            traj, times = timed.resample(self.num_waypoints)
            timings["retime"] += time.perf_counter() - t
            t = time.perf_counter()
            reason = self._verify(checker, traj)
            timings["verify"] += time.perf_counter() - t
            if reason is None:
                result.trajectory, result.times, result.duration = traj, times, float(times[-1])
                result.max_deviation = deviation
                result.success = True
                return
        result.reason = reason

    def _verify(self, checker: ConfigChecker, traj: np.ndarray) -> str | None:
        """None when MπNets' generator rule (at ``verify_resolution``) accepts ``traj``, else why not. The rule is
        asked of the waypoints and the interpolated configurations at once, the high-detail self query skipped
        where the checker's self spheres vouch for it (:meth:`ConfigChecker.self_clear`); the per-term check
        runs only to say why a trajectory fails."""
        dense = np.concatenate([traj, interpolate_segments(traj, self.verify_resolution)[0]])
        if self.verifier.generator_valid(dense, self_clear=checker.self_clear(dense)).all():
            return None
        check = self.verifier.check_trajectory(traj, resolution=self.verify_resolution)  # only to name the terms
        what = [name for name, bad in (("scene collision", check.in_collision),
                                       ("self collision", check.in_self_collision),
                                       ("joint limit violation", check.violates_joint_limits)) if bad]
        return f"verification failed: {', '.join(what) or 'low-detail bullet contact'}"
