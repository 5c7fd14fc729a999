"""Planning problems (benchmark spec §2.2-§2.4, §4.2): limits, pybullet collision-freedom (a fresh verifier),
FK of the goal configuration, target / negative volumes, orientation rules per family, neutral draws,
determinism, JSON round trip and files."""
import gzip
import json
import math

import numpy as np
import pybullet as p
import pytest
import torch
from scipy.spatial.transform import Rotation

from raft_gym.problems import (
    FORMAT_NAME, FORMAT_VERSION, PROBLEM_TYPES, PlanningProblem, load_problems, sample_problem, sample_problems,
    save_problems,
)
from raft_gym.robot import FINGER_OPENING, JOINT_LIMITS, NEUTRAL, URDF_PATH, RobotPointSampler, fk
from raft_gym.scene import Cuboid, Primitives
from raft_gym.scene.scenes import SCENE_TYPES
from raft_gym.sim import BulletVerifier

SEEDS = (0, 1)
LIM = JOINT_LIMITS.numpy()


@pytest.fixture(scope="module")
def problems():
    return {(st, pt, s): sample_problem(st, pt, s) for st in SCENE_TYPES for pt in PROBLEM_TYPES for s in SEEDS}


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier() as v:
        yield v


def inside(box: Cuboid, point, tol: float = 1e-9) -> bool:
    """Point in an oriented box, by its local coordinates (scipy rotation)."""
    w, x, y, z = box.quat
    local = Rotation.from_quat([x, y, z, w]).inv().apply(np.asarray(point) - box.center)
    return bool((np.abs(local) <= box.dims / 2 + tol).all())


def same_box(a: Cuboid, b: Cuboid) -> bool:
    return np.allclose(a.center, b.center) and np.allclose(a.dims, b.dims) and np.allclose(a.quat, b.quat)


def pose_error(q, pose):
    got = fk(torch.as_tensor(q)).numpy()
    rel = got[:3, :3].T @ pose[:3, :3]
    angle = math.degrees(math.acos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
    return np.linalg.norm(got[:3, 3] - pose[:3, 3]), angle


def task_pose(pr: PlanningProblem) -> np.ndarray:
    """The task-oriented pose of a problem (the target, or the start's FK for neutral_goal)."""
    return fk(torch.as_tensor(pr.q_start)).numpy() if pr.problem_type == "neutral_goal" else pr.goal_pose


# ---------------------------------------------------------------- validity of every stored configuration
def test_configurations_in_limits_and_collision_free(problems, verifier):
    for key, pr in problems.items():
        verifier.set_scene(pr.obstacles)
        for name, q in (("q_start", pr.q_start), ("q_goal", pr.q_goal)):
            assert ((q >= LIM[:, 0]) & (q <= LIM[:, 1])).all(), (key, name, q)
            assert not verifier.scene_collision(q), (key, name)
            assert not verifier.self_collision(q), (key, name)


def test_merged_cubby_candidates_free_in_the_unmerged_cubby(problems, verifier):
    """As upstream, merged-cubby task candidates were validated with the merged boards still in place."""
    for s in SEEDS:
        pr = problems["merged_cubby", "task_oriented", s]
        t = pr.scene.metadata["thickness"]
        boards = [Cuboid(o.center, np.where(o.dims == 0, t, o.dims), o.quat) for o in pr.obstacles]
        verifier.set_scene(boards)
        assert len(verifier.obstacles) == 7
        for q in (pr.q_start, pr.q_goal):
            assert not verifier.scene_collision(q)


def test_goal_configuration_reaches_goal_pose(problems):
    for key, pr in problems.items():
        pos, ang = pose_error(pr.q_goal, pr.goal_pose)
        assert pos < 1e-3 and ang < 1.0, (key, pos, ang)


def test_goal_inside_target_volume_and_outside_negatives(problems):
    for key, pr in problems.items():
        goal = pr.goal_pose[:3, 3]
        assert inside(pr.target_volume, goal), key
        assert not any(inside(v, goal, tol=0.0) for v in pr.negative_volumes), key


@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_target_and_negative_volumes_per_family(scene_type, problems):
    for s in SEEDS:
        for pt in PROBLEM_TYPES:
            pr = problems[scene_type, pt, s]
            pockets = pr.scene.support_volumes
            cube_target = scene_type == "tabletop" or pt == "neutral_goal"
            if cube_target:
                g = pr.goal_pose
                q = Rotation.from_matrix(g[:3, :3]).as_quat()
                assert np.allclose(pr.target_volume.dims, 0.05) and np.allclose(pr.target_volume.center, g[:3, 3])
                assert abs(abs(np.dot(q[[3, 0, 1, 2]], pr.target_volume.quat)) - 1) < 1e-9
            if scene_type == "tabletop":
                assert pr.negative_volumes == []
            elif scene_type in ("cubby", "merged_cubby"):
                if pt == "neutral_goal":
                    assert len(pr.negative_volumes) == 4
                    assert all(same_box(a, b) for a, b in zip(pr.negative_volumes, pockets))
                    continue
                own = [i for i, v in enumerate(pockets) if inside(v, pr.goal_pose[:3, 3])]
                assert len(own) == 1
                others = [v for i, v in enumerate(pockets) if i != own[0]]
                assert len(pr.negative_volumes) == 3
                assert all(same_box(a, b) for a, b in zip(pr.negative_volumes, others))
                meta = pr.scene.metadata
                want = meta["merged_volumes"][meta["merged_volume_index"]] if scene_type == "merged_cubby" \
                    else pockets[own[0]]
                assert same_box(pr.target_volume, want)
            else:
                meta = pr.scene.metadata
                chosen = [pockets[meta["drawers"][meta[k]]["volume_index"]] for k in ("start_drawer", "target_drawer")]
                if pt == "neutral_goal":
                    assert len(pr.negative_volumes) == 2
                    assert all(same_box(a, b) for a, b in zip(pr.negative_volumes, chosen))
                    continue
                i = [k for k, v in enumerate(chosen) if same_box(v, pr.target_volume)]
                assert len(i) == 1 and len(pr.negative_volumes) == 1
                assert same_box(pr.negative_volumes[0], chosen[1 - i[0]])


# ---------------------------------------------------------------- orientation / position rules (spec §2.2)
@pytest.mark.parametrize("scene_type", SCENE_TYPES)
def test_task_pose_rules(scene_type, problems):
    for s in SEEDS:
        for pt in PROBLEM_TYPES:
            pr = problems[scene_type, pt, s]
            pose = task_pose(pr)
            tol = 1e-9 if pt != "neutral_goal" else 0.02  # the start's FK is within IK tolerance
            x, z = pose[:3, 0], pose[:3, 2]
            if scene_type in ("cubby", "merged_cubby"):
                assert abs(z[2]) < tol and np.allclose(x, [0, 0, -1], atol=tol)
                assert math.degrees(abs(math.atan2(z[1], z[0]))) <= 45 + 1.5 * (tol > 1e-9)
            elif scene_type == "dresser":
                assert np.allclose(z, [0, 0, -1], atol=tol) and abs(x[2]) < tol
                assert math.degrees(abs(math.atan2(x[1], x[0]))) <= 45 + 1.5 * (tol > 1e-9)
            else:
                yaw, pitch, roll = Rotation.from_matrix(pose[:3, :3]).as_euler("ZYX")
                slack = 1e-9 if tol == 1e-9 else 0.02
                assert abs(roll) >= 3 * math.pi / 4 - slack and abs(pitch) <= math.pi / 8 + slack
                assert abs(yaw) <= math.pi / 2 + slack
                meta = pr.scene.metadata
                h = meta["table_height"]
                tables = [pr.obstacles[i] for i in meta["task_tables"]]
                over = [t for t in tables if (np.abs(pose[:2, 3] - t.center[:2]) <= t.dims[:2] / 2 + 1e-9).all()]
                assert over, "target not over a task table"
                assert h + 0.01 - slack <= pose[2, 3] <= h + 0.35 + 0.12 + slack


def test_neutral_configurations(problems):
    for (st, pt, s), pr in problems.items():
        if pt == "task_oriented":
            continue
        q = pr.q_start if pt == "neutral_start" else pr.q_goal
        d = q - NEUTRAL.numpy()
        assert (d >= 0).all() and (d <= 0.25).all(), (st, pt, s, d)
        if pt == "neutral_goal":
            assert np.allclose(fk(torch.as_tensor(q)).numpy(), pr.goal_pose, atol=1e-12)
        mirror = problems[st, "neutral_goal" if pt == "neutral_start" else "neutral_start", s]
        assert np.array_equal(mirror.q_goal if pt == "neutral_start" else mirror.q_start, q)


def test_problem_types_share_scene_and_demo_pair(problems):
    shared = 0
    for st in SCENE_TYPES:
        for s in SEEDS:
            a, b, t = (problems[st, pt, s] for pt in ("neutral_start", "neutral_goal", "task_oriented"))
            assert a.scene == b.scene and a.info["task_candidate"] == b.info["task_candidate"]
            assert np.array_equal(a.q_goal, b.q_start) and np.array_equal(a.q_start, b.q_goal)
            if t.info["scene_seed"] == a.info["scene_seed"]:
                shared += 1
                assert t.scene == a.scene
                demo = t.q_start if a.info["task_candidate"] == "start" else t.q_goal
                assert np.array_equal(a.q_goal, demo)
    assert shared >= 6


def test_gripper_screen_points_lie_inside_pybullet_hulls():
    """The pre-IK gripper screen only drops poses pybullet also rejects: its points are inside the hand and
    finger collision hulls (signed distance ≤ 0 by getClosestPoints)."""
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(URDF_PATH), useFixedBase=True, physicsClientId=cid)
        for j in (9, 10):
            p.resetJointState(body, j, FINGER_OPENING, physicsClientId=cid)
        for j, v in enumerate(NEUTRAL.tolist()):
            p.resetJointState(body, j, v, physicsClientId=cid)
        pts = RobotPointSampler().gripper_points(fk(NEUTRAL), num_points=None).double().numpy()
        dot = p.createMultiBody(0, p.createCollisionShape(p.GEOM_SPHERE, radius=1e-5, physicsClientId=cid),
                                physicsClientId=cid)
        worst = -1.0
        for x in pts:
            p.resetBasePositionAndOrientation(dot, x.tolist(), [0, 0, 0, 1], physicsClientId=cid)
            d = min(c[8] for li in (8, 9, 10)
                    for c in p.getClosestPoints(dot, body, 0.05, linkIndexB=li, physicsClientId=cid))
            worst = max(worst, d)
        assert worst <= 0.0
    finally:
        p.disconnect(cid)


# ---------------------------------------------------------------- determinism, retries, mixed sampling
def test_deterministic(problems):
    for key in (("cubby", "task_oriented", 1), ("tabletop", "neutral_goal", 0), ("dresser", "neutral_start", 1)):
        again = sample_problem(*key)
        assert again == problems[key] and json.dumps(again.to_dict()) == json.dumps(problems[key].to_dict())
    assert problems["cubby", "task_oriented", 0] != problems["cubby", "task_oriented", 1]


def test_rejected_scenes_and_runtime_error(problems):
    retried = [(k, pr) for k, pr in problems.items() if pr.info["rejected_scenes"] > 0]
    assert retried, "expected at least one dresser problem that needed another scene"
    (st, pt, s), pr = retried[0]
    assert pr.info["scene_seed"] != s and pr.scene.seed == pr.info["scene_seed"]
    with pytest.raises(RuntimeError, match=f"{st} / {pt}"):
        sample_problem(st, pt, s, max_tries=pr.info["rejected_scenes"])


def test_sample_problems_mixed():
    batch = sample_problems(3, seed=5)
    assert batch == sample_problems(3, seed=5)
    assert all(b.scene_type in SCENE_TYPES and b.problem_type in PROBLEM_TYPES for b in batch)
    assert len({b.seed for b in batch}) == 3
    fixed = sample_problems(2, scene_type="merged_cubby", problem_type="neutral_goal", seed=1)
    assert [(b.scene_type, b.problem_type) for b in fixed] == [("merged_cubby", "neutral_goal")] * 2


@pytest.mark.parametrize("kwargs", [dict(scene_type="kitchen"), dict(problem_type="any"), dict(seed=-1),
                                    dict(seed=1.5), dict(max_tries=0)])
def test_bad_arguments(kwargs):
    args = dict(scene_type="cubby", problem_type="task_oriented", seed=0) | kwargs
    with pytest.raises(ValueError):
        sample_problem(**args)
    with pytest.raises(ValueError):
        sample_problems(1, scene_type="kitchen")


# ---------------------------------------------------------------- the dataclass and files
def test_goal_pose7_and_primitives(problems):
    pr = problems["tabletop", "task_oriented", 0]
    g7 = pr.goal_pose7
    assert g7.shape == (7,) and np.allclose(g7[:3], pr.goal_pose[:3, 3]) and g7[3] >= 0
    w, x, y, z = g7[3:]
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), pr.goal_pose[:3, :3], atol=1e-12)
    prims = pr.primitives(torch.float64)
    assert isinstance(prims, Primitives) and prims.dtype == torch.float64
    assert int(prims.cuboid_mask.sum() + prims.cylinder_mask.sum()) == len(pr.obstacles)
    merged = problems["merged_cubby", "task_oriented", 0]
    assert len(merged.obstacles) == 7 and any(o.is_zero_volume for o in merged.obstacles)


def test_json_round_trip(problems):
    for pr in problems.values():
        d = json.loads(json.dumps(pr.to_dict()))
        back = PlanningProblem.from_dict(d)
        assert back == pr and back.scene == pr.scene
        assert np.array_equal(back.q_start, pr.q_start) and np.array_equal(back.goal_pose, pr.goal_pose)
        assert np.array_equal(back.q_goal, pr.q_goal)


@pytest.mark.parametrize("name", ["set.json", "set.json.gz"])
def test_save_load(problems, tmp_path, name):
    items = list(problems.values())[:5]
    path = tmp_path / name
    save_problems(path, items)
    if name.endswith(".gz"):
        with gzip.open(path, "rt") as f:
            head = json.load(f)
    else:
        head = json.loads(path.read_text())
    assert head["format"] == FORMAT_NAME and head["version"] == FORMAT_VERSION
    assert load_problems(path) == items


def test_bad_files(problems, tmp_path):
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_bytes(b'{"format": "raft_gym.problems", "version": 1, "problems": [')
    with pytest.raises(ValueError, match="corrupt.json"):
        load_problems(corrupt)
    truncated = tmp_path / "trunc.json.gz"
    truncated.write_bytes(gzip.compress(b"{}" * 100)[:20])
    with pytest.raises(ValueError, match="trunc.json.gz"):
        load_problems(truncated)
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"format": "something_else", "problems": []}))
    with pytest.raises(ValueError, match="foreign.json.*format"):
        load_problems(foreign)
    future = tmp_path / "future.json"
    future.write_text(json.dumps({"format": FORMAT_NAME, "version": 99, "problems": []}))
    with pytest.raises(ValueError, match="version"):
        load_problems(future)
    good = problems["cubby", "task_oriented", 0].to_dict()
    bad = json.loads(json.dumps(good))
    bad["q_start"] = bad["q_start"][:6]
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"format": FORMAT_NAME, "version": FORMAT_VERSION, "problems": [good, bad]}))
    with pytest.raises(ValueError, match="broken.json: problem 1: q_start"):
        load_problems(broken)
    with pytest.raises(ValueError, match="missing"):
        PlanningProblem.from_dict({"scene_type": "cubby"})
    with pytest.raises(ValueError, match="PlanningProblem"):
        save_problems(tmp_path / "x.json", [good])


def test_dataclass_validation(problems):
    d = problems["cubby", "task_oriented", 0].to_dict()
    for key, value, match in (("q_start", [math.nan] * 7, "q_start"), ("problem_type", "other", "problem_type"),
                              ("scene_type", "kitchen", "scene_type"), ("seed", -3, "seed")):
        with pytest.raises(ValueError, match=match):
            PlanningProblem.from_dict(d | {key: value})
    skew = np.array(d["goal_pose"])
    skew[0, 0] += 0.1
    with pytest.raises(ValueError, match="rigid"):
        PlanningProblem.from_dict(d | {"goal_pose": skew.tolist()})
    with pytest.raises(ValueError, match="info"):
        PlanningProblem.from_dict(d | {"info": {"x": object()}})
