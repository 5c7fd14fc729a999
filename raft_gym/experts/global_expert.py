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
   limits) at ``verify_resolution`` (finer than the planner's resolutions). A failure retries the time
   parametrisation with the blend deviation quartered, then with sharp corners (stops aligned to samples:
   the 50 waypoints' polyline is then the simplified path itself); if that fails too the query is dropped,
   with the reason in :attr:`ExpertResult.reason`, never returned as a success.

Measured (RRTConnect, defaults, 40 sampled problems: 10 per family, 6 task-oriented + 2 + 2 neutral, shared
2-core CPU): 36 verified within the 2 s limit (tabletop 10, cubby 9, merged cubby 10, dresser 7; 36 with 5 s,
37 with 20 s); 0.19 s CPU per verified demo on the solved problems (OMPL solve 0.08, simplification 0.055,
timing 0.008, pybullet verification 0.034; validator calls ≈ 72, 1.7 ms each, 92 % of it in the sphere
pass), 0.41 s per verified demo counting the time spent on the unsolved ones. With 5 s, BIT* verified 32
and AORRTC 37 of the 40, at 2× and 3.7× RRTConnect's CPU per solved problem.

Determinism: ``ompl.util.RNG.setSeed`` is called before any OMPL object of a query is created, so the
planner's and simplifier's generators (created per query) replay exactly for a given seed. Caveats: OMPL
logs an error when the seed is changed after its first use (silenced here; it only concerns generators
created earlier, and none are reused). The planner stops at its first exact solution, so the result does
not depend on timing — but whether that solution comes before ``time_limit`` does (machine speed, load).
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from raft_gym.experts.timing import time_parametrize
from raft_gym.geometry.sdf import PreparedScene, prepare_scene, scene_sdf
from raft_gym.problems import PlanningProblem
from raft_gym.robot import JOINT_LIMITS, LINK_NAMES, solve_ik
from raft_gym.robot.spheres import SphereModel, load_collision_spheres, load_self_collision_spheres
from raft_gym.scene.primitives import Primitives
from raft_gym.sim.verifier import BulletVerifier

__all__ = ["ExpertResult", "GlobalExpert", "ConfigChecker", "BatchedMotionValidator", "PLANNERS", "BOUNDS_MARGIN"]

PLANNERS = ("rrtconnect", "bitstar", "aorrtc")
BOUNDS_MARGIN = 1e-3  # rad, spec §3.1


def _interpolate(a: np.ndarray, b: np.ndarray, resolution: float, include_start: bool = False) -> np.ndarray:
    """Configurations along a → b with max joint step ≤ resolution (b included; a only if asked)."""
    n = max(1, math.ceil(float(np.abs(b - a).max()) / resolution))
    t = np.arange(0 if include_start else 1, n + 1)[:, None] / n
    return a + t * (b - a)


def check_configs(q) -> np.ndarray:
    """Configurations q as a contiguous float64 (N ≥ 1, 7) array; ValueError unless finite of that shape."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 1 or q.shape[1] != 7 or not np.isfinite(q).all():
        raise ValueError(f"configurations must be a finite (N >= 1, 7) array, got shape {q.shape}")
    return q


def _densify(path: np.ndarray, resolution: float) -> np.ndarray:
    """path (K, 7) with every segment interpolated at ``resolution`` (all K points kept)."""
    return np.concatenate([path[:1]] + [_interpolate(a, b, resolution) for a, b in zip(path[:-1], path[1:])])


def _segments_around(flagged: np.ndarray, first: int, count: int) -> np.ndarray:
    """Indices k (1 ≤ k < count) of the segments full[k − 1] → full[k] of a densified path of ``count``
    samples that touch a flagged sample (``flagged[i]`` is about sample first + i)."""
    around = np.flatnonzero(flagged) + first
    ends = np.unique(np.concatenate([around, around + 1]))
    return ends[(ends >= 1) & (ends < count)]


class _SphereSets:
    """The scene set (base spheres dropped) and the self set of spheres as one :class:`SphereModel`, so that
    one pass of its fused joint chain — the main per-call cost at planner batch sizes — serves both checks.
    ``clearance_and_self(q)`` gives the same values as ``config_clearance`` and ``self_distance``."""

    def __init__(self, scene: PreparedScene, dtype: torch.dtype, device: torch.device):
        scene_model, self_model = load_collision_spheres(), load_self_collision_spheres()
        rows, scene_idx, self_idx = {}, [], []
        for name in LINK_NAMES:  # SphereModel keeps the link order and the order within a link
            for model, sink in ((scene_model, scene_idx), (self_model, self_idx)):
                if name not in model.link_names:
                    continue
                mask = model.link_index == model.link_names.index(name)
                if model is scene_model:
                    mask &= ~model.is_base  # bullet never reports the fixed base against the scene
                start = sum(len(r) for r in rows.values())
                rows.setdefault(name, []).extend(
                    torch.cat([model.local_centers[mask], model.radii[mask, None]], 1).tolist())
                sink.extend(range(start, start + int(mask.sum())))
        self.model, self.scene = SphereModel(rows), scene
        as_t = lambda x: x.to(device=device, dtype=dtype)  # noqa: E731
        self.scene_idx, self.self_idx = torch.tensor(scene_idx, device=device), torch.tensor(self_idx, device=device)
        self.scene_radii = as_t(scene_model.radii[~scene_model.is_base])
        i, j = self_model.self_pairs.unbind(1)
        offset = torch.full((self_model.num_spheres,) * 2, -torch.inf, dtype=torch.float64)
        offset[i, j] = self_model.radii[i] + self_model.radii[j]
        self.pair_offset = as_t(offset)  # ‖c_i − c_j‖ − offset: the pair's gap, +inf for unchecked pairs

    def clearance_and_self(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(scene clearance (N,), self distance (N,)) at configurations q (N, 7)."""
        c = self.model.centers(q)
        sc = c[:, self.scene_idx]
        clear = (scene_sdf(sc.reshape(1, -1, 3), self.scene).reshape(sc.shape[:2]) - self.scene_radii).amin(1)
        own = c[:, self.self_idx]
        dist = torch.cdist(own, own, compute_mode="donot_use_mm_for_euclid_dist")
        return clear, (dist - self.pair_offset).flatten(1).amin(1)


class ConfigChecker:
    """Collision validity of Panda configurations and straight joint-space motions in one scene.

    The sphere models decide where they are sure and pybullet (robot meshes, ``verifier``) decides the rest:

    * scene: the conservative sphere set (clearance ≥ 0 ⇒ pybullet free) — clearance ≥ 0 is free,
      clearance < −``scene_band`` a collision, in between pybullet decides (the spheres over-cover the meshes
      by up to ~3 cm, and the problems' pybullet-free start / goal configurations often sit there);
    * self: MπNets' self-collision spheres (spec §7.2, part of the rule) — distance < −``self_band`` (0: the
      rule itself) is a collision, ≥ ``self_margin`` free, in between pybullet decides (the rule's bullet
      self contacts and the generator's low-detail contacts).

    Without a ``verifier`` the pybullet band counts as collision — and since some pair of MπNets' spheres is
    always within a few mm (the largest gap over 2,000 uniform configurations is 6 mm), that rejects nearly
    every configuration: pass one. A motion (:meth:`path_valid`) is sampled at
    ``resolution`` (max joint step, rad) and checked in one batched sphere pass. Between two samples the
    clearance can dip (measured on random 0.05 rad steps near obstacles: ≤ 4 mm for 99.9 %, 7 mm seen; 0.02
    rad steps: ≤ 0.6 mm), and pybullet decides a sample with no margin at all, so around every sample with
    scene clearance below ``margin`` (m), self distance below ``self_margin`` or in a pybullet band, the motion
    is re-sampled at ``band_resolution`` and those samples are decided as single configurations (pybullet in
    chunks of 16 with an early exit). ``stats()`` counts calls, configurations and time per part.
    """

    def __init__(self, obstacles, verifier: BulletVerifier | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, resolution: float = 0.05, band_resolution: float = 0.01,
                 margin: float = 0.01, scene_band: float = 0.03, self_margin: float = 0.02, self_band: float = 0.0):
        for name, value in (("resolution", resolution), ("band_resolution", band_resolution)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of radians, got {value!r}")
        for name, value in (("margin", margin), ("scene_band", scene_band), ("self_margin", self_margin),
                            ("self_band", self_band)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
        self.device, self.dtype = torch.device(device), dtype
        prims = obstacles if isinstance(obstacles, Primitives) else Primitives.from_scene(list(obstacles))
        self.spheres = _SphereSets(prepare_scene(prims.to(self.device, dtype), dtype, self.device), dtype,
                                   self.device)
        self.verifier = verifier
        self.resolution, self.band_resolution = float(resolution), float(band_resolution)
        self.margin, self.scene_band, self.self_margin, self.self_band = margin, scene_band, self_margin, self_band
        self._counts = dict(calls=0, configs=0, bullet_configs=0)
        self._times = dict(spheres=0.0, bullet=0.0)

    def _spheres(self, q: np.ndarray, margin: float, early_exit: bool) -> tuple[np.ndarray, np.ndarray]:
        """(collision (N,), unsure (N,)) by the spheres; unsure = scene clearance < ``margin`` or self distance
        < self_margin, and not a collision."""
        t = time.perf_counter()
        self._counts["configs"] += len(q)
        qt = torch.from_numpy(q).to(self.device, self.dtype)
        clear, gap = self.spheres.clearance_and_self(qt)
        hit = (clear < -self.scene_band) | (gap < -self.self_band)
        if early_exit and bool(hit.any()):
            out = np.ones(len(q), bool), np.zeros(len(q), bool)
        else:
            out = hit.cpu().numpy(), (~hit & ((clear < margin) | (gap < self.self_margin))).cpu().numpy()
        self._times["spheres"] += time.perf_counter() - t
        return out

    def _bullet(self, q: np.ndarray, early_exit: bool) -> np.ndarray:
        """(N,) bool: configurations q (N, 7) that violate MπNets' generator rule (the verifier's)."""
        out = np.ones(len(q), bool)
        if self.verifier is None:
            return out
        t = time.perf_counter()
        for s in range(0, len(q), 16):
            out[s:s + 16] = ~self.verifier.generator_valid(q[s:s + 16])
            self._counts["bullet_configs"] += len(q[s:s + 16])
            if early_exit and out[s:s + 16].any():
                break
        self._times["bullet"] += time.perf_counter() - t
        return out

    def _decide(self, q: np.ndarray, early_exit: bool) -> np.ndarray:
        """(N,) bool validity of single configurations: spheres, then pybullet for the bands."""
        hit, unsure = self._spheres(q, 0.0, early_exit)
        if unsure.any() and not (early_exit and hit.any()):
            hit[unsure] = self._bullet(q[unsure], early_exit)
        return ~hit

    def valid(self, q) -> np.ndarray:
        """(N,) bool: configuration q[n] of q (N, 7) is collision-free (scene and self)."""
        self._counts["calls"] += 1
        return self._decide(check_configs(q), early_exit=False)

    def all_valid(self, q) -> bool:
        """Every configuration of q (N, 7) is collision-free (stops at the first collision found)."""
        self._counts["calls"] += 1
        return bool(self._decide(check_configs(q), early_exit=True).all())

    def path_valid(self, path, include_start: bool = False) -> bool:
        """The piecewise-linear joint path (K, 7) is collision-free (see the class docstring). The first
        waypoint is checked only if ``include_start`` (OMPL's convention: a motion's start is valid)."""
        self._counts["calls"] += 1
        full = _densify(check_configs(path), self.resolution)
        first = 0 if include_start else 1
        if len(full) <= 1:
            return len(full) == first or bool(self._decide(full, early_exit=True).all())
        hit, unsure = self._spheres(full[first:], self.margin, early_exit=True)
        if hit.any():
            return False
        if not unsure.any():
            return True
        ends = _segments_around(unsure, first, len(full))
        fine = np.concatenate([_interpolate(full[k - 1], full[k], self.band_resolution,
                                            include_start=k - 1 >= first) for k in ends])
        return bool(self._decide(fine, early_exit=True).all())

    def stats(self) -> dict:
        return {**self._counts, **{f"{k}_time": v for k, v in self._times.items()}}


def _ompl():
    from ompl import base as ob, geometric as og, util as ou  # noqa: PLC0415  (heavy; only when planning)

    return ob, og, ou


@contextlib.contextmanager
def _seeded_ompl(seed: int):
    """OMPL's (base, geometric) modules, its generator seeded from ``seed`` (OMPL ignores seed 0) and its log
    silenced for the block (it logs "Random number generation already started", see the module doc)."""
    ob, og, ou = _ompl()
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(seed % (2**31 - 2) + 1)
        yield ob, og
    finally:
        ou.setLogLevel(level)


def _set_bounds(space, lo: np.ndarray, hi: np.ndarray) -> None:
    """Bound the real-vector part of an OMPL state space to [lo, hi] (one entry per dimension)."""
    bounds = _ompl()[0].RealVectorBounds(len(lo))
    for i in range(len(lo)):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)


def _setup_planner(ss, planner: str, time_limit: float, planner_range: float | None = None):
    """Give the OMPL SimpleSetup ``ss`` the planner named in PLANNERS (``planner_range``: the RRTConnect / AORRTC
    extension length) and set it up; returns the termination condition: ``time_limit`` s or the first exact
    solution."""
    ob, og, _ = _ompl()
    algorithm = {"rrtconnect": og.RRTConnect, "bitstar": og.BITstar, "aorrtc": og.AORRTC}[planner](
        ss.getSpaceInformation())
    if planner == "bitstar":
        algorithm.setStopOnSolnImprovement(True)  # else BIT* keeps improving until the time limit
    elif planner_range is not None:
        algorithm.setRange(planner_range)
    ss.setPlanner(algorithm)  # before setup(): the other order segfaults in these bindings
    ss.setup()
    return ob.plannerOrTerminationCondition(ob.timedPlannerTerminationCondition(time_limit),
                                            ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()))


@dataclass
class ExpertResult:
    """Outcome of one query. On success ``trajectory`` (H, 7) float64 equally spaced in ``times`` (H,) over
    ``duration`` s, starting exactly at q_start and ending exactly at ``q_goal``; ``raw_path`` (the planner's
    states) and ``path`` (after simplification) are (M, 7). On failure ``reason`` says which step failed and
    the fields of the steps not reached are None. ``planning_time`` is the OMPL solve time (s);
    ``timings`` the wall time (s) of every step; ``stats`` the validity / motion call counts."""

    success: bool
    planner: str
    reason: str | None = None
    trajectory: np.ndarray | None = None
    times: np.ndarray | None = None
    duration: float | None = None
    planning_time: float | None = None
    raw_path: np.ndarray | None = None
    path: np.ndarray | None = None
    q_goal: np.ndarray | None = None
    seed: int | None = None
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def check_positive_numbers(values: dict) -> None:
    """ValueError naming the first entry of ``values`` (name → value) that is not a finite number > 0."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")


def check_seed(seed) -> int:
    """A query seed: a non-negative integer (Python or numpy), as int."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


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
    ob = _ompl()[0]

    class _Validator(ob.MotionValidator):
        def __init__(self, si, checker: ConfigChecker):
            super().__init__(si)
            self.checker = checker
            self.valid_count = self.invalid_count = 0

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802  (OMPL's name)
            ok = self.checker.path_valid(np.stack([_state_to_numpy(s1), _state_to_numpy(s2)]))
            if ok:
                self.valid_count += 1
            else:
                self.invalid_count += 1
            return ok

    return _Validator


def BatchedMotionValidator(si, checker: ConfigChecker):  # noqa: N802  (a class factory)
    """An ``ompl.base.MotionValidator`` that checks the segment s1 → s2 (s1 assumed valid, as OMPL's
    discrete validator does) by one :meth:`ConfigChecker.path_valid` call (one batched sphere pass).
    It counts ``valid_count`` / ``invalid_count``; keep a Python reference while OMPL uses it."""
    return _motion_validator_class()(si, checker)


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
    ``checker_kwargs`` go to :class:`ConfigChecker` (bands and margins).
    """

    def __init__(self, planner: str = "rrtconnect", time_limit: float = 2.0, validity_resolution: float = 0.05,
                 band_resolution: float = 0.01, verify_resolution: float = 0.005, shortcut_steps: int = 50,
                 smooth_bspline: bool = False, max_deviation: float = 0.1, num_waypoints: int = 50, seed: int = 0,
                 device: str | torch.device = "cpu", planner_range: float | None = None,
                 checker_kwargs: dict | None = None):
        if planner not in PLANNERS:
            raise ValueError(f"planner must be one of {PLANNERS}, got {planner!r}")
        check_positive_numbers({"time_limit": time_limit, "validity_resolution": validity_resolution,
                                "planner_range": 1.0 if planner_range is None else planner_range})
        for name, value in (("band_resolution", band_resolution), ("verify_resolution", verify_resolution)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= validity_resolution:
                raise ValueError(f"{name} must be in (0, validity_resolution = {validity_resolution}], got {value!r}")
        if verify_resolution >= validity_resolution:
            raise ValueError(f"verify_resolution must be finer than validity_resolution = {validity_resolution}, "
                             f"got {verify_resolution!r}")
        if not (isinstance(max_deviation, (int, float)) and math.isfinite(max_deviation) and max_deviation >= 0):
            raise ValueError(f"max_deviation must be a finite number ≥ 0, got {max_deviation!r}")
        for name, value, low in (("num_waypoints", num_waypoints, 2), ("shortcut_steps", shortcut_steps, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int ≥ {low}, got {value!r}")
        self.planner, self.time_limit = planner, float(time_limit)
        self.validity_resolution, self.band_resolution = float(validity_resolution), float(band_resolution)
        self.verify_resolution = float(verify_resolution)
        self.shortcut_steps, self.smooth_bspline = shortcut_steps, bool(smooth_bspline)
        self.max_deviation, self.num_waypoints = float(max_deviation), num_waypoints
        self.seed, self.device = check_seed(seed), torch.device(device)
        self.planner_range = None if planner_range is None else float(planner_range)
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
            result.reason = f"no exact solution within {self.time_limit:g} s ({status})"
            return
        self._time_and_verify(result, checker, result.path)

    def _goal_from_ik(self, checker: ConfigChecker, q_start, goal_pose, seed: int):
        return ik_goal(goal_pose, q_start, checker.valid, seed)

    def _ompl_plan(self, result: ExpertResult, checker: ConfigChecker, q_start, q_goal, seed: int) -> str:
        """OMPL set-up, solve and simplification; fills raw_path / path on success, returns the status."""
        timings, stats = result.timings, result.stats
        t = time.perf_counter()
        with _seeded_ompl(seed) as (ob, og):
            space = ob.RealVectorStateSpace(7)
            _set_bounds(space, np.minimum(JOINT_LIMITS[:, 0].numpy() + BOUNDS_MARGIN, np.minimum(q_start, q_goal)),
                        np.maximum(JOINT_LIMITS[:, 1].numpy() - BOUNDS_MARGIN, np.maximum(q_start, q_goal)))
            ss = og.SimpleSetup(space)
            si = ss.getSpaceInformation()
            ss.setStateValidityChecker(lambda state: checker.all_valid(_state_to_numpy(state)[None]))
            validator = BatchedMotionValidator(si, checker)
            si.setMotionValidator(validator)
            start, goal = si.allocState(), si.allocState()
            for i in range(7):
                start[i], goal[i] = float(q_start[i]), float(q_goal[i])
            ss.setStartAndGoalStates(start, goal)
            ptc = _setup_planner(ss, self.planner, self.time_limit, self.planner_range)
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
            traj, times = timed.resample(self.num_waypoints)
            timings["retime"] += time.perf_counter() - t
            t = time.perf_counter()
            reason = self._verify(checker, traj)
            timings["verify"] += time.perf_counter() - t
            result.stats["retime_attempts"] = attempt + 1
            if reason is None:
                result.trajectory, result.times, result.duration = traj, times, float(times[-1])
                result.success = True
                return
        result.reason = reason

    def _verify(self, checker: ConfigChecker, traj: np.ndarray) -> str | None:
        """None when MπNets' generator rule (at ``verify_resolution``) accepts ``traj``, else why not."""
        check = self.verifier.check_trajectory(traj, resolution=self.verify_resolution)
        if not check.generator_violation:
            return None
        what = [name for name, bad in (("scene collision", check.in_collision),
                                       ("self collision", check.in_self_collision),
                                       ("joint limit violation", check.violates_joint_limits)) if bad]
        return f"verification failed: {', '.join(what) or 'low-detail bullet contact'}"
