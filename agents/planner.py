"""The NeurRAFT planner: K IK goals × S flow samples → spline → collision filter on the OBSERVED cloud → one plan.

Per problem of a batched env observation (paper §"Anchor-Level Flow Matching", last paragraph; §Experiments,
"sampling regimes"):

1. **IK** of the observed goal pose (xyz + wxyz): up to ``num_ik`` distinct solutions
   (:func:`raft_gym.robot.ik.solve_ik`, reference q_start, so sorted by joint distance to it) free of self
   collision (the robot's self-collision spheres, as :class:`agents.baselines.StraightLineIKAgent`; tested
   after solving ``ik_oversample``·num_ik solutions, 4× cheaper than inside solve_ik); with ``ik_scene_filter``
   the goals whose configuration touches the cloud geometry are dropped too (the paper's "feasible" goals; if that
   leaves none, the self-collision-free ones are kept and ``PlanResult.ik_scene_free`` is False). The regime's
   goals: "1x…" the feasible solution nearest q_start, "K×…" all of them. No solution at all: the goal is q_start
   (a no-motion plan) and ``ik_found`` is False.
2. **Encoder**: the observation's points are subsampled per label to the model's ``num_robot_points`` /
   ``num_obstacle_points`` (uniform without replacement, with replacement when fewer were observed; target
   points, label 2, are dropped: the model has no slot for them), and encoded ONCE per problem.
3. **Flow**: the feature is expanded to the problem's G·S candidates (S of the regime "…xS"), and ONE
   :func:`agents.flow.sample_anchors` call draws every candidate of every problem in the batch (``num_steps``
   Euler steps, endpoints re-pinned after each: candidates start exactly at q_start and end exactly at their IK
   goal). Interior anchors are clipped into the real joint limits (the action space).
4. **Spline**: :func:`raft_gym.geometry.spline.interpolate` to ``num_waypoints`` (the env's reconstruction).
5. **Filter** (no privileged geometry: :class:`raft_gym.geometry.reconstruct.PointCloudGeometry` of the observed
   obstacle points only): a candidate is *feasible* when its dense trajectory stays within the published joint
   limits, is free of the cloud (collision spheres vs points, ``margin``, ``densify``) and of self collision.
   "Free of the cloud" is relative to its own endpoints: the given start (and an IK goal) can read up to ~2 cm
   negative against the sampled cloud (9 of the 60 ``mini`` starts at the 5 mm margin), which would otherwise
   flag every candidate, so a configuration q_t may read down to min_e f_e · max(0, 1 − ‖q_t − e‖ / r), f_e =
   min(0, clearance at endpoint e) — an endpoint's reading excuses only what is within ``endpoint_radius`` r
   (0.3 rad) of it, the point-cloud OMPL reference's relaxation (``endpoint_radius`` None: min(f_start, f_goal)
   along the whole path, the rule before; it let the shortest-path selection pick candidates that cut as deep
   into an obstacle anywhere as the start sits, −4 points of K×5 on the study's validation problems). Depth is
   measured below that floor.
   **Selection** (:func:`select_candidate`): the feasible candidate with the shortest end-effector path (sum of
   right_gripper translations between consecutive waypoints); if none is feasible, the least cloud penetration
   depth among candidates without a known joint-limit / self-collision violation (all candidates if every one
   has one), ties by path length. With ``early_exit`` candidates are checked in increasing path-length order
   and checking stops at the first feasible one: the same choice at a fraction of the cost; unchecked
   candidates carry ``checked`` False (their flags are not evaluated). Self collision (the costliest check,
   ~0.1 ms per configuration) is only evaluated for cloud-free candidates.

Randomness (IK q7 samples, point subsets, flow noise) comes from one generator per :meth:`NeurRAFTPlanner.plan`
call seeded from the planner's stream: same seed and same observation batch ⇒ same plans.
``PlanResult.timings`` holds each stage's wall time for the whole batch divided by the batch size (for one
problem: its latency); ``cpu_timings`` the same in process CPU time (steadier on a shared machine). Everything runs on ``device``; the cloud's kd-tree (CPU backend) on the host.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np
import torch

from agents.baselines import goal_matrices
from agents.flow import sample_anchors
from raft_gym.geometry.reconstruct import (BACKENDS, PointCloudGeometry, configuration_clearance, densify_trajectories,
                                          endpoint_floor, trajectory_collision)
from raft_gym.geometry.spline import interpolate
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, fk, link_poses, within_limits
from raft_gym.robot.ik import solve_ik
from raft_gym.robot.spheres import SphereModel, self_collision
from raft_gym.scene.pointcloud import LABEL_OBSTACLE, LABEL_ROBOT
from raft_gym.validate import check_int, check_number, check_positive

__all__ = ["REGIMES", "REGIME_PATTERN", "STAGES", "PlannerConfig", "PlanResult", "NeurRAFTPlanner", "select_candidate",
           "ee_path_length"]

REGIMES = ("1x1", "1x5", "Kx1", "Kx5")    # the paper's; any "GxS" of REGIME_PATTERN is a regime
REGIME_PATTERN = r"[1K]x[1-9][0-9]*"
STAGES = ("ik", "encoder", "flow", "spline", "filter")


@dataclass(frozen=True)
class PlannerConfig:
    """Planner options (validated; ValueError names the field).

    ``regime``: goals × samples "GxS", G = 1 (the feasible IK goal nearest q_start) or K (all found, up to
    ``num_ik``), S ≥ 1 flow samples per goal: the paper's "1x1" | "1x5" | "Kx1" | "Kx5" (:data:`REGIMES`), or more
    samples for a test-time-compute sweep ("Kx10"). ``num_steps`` Euler
    steps; ``eps`` the velocity clip of :func:`agents.flow.velocity`. ``num_waypoints`` dense waypoints checked
    (the env's default reconstruction). IK: ``ik_min_distance`` (rad) between returned solutions,
    ``ik_q7_samples``, ``ik_oversample`` (solutions solved per goal kept, before the self-collision test),
    ``ik_scene_filter``. Cloud geometry: ``margin`` (m), ``endpoint_radius`` (rad; step 5), ``densify``
    (joint-space sub-steps per waypoint interval), ``backend`` (:data:`raft_gym.geometry.reconstruct.BACKENDS`),
    ``max_clearance`` (m; clearances above it are reported as it, which bounds the nearest-point search: flags
    and depths stay exact; None resolves every clearance, ~3-5× slower on CPU). ``early_exit`` / ``filter_chunk``:
    check candidates in path-length order in chunks of ``filter_chunk``, doubling after each, and stop at the
    first feasible one.

    Default ``margin`` = 5 mm, measured on 1,200 perturbed IK-segment trajectories of 30 ``mini`` problems
    (4096 observed obstacle points) against the true sphere-model verdict: margin 0 missed 2.3 % of the colliding
    trajectories and rejected none of the free ones; 5 mm missed 1.2 % and rejected 1.5 %; 1 cm 0.6 % / 11 %;
    2 cm 0.1 % / 24 %. The shortest-path rule favours near-contact candidates, where misses concentrate, hence
    a small positive margin.
    """

    regime: str = "Kx5"
    num_ik: int = 8
    num_steps: int = 2
    eps: float = 0.05
    num_waypoints: int = 50
    ik_min_distance: float = 0.1
    ik_q7_samples: int = 32
    ik_oversample: int = 4
    ik_scene_filter: bool = True
    margin: float = 0.005
    endpoint_radius: float | None = 0.3
    densify: int = 1
    backend: str = "auto"
    max_clearance: float | None = 0.0
    early_exit: bool = True
    filter_chunk: int = 2

    def __post_init__(self):
        if not isinstance(self.regime, str) or not re.fullmatch(REGIME_PATTERN, self.regime):
            raise ValueError(f"regime must be 1xS or KxS with S >= 1 samples a goal (e.g. {', '.join(REGIMES)}), "
                             f"got {self.regime!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for name, low in (("num_ik", 1), ("num_steps", 1), ("num_waypoints", 2),
                          ("ik_q7_samples", 1), ("ik_oversample", 1), ("densify", 1), ("filter_chunk", 1)):
            object.__setattr__(self, name, check_int(name, getattr(self, name), low))
        for name in ("ik_min_distance", "margin"):
            object.__setattr__(self, name, check_number(name, getattr(self, name), 0.0))
        check_positive("eps", self.eps)
        if self.max_clearance is not None:
            object.__setattr__(self, "max_clearance", check_number("max_clearance", self.max_clearance, 0.0))
        if self.endpoint_radius is not None:
            object.__setattr__(self, "endpoint_radius", check_positive("endpoint_radius", self.endpoint_radius))
        for name in ("ik_scene_filter", "early_exit"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")

    @property
    def single_goal(self) -> bool:
        return self.regime.startswith("1")

    @property
    def samples(self) -> int:
        """Samples per goal in this regime (its S)."""
        return int(self.regime.split("x")[1])

    @classmethod
    def from_dict(cls, d: dict) -> "PlannerConfig":
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown PlannerConfig keys: {unknown}; valid: {[f.name for f in fields(cls)]}")
        return cls(**d)


@dataclass
class PlanResult:
    """One problem's plan. Arrays are numpy (float64 radians / metres); M candidates, G goals, N anchors.

    ``anchors`` (N, 7) the chosen candidate (``candidates[chosen]``); ``candidates`` (M, N, 7);
    ``goals`` (G, 7) the goals used and ``goal_index`` (M,) each candidate's goal; ``checked`` (M,) cloud check
    done; ``collision`` (M,) the dense trajectory reaches the cloud; ``depth`` / ``min_clearance`` (M,) from
    :func:`~raft_gym.geometry.reconstruct.trajectory_collision` (NaN where unchecked; min_clearance capped at
    ``max_clearance``); ``self_checked`` / ``self_collision`` (M,); ``joint_limit_violation`` (M,) (every
    candidate); ``feasible`` (M,); ``ee_path_length`` (M,) m; ``chosen`` index; ``ik_found`` (some IK solution
    exists), ``ik_scene_free`` (the goals are free of the cloud); ``timings`` stage → wall seconds and
    ``cpu_timings`` stage → process CPU seconds (module doc).
    """

    anchors: np.ndarray
    candidates: np.ndarray
    goals: np.ndarray
    goal_index: np.ndarray
    checked: np.ndarray
    collision: np.ndarray
    depth: np.ndarray
    min_clearance: np.ndarray
    self_checked: np.ndarray
    self_collision: np.ndarray
    joint_limit_violation: np.ndarray
    feasible: np.ndarray
    ee_path_length: np.ndarray
    chosen: int
    ik_found: bool
    ik_scene_free: bool
    timings: dict
    cpu_timings: dict


def select_candidate(feasible, depth, ee_length, violation=None) -> int:
    """The selection rule: argmin ``ee_length`` over ``feasible`` candidates; if none, argmin ``depth`` over the
    candidates without ``violation`` (all when every one has one); ties by ee_length, then index.

    All (M,) array-likes (numpy or torch); depth may be NaN only where feasible (unused there)."""
    feasible = np.asarray(torch.as_tensor(feasible).cpu(), dtype=bool)
    ee = np.asarray(torch.as_tensor(ee_length).cpu(), dtype=np.float64)
    depth = np.asarray(torch.as_tensor(depth).cpu(), dtype=np.float64)
    m = len(feasible)
    violation = np.zeros(m, bool) if violation is None else np.asarray(torch.as_tensor(violation).cpu(), bool)
    if m == 0 or ee.shape != (m,) or depth.shape != (m,) or violation.shape != (m,):
        raise ValueError(f"select_candidate needs M >= 1 candidates and (M,) arrays, got feasible {feasible.shape}, "
                         f"depth {depth.shape}, ee_length {ee.shape}, violation {violation.shape}")
    if np.isnan(ee).any() or np.isnan(depth[~feasible]).any():
        raise ValueError("ee_length (all) and depth (infeasible candidates) must not be NaN")
    if feasible.any():
        pool, key = feasible, (ee,)
    else:
        pool, key = (~violation if (~violation).any() else np.ones(m, bool)), (ee, depth)
    idx = np.flatnonzero(pool)
    return int(idx[np.lexsort(tuple(k[idx] for k in key))[0]])


@lru_cache(maxsize=1)
def _ee_point() -> SphereModel:
    """The right_gripper origin as a one-'sphere' model on panda_hand (the radius is unused)."""
    poses = link_poses(NEUTRAL.double())
    local = torch.linalg.solve(poses["panda_hand"], fk(NEUTRAL.double())[:, 3])[:3]
    return SphereModel({"panda_hand": [[*local.tolist(), 1.0]]})


def ee_path_length(trajectories: torch.Tensor) -> torch.Tensor:
    """(...,) Σₕ ‖p(q_{h+1}) − p(q_h)‖ of the right_gripper origin p along trajectories (..., H, 7) (the env's
    ``ee_path_length``), from the fused sphere chain (one point, ~4× cheaper than ``fk``)."""
    p = _ee_point().centers(trajectories)[..., 0, :]
    return torch.linalg.vector_norm(p[..., 1:, :] - p[..., :-1, :], dim=-1).sum(-1)


def _obs_array(obs, key: str, shape_tail: tuple) -> np.ndarray:
    if not isinstance(obs, dict) or key not in obs:
        raise ValueError(f"obs must be a dict with a {key!r} entry (the env's observation), got "
                         f"{sorted(obs) if isinstance(obs, dict) else type(obs).__name__}")
    x = obs[key]
    x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if x.ndim != 1 + len(shape_tail) or any(t is not None and s != t for s, t in zip(x.shape[1:], shape_tail)):
        want = ", ".join("P" if t is None else str(t) for t in shape_tail)
        raise ValueError(f"obs[{key!r}] must be batched, shape (B, {want}), got {x.shape} (add a batch axis for the "
                         f"single env)")
    if not np.issubdtype(x.dtype, np.floating) or not np.isfinite(x).all():
        raise ValueError(f"obs[{key!r}] must be finite floats")
    return x


class NeurRAFTPlanner:
    """The agent (``reset`` / ``predict_action`` as in :mod:`agents.baselines`) around an AnchorFlowModel."""

    name = "neurraft"

    def __init__(self, model, config: PlannerConfig | None = None, device="cpu", seed: int = 0):
        self.config = PlannerConfig() if config is None else config
        if not isinstance(self.config, PlannerConfig):
            raise ValueError(f"config must be a PlannerConfig, got {type(self.config).__name__}")
        cfg = getattr(model, "cfg", None)
        if cfg is None or not all(hasattr(cfg, k) for k in ("num_anchors", "num_robot_points",
                                                              "num_obstacle_points")):
            raise ValueError("model must be an AnchorFlowModel (with cfg.num_anchors / num_robot_points / "
                             "num_obstacle_points)")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.num_anchors = cfg.num_anchors
        self.reset(seed)

    @classmethod
    def from_checkpoint(cls, path, device="cpu", seed: int = 0, **config_overrides) -> "NeurRAFTPlanner":
        """Planner around the model of a checkpoint (:func:`agents.checkpoint.load_model`)."""
        from agents.checkpoint import load_model

        model, _ = load_model(path, device)
        return cls(model, PlannerConfig.from_dict(config_overrides), device, seed)

    def reset(self, seed: int | None = None) -> None:
        """Restart the random stream at ``seed`` (None: the last seed given)."""
        if seed is not None:
            self.seed = check_int("seed", seed, 0)
        self.rng = np.random.default_rng(self.seed)

    def predict_action(self, obs: dict) -> np.ndarray:
        """Batched env observation → (B, num_anchors, 7) float32 radians (the chosen candidates)."""
        return np.stack([r.anchors for r in self.plan(obs)]).astype(np.float32)

    # ------------------------------------------------------------------------------------------ pipeline
    @torch.no_grad()
    def plan(self, obs: dict) -> list[PlanResult]:
        """One :class:`PlanResult` per problem of the batched observation (module doc)."""
        cfg, dev = self.config, self.device
        points = _obs_array(obs, "points", (None, 4))
        q_start = _obs_array(obs, "q_start", (7,)).astype(np.float64)
        goal_pose = _obs_array(obs, "goal_pose", (7,))
        B = len(q_start)
        if len(points) != B or len(goal_pose) != B:
            raise ValueError(f"obs batch sizes differ: points {len(points)}, q_start {B}, goal_pose {len(goal_pose)}")
        gen = torch.Generator().manual_seed(int(self.rng.integers(2**62)))
        clock, cpu = {s: 0.0 for s in STAGES}, {s: 0.0 for s in STAGES}
        now = self._now

        t0, c0 = now(), time.process_time()
        geometries = [PointCloudGeometry.from_observation(p, cfg.margin, cfg.backend, dev) for p in points]
        clock["filter"] += now() - t0
        cpu["filter"] += time.process_time() - c0

        t0, c0 = now(), time.process_time()
        start = torch.as_tensor(q_start, device=dev)
        goals, ik_found, scene_free = self._goals(start, goal_matrices(goal_pose).to(dev), geometries, gen)
        clock["ik"] += now() - t0
        cpu["ik"] += time.process_time() - c0

        t0, c0 = now(), time.process_time()
        feature = self.model.encode(self._encoder_points(points, gen))
        clock["encoder"] += now() - t0
        cpu["encoder"] += time.process_time() - c0

        t0, c0 = now(), time.process_time()
        S = cfg.samples
        owner = torch.cat([torch.full((len(g) * S,), b, dtype=torch.long) for b, g in enumerate(goals)]).to(dev)
        q_goal = torch.cat([g.repeat_interleave(S, 0) for g in goals])
        noise = torch.randn((len(owner), self.num_anchors, 7), generator=gen).to(dev, feature.dtype)
        anchors = sample_anchors(self.model, feature[owner], start[owner], q_goal, cfg.num_steps, noise=noise,
                                 eps=cfg.eps)
        lim = JOINT_LIMITS.to(dev)
        anchors[:, 1:-1] = torch.minimum(torch.maximum(anchors[:, 1:-1], lim[:, 0]), lim[:, 1])
        clock["flow"] += now() - t0
        cpu["flow"] += time.process_time() - c0

        t0, c0 = now(), time.process_time()
        traj = interpolate(anchors, cfg.num_waypoints)                       # (ΣM, H, 7) float64
        clock["spline"] += now() - t0
        cpu["spline"] += time.process_time() - c0

        t0, c0 = now(), time.process_time()
        ee = ee_path_length(traj)
        limits_bad = ~within_limits(traj).all(-1)
        results, offset = [], 0
        for b, g in enumerate(goals):
            m = len(g) * S
            rows = slice(offset, offset + m)
            results.append(self._filter(geometries[b], traj[rows], anchors[rows], g, ee[rows], limits_bad[rows],
                                        ik_found[b], scene_free[b]))
            offset += m
        clock["filter"] += now() - t0
        cpu["filter"] += time.process_time() - c0
        for r in results:
            r.timings = {s: clock[s] / B for s in STAGES}
            r.cpu_timings = {s: cpu[s] / B for s in STAGES}
        return results

    def _now(self) -> float:
        """perf_counter after the device's queued work (CUDA is asynchronous)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _goals(self, start: torch.Tensor, target: torch.Tensor, geometries: list[PointCloudGeometry],
               gen: torch.Generator) -> tuple[list[torch.Tensor], list[bool], list[bool]]:
        """Per problem the goals (G ≤ num_ik, 7) float64 on the device, sorted by distance to q_start (step 1).

        ``ik_oversample`` · num_ik distinct solutions are solved for without a collision test and the first
        num_ik free of self collision are kept: the self-collision spheres then see ≤ 32 configurations instead
        of every accepted candidate inside solve_ik. MπNets' spheres flag about half the solutions, so 4× are
        solved (mini v2, 60 goals, num_ik 8: oversample 2 kept 7.05 goals on average and found none for 2
        problems; 4 kept 7.88, none missing; 8 kept 7.93)."""
        cfg = self.config
        ik = solve_ik(target, cfg.ik_oversample * cfg.num_ik, reference=start, seed=gen,
                      min_distance=cfg.ik_min_distance, num_q7_samples=cfg.ik_q7_samples, device=self.device)
        self_free = torch.zeros_like(ik.valid)
        if ik.valid.any():
            self_free[ik.valid] = ~self_collision(ik.q[ik.valid])
        goals, found, free = [], [], []
        for b, geo in enumerate(geometries):
            g = ik.q[b][self_free[b]][:cfg.num_ik]
            found.append(len(g) > 0)
            if not len(g):
                goals.append(start[b:b + 1])
                free.append(False)
                continue
            ok = torch.ones(len(g), dtype=torch.bool, device=g.device)
            if cfg.ik_scene_filter:
                ok = configuration_clearance(geo, g, max_clearance=0.0) >= 0
            free.append(bool(ok.any()))
            g = g[ok] if ok.any() else g
            goals.append(g[:1] if cfg.single_goal else g)
        return goals, found, free

    def _encoder_points(self, points: np.ndarray, gen: torch.Generator) -> torch.Tensor:
        """(B, R + O, 4) the model's robot then obstacle counts, drawn per label (step 2)."""
        mc = self.model.cfg
        out = []
        for p in points:
            p = torch.as_tensor(p, dtype=torch.float32)
            parts = []
            for label, count in ((LABEL_ROBOT, mc.num_robot_points), (LABEL_OBSTACLE, mc.num_obstacle_points)):
                rows = p[p[:, 3] == label]
                if len(rows) == 0:
                    raise ValueError(f"obs['points'] holds no points with label {label}")
                pick = (torch.randperm(len(rows), generator=gen)[:count] if len(rows) >= count
                        else torch.randint(len(rows), (count,), generator=gen))
                parts.append(rows[pick])
            out.append(torch.cat(parts))
        return torch.stack(out).to(self.device)

    def _filter(self, geo: PointCloudGeometry, traj: torch.Tensor, anchors: torch.Tensor, goals: torch.Tensor,
                ee: torch.Tensor, limits_bad: torch.Tensor, ik_found: bool, scene_free: bool) -> PlanResult:
        """Cloud / self-collision checks of one problem's M candidates and the selection (step 5)."""
        cfg = self.config
        m = len(traj)
        traj32 = traj.float()                       # checks in float32, as the env scores clearance
        checked, collision = np.zeros(m, bool), np.zeros(m, bool)
        depth, clearance = np.full(m, np.nan), np.full(m, np.nan)
        self_checked, self_hit = np.zeros(m, bool), np.zeros(m, bool)
        limits = limits_bad.cpu().numpy()
        ee_np = ee.cpu().numpy()
        order = np.lexsort((np.arange(m), ee_np))
        start, chunk = 0, (cfg.filter_chunk if cfg.early_exit else m)
        while start < m:
            idx = order[start:start + chunk]
            start, chunk = start + len(idx), 2 * chunk
            dense = densify_trajectories(traj32[idx], cfg.densify)    # the checked configurations, floors per each
            res = trajectory_collision(geo, dense, max_clearance=cfg.max_clearance,
                                       floor=endpoint_floor(geo, dense, cfg.endpoint_radius))
            checked[idx] = True
            collision[idx] = res.collides.cpu().numpy()
            depth[idx], clearance[idx] = res.depth.cpu().numpy(), res.min_clearance.cpu().numpy()
            clean = idx[~collision[idx] & ~limits[idx]]
            for group in ([clean[i:i + 1] for i in range(len(clean))] if cfg.early_exit else [clean]):
                if len(group):
                    self_checked[group] = True
                    self_hit[group] = self_collision(traj32[group]).any(-1).cpu().numpy()
                if cfg.early_exit and not self_hit[group[0]]:     # early exit: one by one, in order
                    break
            if cfg.early_exit and (checked & ~collision & self_checked & ~self_hit & ~limits).any():
                break
        feasible = checked & ~collision & self_checked & ~self_hit & ~limits
        chosen = select_candidate(feasible, np.where(checked, depth, np.inf), ee_np, limits | self_hit)
        per_goal = m // len(goals)
        return PlanResult(
            anchors=anchors[chosen].cpu().numpy(), candidates=anchors.cpu().numpy(), goals=goals.cpu().numpy(),
            goal_index=np.repeat(np.arange(len(goals)), per_goal), checked=checked, collision=collision,
            depth=depth, min_clearance=clearance, self_checked=self_checked, self_collision=self_hit,
            joint_limit_violation=limits, feasible=feasible, ee_path_length=ee_np, chosen=chosen,
            ik_found=bool(ik_found), ik_scene_free=bool(scene_free), timings={}, cpu_timings={})
