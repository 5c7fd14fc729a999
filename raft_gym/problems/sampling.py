"""The problem sampler (:func:`sample_problem`, :func:`sample_problems`) of the MπNets benchmark.

Sampling (spec §2.2–§2.4), deterministic in the seed. ``sample_problem(scene_type, problem_type, seed)``
draws the scene ``generate_scene(scene_type, seed)`` and, from ``default_rng([scene_seed, family, 1])``
(family = index in SCENE_TYPES), the scene's "demo" pair of task-oriented candidates (pose +
collision-free IK):

* tabletop: two candidates on the task tables — 100 points uniform on the task-table tops (table ∝ area);
  over an object (SDF ≤ 0.01) the point moves to the object's top; z += 0.01 + 0.11·(1 − √U);
  R = Rz(yaw)·Ry(pitch)·Rx(roll), roll U[3π/4, 5π/4], pitch U[−π/8, π/8], yaw U[−π/2, π/2];
* cubby: pockets in the scene's ``pocket_order``; the start is the first pocket that yields a candidate,
  the target a later one; 100 positions uniform in the pocket, approach axis z = (cos θ, sin θ, 0),
  θ U[−π/4, π/4], x = (0, 0, −1), y = z × x;
* merged cubby: the scene's start / target pockets (same poses), checked against the *unmerged* cubby
  (the zero-thickness boards restored), as upstream; both share the merged volume;
* dresser: the scene's start / target drawers; 100 positions uniform in the drawer volume, z = (0, 0, −1),
  x = (cos θ, sin θ, 0), θ U[−π/4, π/4].

A pose is accepted with the first collision-free IK solution (:func:`raft_gym.robot.solve_ik`, real joint
limits; 4 q7 samples per pose, 32 more for a pose still unsolved: on 420 screened cubby, dresser and
tabletop poses these 36 samples solved 137 of the 140 poses that 512 samples solve). Collision-free means
valid under MπNets' generator rule (:meth:`raft_gym.sim.BulletVerifier.generator_valid`: no low-detail
bullet contact, no sphere self collision, and valid under the evaluator's rule — so every stored start and
goal is valid under the rule it is judged by). The floating-gripper test of the spec is exact with respect to
that check: the arm's hand and fingers at an IK solution are the gripper at the pose, so a pose whose gripper
touches an obstacle has no accepted solution. Poses are first screened by the 275 hand + finger surface
points of :class:`raft_gym.robot.RobotPointSampler` (every one lies inside pybullet's hand / finger hulls): a
pose with a point inside an obstacle is dropped before IK, which only saves time.

Cost (issue 16; the same problems, bit for bit, as before — 36 of 36 compared): the acceptance is lazy
(:func:`first_candidate`: the verifier sees a candidate only where the answer or the generator's later draws
depend on it, in growing batches) and a candidate with a point of its low-detail hulls ≥ 5 mm inside an
obstacle is rejected without pybullet (:meth:`SceneChecker.surely_in_collision`, a certain low-detail
contact; ≈ 70 % of the contacts, none wrong on 1,500 checked configurations). Sampling 3 seeds × 3 types × 4
families: 24.7 → 7.7 s CPU (dresser 21.0 → 5.7 s), one thread, the shared 2-core box; then 14.0 → 6.5 s
(a3f48b4 → f2bc2c9, side by side, load ≈ 6; the same 36 problems bit for bit): the hull-point and gripper
screens and the verifier's sphere self-collision run as compiled float64 screens (the torch passes decide
values within 2e-5 m of a threshold) and the generator's rule skips the high-detail model after a low-detail
contact.

Neutral configurations (spec §2.3): NEUTRAL + U[0, 0.25]^7 (one-sided), the first of 50 draws (from
``default_rng([scene_seed, family, 2])``) that is valid by the same generator rule in the final scene; no
free draw rejects the scene (tested before the demo pair: it is cheap). ``neutral_start`` goes
from it to a task candidate, ``neutral_goal`` from a task candidate to its FK pose; the task candidate is
the demo start or target with probability 1/2 each (the upstream training mix; its test sets use the start
one). The three problem types of one (scene type, seed) share the scene, the demo pair and the neutral draw
whenever they accept the same scene.

Region rule (spec §4.2): cubby / dresser task targets get their pocket / drawer volume (merged cubby: the
merged volume) and the other pockets (the 3 unmerged ones) / the other chosen drawer as negatives; tabletop
and neutral targets a 5 cm cube centred on the target with its orientation; neutral targets have all 4
pockets (merged cubby: the 4 unmerged pockets, the same union as upstream's merged volumes) / both drawers
as negatives; tabletop none.

A scene with no valid candidate is redrawn (scene seed from ``default_rng([seed, family])``), at most
``max_tries`` scenes; then RuntimeError.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from raft_gym.geometry import sphere_kernel
from raft_gym.geometry.sdf import prepare_scene, scene_sdf
from raft_gym.problems.poses import POSES_PER_CANDIDATE, drawer_poses, pocket_poses, tabletop_poses
from raft_gym.problems.problem import PROBLEM_TYPES, TARGET_CUBE, PlanningProblem, matrix_to_quat
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, URDF_PATH, RobotPointSampler, fk
from raft_gym.robot.ik import check_limits, ik_candidates, q7_samples
from raft_gym.robot.spheres import BASE_LINK, SphereModel
from raft_gym.scene.primitives import Cuboid, Primitives
from raft_gym.scene.scenes import SCENE_TYPES, Scene, generate_scene
from raft_gym.sim import BulletVerifier
from raft_gym.validate import check_choice, check_int, check_seed

__all__ = ["sample_problem", "sample_problems", "SceneChecker", "first_candidate"]

IK_CHUNK = 8  # poses per batched IK call (the first pose in order with a solution wins)
IK_Q7_SAMPLES, IK_RETRY_Q7_SAMPLES = 4, 32  # q7 draws per pose: first pass, then for poses still unsolved
NEUTRAL_TRIES = 50  # spec §2.3: 50·n draws for n = 1
NEUTRAL_RANGE = 0.25
HULL_POINTS, HULL_DEPTH = 32, 0.005  # hull-point screen: vertices per link, depth (m) that is surely a contact
MAX_SCENES = 100  # scenes tried per problem (dresser neutral problems succeed in ≈ 1 scene of 10)


@lru_cache(maxsize=1)
def _gripper_points() -> RobotPointSampler:
    return RobotPointSampler()


_VERIFIER: dict[int, BulletVerifier] = {}


def _verifier() -> BulletVerifier:
    """One pybullet verifier per process (reused across problems; a forked child makes its own)."""
    pid = os.getpid()
    if pid not in _VERIFIER:
        _VERIFIER.clear()
        _VERIFIER[pid] = BulletVerifier()
    return _VERIFIER[pid]


@lru_cache(maxsize=1)
def _hull_points() -> SphereModel:
    """Points of the convex hulls that pybullet makes of the low-detail collision meshes (panda.urdf, every link
    but the base) as a :class:`SphereModel` (its fused FK chain poses them; radii unused): per link HULL_POINTS
    hull vertices (farthest-point order from the first), their midpoints with the hull centroid, and the centroid
    (all inside the hull: convex combinations of its vertices)."""
    import trimesh
    from scipy.spatial.transform import Rotation

    clouds = {}
    for link in ET.parse(URDF_PATH).getroot().findall("link"):
        mesh = link.find("collision/geometry/mesh")
        if link.get("name") == BASE_LINK or mesh is None:
            continue
        hull = trimesh.load(Path(URDF_PATH).parent / mesh.get("filename").replace("package://", ""),
                            force="mesh").convex_hull
        v, chosen = np.asarray(hull.vertices), [0]
        gap = np.linalg.norm(v - v[0], axis=1)
        while len(chosen) < min(HULL_POINTS, len(v)):
            chosen.append(int(gap.argmax()))
            gap = np.minimum(gap, np.linalg.norm(v - v[chosen[-1]], axis=1))
        centre = np.asarray(hull.centroid)
        pts = np.concatenate([v[chosen], (v[chosen] + centre) / 2, centre[None]])
        origin = link.find("collision/origin")
        if origin is not None:
            rot = Rotation.from_euler("xyz", [float(x) for x in origin.get("rpy", "0 0 0").split()]).as_matrix()
            pts = pts @ rot.T + np.array([float(x) for x in origin.get("xyz", "0 0 0").split()])
        clouds[link.get("name")] = np.concatenate([pts, np.full((len(pts), 1), 1e-3)], 1).tolist()
    return SphereModel(clouds)


@lru_cache(maxsize=1)
def _hull_screen() -> sphere_kernel.SphereScreen:
    """:func:`_hull_points` as a compiled screen (the points' SDF; their radii are not subtracted)."""
    return sphere_kernel.SphereScreen(_hull_points(), np.arange(_hull_points().num_spheres), subtract_radii=False)


class SceneChecker:
    """Collision tests of one obstacle set: the gripper-point screen, the hull-point screen and the generator
    rule."""

    def __init__(self, obstacles: list):
        self.verifier = _verifier()
        self.verifier.set_scene(obstacles)
        self.prims = Primitives.from_scene(obstacles, dtype=torch.float64)
        self.prepared, self.prepared64 = prepare_scene(self.prims, torch.float32), prepare_scene(self.prims)
        self.planes = sphere_kernel.scene_planes(self.prepared64)

    def surely_in_collision(self, q: np.ndarray) -> np.ndarray:
        """(N,) True where a point inside a low-detail hull (:func:`_hull_points`) of the arm at q (N, 7) is more
        than HULL_DEPTH inside an obstacle: the hull then penetrates it by ≥ HULL_DEPTH, a low-detail bullet
        contact, which the generator rule rejects (checked against the verifier in tests/raft_gym/
        test_sampling_lazy.py). The fixed base is left out (bullet never reports it against the scene)."""
        if len(q) == 0:
            return np.zeros(0, bool)
        screen = _hull_screen()
        depth = screen.clearance(screen.centers(q), self.planes, 0.01 - HULL_DEPTH)
        out, close = depth < -HULL_DEPTH, sphere_kernel.near(depth, (-HULL_DEPTH,))
        if close.any():  # the compiled screen leaves these to the float32 torch pass
            with torch.inference_mode():  # the hull model is only ever used here
                exact = scene_sdf(_hull_points().centers(torch.as_tensor(q[close], dtype=torch.float32)),
                                  self.prepared)
                out[close] = (exact < -HULL_DEPTH).any(-1).numpy()
        return out

    def gripper_clear(self, poses: np.ndarray) -> np.ndarray:
        """(N,) False where a hand / finger surface point of the gripper at the pose is inside an obstacle."""
        local = _gripper_points().gripper_points_rg.double().cpu().numpy()
        depth = sphere_kernel.posed_min_sdf(poses, local, self.planes, 0.01)
        out, close = depth >= 0, sphere_kernel.near(depth, (0.0,))
        if close.any():  # the compiled screen leaves these to the torch pass
            points = _gripper_points().gripper_points(torch.as_tensor(poses[close]), num_points=None)
            out[close] = (scene_sdf(points, self.prepared64) >= 0).all(-1).numpy()
        return out

    def in_collision(self, q: torch.Tensor, screened: bool = False) -> torch.Tensor:
        """(N,) True where q violates MπNets' generator rule, for IK's ``collision_fn``: the verifier decides every
        configuration that the hull-point screen (:meth:`surely_in_collision`) does not reject (all of them if
        ``screened``: the caller screened them)."""
        q = q.detach().cpu().double().numpy()
        hit = np.zeros(len(q), bool) if screened else self.surely_in_collision(q)
        if not hit.all():
            hit[~hit] = ~self.verifier.generator_valid(q[~hit])
        return torch.as_tensor(hit)

    def free(self, q: np.ndarray) -> bool:
        return not bool(self.in_collision(torch.as_tensor(q)[None])[0])


def _clear_batches(checker: SceneChecker, poses: np.ndarray):
    """Indices of the gripper-clear poses, in order, in batches of IK_CHUNK (screened lazily)."""
    pending: list[int] = []
    for start in range(0, len(poses), IK_CHUNK):
        pending += (start + np.flatnonzero(checker.gripper_clear(poses[start:start + IK_CHUNK]))).tolist()
        while len(pending) >= IK_CHUNK:
            yield pending[:IK_CHUNK]
            pending = pending[IK_CHUNK:]
    if pending:
        yield pending


def _first_free(code: torch.Tensor, cand: torch.Tensor, good: torch.Tensor, width: int, checker: "SceneChecker", rows,
                stop_at_first: bool) -> dict:
    """Per row b of ``rows`` (ascending): the index into ``cand`` of its first candidate (by ``code``, a flat
    index into (B, width)) that is good and collision-free, or −1. Lazy, in rounds of 1, 2, 4, … candidates per
    unresolved row (one :meth:`SceneChecker.in_collision` call per round); with ``stop_at_first`` rows after the
    first row found to have one are left at −1 unevaluated."""
    row_of = code // width
    todo = {b: torch.nonzero(good & (row_of == b)).flatten().tolist() for b in rows}
    found, active, size = {b: -1 for b in rows}, [b for b in rows if todo[b]], 1
    while active:
        take = [(b, todo[b][:size]) for b in active]
        hit = checker.in_collision(cand[[i for _, part in take for i in part]]).tolist()
        active, k = [], 0
        for b, part in take:
            free = [i for i, h in zip(part, hit[k:k + len(part)]) if not h]
            k += len(part)
            todo[b] = todo[b][len(part):]
            if free:
                found[b] = free[0]
            elif todo[b]:
                active.append(b)
        solved = [b for b in rows if found[b] >= 0]
        if stop_at_first and solved:
            active = [b for b in active if b < solved[0]]
        size *= 2
    return found


def first_candidate(checker: SceneChecker, poses: np.ndarray, generator: torch.Generator):
    """(pose, q) of the first pose, in order, that passes the gripper screen and has a collision-free IK
    solution (the first in q7-sample order); None if no pose does.

    The same answer and the same draws from ``generator`` as ``solve_ik(poses of a batch, num_solutions=1,
    collision_fn=checker.in_collision, num_q7_samples=IK_Q7_SAMPLES, retry_q7_samples=IK_RETRY_Q7_SAMPLES)``
    then the first valid pose (tests/raft_gym/test_sampling_lazy.py), but the rule is asked only where the
    answer depends on it: the first collision-free candidate of every pose of the first pass (which poses
    retry decides the draws), then, in the retry, of the poses before the first one solved (:func:`_first_free`).
    """
    lim = check_limits(JOINT_LIMITS)
    lo7, hi7 = float(lim[6, 0]), float(lim[6, 1])
    for chunk in _clear_batches(checker, poses):
        targets = torch.as_tensor(poses[chunk], dtype=torch.float64)
        code, cand, _, _, good = ik_candidates(targets, q7_samples(len(chunk), IK_Q7_SAMPLES, lo7, hi7, generator),
                                               lim)
        found = _first_free(code, cand, good, IK_Q7_SAMPLES * 8, checker, range(len(chunk)), False)
        best = next((b for b in range(len(chunk)) if found[b] >= 0), None)
        answer = None if best is None else (best, cand[found[best]])
        retry = [b for b in range(len(chunk)) if found[b] < 0]
        if IK_RETRY_Q7_SAMPLES and retry:
            q7 = q7_samples(len(retry), IK_RETRY_Q7_SAMPLES, lo7, hi7, generator)
            code, cand, _, _, good = ik_candidates(targets[retry], q7, lim)
            before = [k for k, b in enumerate(retry) if best is None or b < best]
            more = _first_free(code, cand, good, IK_RETRY_Q7_SAMPLES * 8, checker, before, True)
            k = next((k for k in before if more[k] >= 0), None)
            if k is not None:
                answer = (retry[k], cand[more[k]])
        if answer is not None:
            return poses[chunk[answer[0]]], answer[1].double().numpy()
    return None


@dataclass
class _Candidate:
    pose: np.ndarray
    q: np.ndarray
    volume: Cuboid  # target volume when this candidate is the goal
    negatives: list
    volume_index: int | None


def _cube(pose: np.ndarray) -> Cuboid:
    return Cuboid(pose[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(pose[:3, :3]))


def _unmerged(scene: Scene) -> list:
    """Merged-cubby obstacles with the zero-thickness boards given back the cubby's board thickness."""
    names, t = scene.metadata["board_names"], scene.metadata["thickness"]
    out = list(scene.obstacles)
    for name in scene.metadata["merged_boards"]:
        board = out[names.index(name)]
        out[names.index(name)] = Cuboid(board.center, np.where(board.dims == 0, t, board.dims), board.quat)
    return out


def _pocket_candidate(checker, rng, gen, scene, pocket: int, volume: Cuboid | None = None):
    found = first_candidate(checker, pocket_poses(rng, scene.support_volumes[pocket]), gen)
    if found is None:
        return None
    others = [v for i, v in enumerate(scene.support_volumes) if i != pocket]
    return _Candidate(found[0], found[1], volume or scene.support_volumes[pocket], others, pocket)


def _demo_pair(scene: Scene, rng: np.random.Generator, gen: torch.Generator, checker: SceneChecker | None = None):
    """(start, target) task candidates of the scene (module docstring), or None."""
    kind, meta = scene.scene_type, scene.metadata
    if kind == "tabletop":
        checker = checker or SceneChecker(scene.obstacles)
        pair = []
        for _ in range(2):
            found = first_candidate(checker, tabletop_poses(rng, scene), gen)
            if found is None:
                return None
            pair.append(_Candidate(found[0], found[1], _cube(found[0]), [], None))
        return tuple(pair)
    if kind == "cubby":
        checker = checker or SceneChecker(scene.obstacles)
        order = meta["pocket_order"]
        for i, a in enumerate(order):
            start = _pocket_candidate(checker, rng, gen, scene, a)
            if start is None:
                continue
            for b in order[i + 1:]:
                target = _pocket_candidate(checker, rng, gen, scene, b)
                if target is not None:
                    return start, target
        return None
    if kind == "merged_cubby":
        checker = SceneChecker(_unmerged(scene))
        merged = meta["merged_volumes"][meta["merged_volume_index"]]
        pair = []
        for pocket in (meta["start_pocket"], meta["target_pocket"]):
            cand = _pocket_candidate(checker, rng, gen, scene, pocket, merged)
            if cand is None:
                return None
            pair.append(cand)
        return tuple(pair)
    checker = checker or SceneChecker(scene.obstacles)
    chosen = [meta["drawers"][meta["start_drawer"]]["volume_index"],
              meta["drawers"][meta["target_drawer"]]["volume_index"]]
    pair = []
    for k, other in (chosen, chosen[::-1]):
        found = first_candidate(checker, drawer_poses(rng, scene.support_volumes[k]), gen)
        if found is None:
            return None
        pair.append(_Candidate(found[0], found[1], scene.support_volumes[k], [scene.support_volumes[other]], k))
    return tuple(pair)


def _neutral(checker: SceneChecker, rng: np.random.Generator) -> np.ndarray | None:
    """First collision-free NEUTRAL + U[0, 0.25]^7 of NEUTRAL_TRIES draws inside the real limits, else None."""
    draws = NEUTRAL.numpy() + rng.uniform(0.0, NEUTRAL_RANGE, (NEUTRAL_TRIES, 7))
    lim = JOINT_LIMITS.numpy()
    inside = draws[((draws >= lim[:, 0]) & (draws <= lim[:, 1])).all(1)]
    inside = inside[~checker.surely_in_collision(inside)]
    start, size = 0, 2  # lazily, in growing batches (one call of the verifier each)
    while start < len(inside):
        free = np.flatnonzero(~checker.in_collision(torch.as_tensor(inside[start:start + size]), True).numpy())
        if len(free):
            return inside[start + free[0]]
        start, size = start + size, size * 2
    return None


def _neutral_negatives(scene: Scene) -> list:
    if scene.scene_type in ("cubby", "merged_cubby"):
        return list(scene.support_volumes)
    if scene.scene_type == "dresser":
        meta = scene.metadata
        return [scene.support_volumes[meta["drawers"][meta[k]]["volume_index"]]
                for k in ("start_drawer", "target_drawer")]
    return []


def _problem_in_scene(scene: Scene, problem_type: str, family: int) -> dict | None:
    """PlanningProblem fields for one scene, or None if sampling failed.

    The demo pair draws from ``default_rng([scene.seed, family, 1])``, the neutral configuration and the
    choice of task candidate from ``default_rng([scene.seed, family, 2])``, so the three problem types of a
    scene share them. Neutral types test the (cheap) neutral draw first.
    """
    pair_rng = np.random.default_rng([scene.seed, family, 1])
    neutral_rng = np.random.default_rng([scene.seed, family, 2])
    q_neutral = checker = None
    if problem_type != "task_oriented":
        checker = SceneChecker(scene.obstacles)  # the demo pair reuses it (merged cubby: the unmerged scene)
        q_neutral = _neutral(checker, neutral_rng)
        if q_neutral is None:
            return None
    pair = _demo_pair(scene, pair_rng, torch.Generator().manual_seed(int(pair_rng.integers(2**62))), checker)
    if pair is None:
        return None
    start, target = pair
    common = {"obstacles": list(scene.obstacles), "scene": scene}
    if problem_type == "task_oriented":
        return {**common, "q_start": start.q, "goal_pose": target.pose, "q_goal": target.q,
                "target_volume": target.volume, "negative_volumes": target.negatives,
                "info": {"start_volume": start.volume_index, "target_volume": target.volume_index}}
    which = "start" if neutral_rng.random() < 0.5 else "target"
    task = start if which == "start" else target
    info = {"task_candidate": which, "task_volume": task.volume_index}
    if problem_type == "neutral_start":
        return {**common, "q_start": q_neutral, "goal_pose": task.pose, "q_goal": task.q,
                "target_volume": task.volume, "negative_volumes": task.negatives, "info": info}
    goal = fk(torch.as_tensor(q_neutral)).numpy()
    return {**common, "q_start": task.q, "goal_pose": goal, "q_goal": q_neutral, "target_volume": _cube(goal),
            "negative_volumes": _neutral_negatives(scene), "info": info}


def sample_problem(scene_type: str, problem_type: str, seed: int, max_tries: int = MAX_SCENES) -> PlanningProblem:
    """One problem, deterministic in (scene_type, problem_type, seed); see the module docstring.

    The first scene is ``generate_scene(scene_type, seed)``; a scene without a valid problem is replaced by
    one with a seed drawn from ``default_rng([seed, family])``, up to ``max_tries`` scenes (RuntimeError).
    """
    check_choice("scene_type", scene_type, SCENE_TYPES)
    check_choice("problem_type", problem_type, PROBLEM_TYPES)
    seed, max_tries = check_seed(seed), check_int("max_tries", max_tries, 1)
    family = SCENE_TYPES.index(scene_type)
    reseed = np.random.default_rng([int(seed), family])
    scene_seed = int(seed)
    for attempt in range(max_tries):
        scene = generate_scene(scene_type, scene_seed)
        found = _problem_in_scene(scene, problem_type, family)
        if found is not None:
            found["info"] = {"scene_seed": scene_seed, "rejected_scenes": attempt, **found["info"]}
            return PlanningProblem(scene_type=scene_type, problem_type=problem_type, seed=int(seed), **found)
        scene_seed = int(reseed.integers(2**62))
    raise RuntimeError(f"no valid {scene_type} / {problem_type} problem for seed {seed} in {max_tries} scenes "
                       f"(each scene: {POSES_PER_CANDIDATE} poses per candidate, IK valid under MπNets' generator rule)")


def sample_problems(n: int, scene_type: str = "mixed", problem_type: str = "mixed", seed: int = 0,
                    max_tries: int = MAX_SCENES) -> list[PlanningProblem]:
    """``n`` problems; "mixed" draws the scene type / problem type uniformly per problem, and every problem
    gets a derived seed, all from ``default_rng(seed)``."""
    n = check_int("n", n, 0)
    for name, value, allowed in (("scene_type", scene_type, SCENE_TYPES),
                                 ("problem_type", problem_type, PROBLEM_TYPES)):
        check_choice(name, value, ("mixed", *allowed))
    seed = check_seed(seed)
    rng = np.random.default_rng(int(seed))
    out = []
    for _ in range(int(n)):
        st = SCENE_TYPES[rng.integers(len(SCENE_TYPES))] if scene_type == "mixed" else scene_type
        pt = PROBLEM_TYPES[rng.integers(len(PROBLEM_TYPES))] if problem_type == "mixed" else problem_type
        out.append(sample_problem(st, pt, int(rng.integers(2**62)), max_tries))
    return out
