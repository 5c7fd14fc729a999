"""BulletVerifier: collision semantics against mesh geometry placed by our own FK (trimesh / FCL references),
the self-collision filter, published joint limits, the MπNets success rule and scene reuse."""
import math

import fcl
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from raft_gym.robot import JOINT_LIMITS, NEUTRAL, PUBLISHED_JOINT_LIMITS, URDF_PATH, fk, link_poses
from raft_gym.scene import Cuboid, Cylinder, Primitives
from raft_gym.sim import BulletVerifier, orientation_error_deg, primitive_sdf

MESH_DIR = URDF_PATH.parent / "meshes" / "collision"
ARM = [f"panda_link{i}" for i in range(8)] + ["panda_hand"]
PB_INDEX = {name: i - 1 for i, name in enumerate(ARM[:8])} | {"panda_hand": 8}  # pybullet link indices
Q0 = NEUTRAL.numpy()


def _hull(link: str) -> trimesh.Trimesh:
    stem = "hand" if link == "panda_hand" else "finger" if "finger" in link else link.removeprefix("panda_")
    return trimesh.load(MESH_DIR / f"{stem}.obj", force="mesh").convex_hull


HULLS = {name: _hull(name) for name in ARM + ["panda_leftfinger", "panda_rightfinger"]}
RIGHT_FINGER_COLLISION = Rotation.from_euler("z", math.pi).as_matrix()  # URDF collision origin rpy 0 0 π


def world_vertices(q: np.ndarray, skip_base: bool = True) -> np.ndarray:
    """All collision-hull vertices of the robot at q, placed by raft_gym's FK (independent of pybullet)."""
    poses = link_poses(torch.as_tensor(q, dtype=torch.float64))
    out = []
    for name, hull in HULLS.items():
        if skip_base and name == "panda_link0":
            continue
        pose = poses[name].numpy()
        v = hull.vertices @ RIGHT_FINGER_COLLISION.T if name == "panda_rightfinger" else hull.vertices
        out.append(v @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(out)


def forearm_box() -> Cuboid:
    """A 3 cm cube at the centroid of link5's (forearm's) hull at NEUTRAL: inside the convex hull."""
    pose = link_poses(NEUTRAL)["panda_link5"].numpy()
    return Cuboid(pose[:3, :3] @ HULLS["panda_link5"].centroid + pose[:3, 3], [0.03, 0.03, 0.03])


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier() as v:
        yield v


# ------------------------------------------------------------------ scene collision
def test_far_box_free_with_clearance_matching_mesh_geometry(verifier):
    face_x = 1.2
    verifier.set_scene([Cuboid([face_x + 0.5, 0.0, 0.5], [1.0, 3.0, 3.0])])
    assert not verifier.scene_collision(Q0)
    assert verifier.collision_depth(Q0) == 0.0
    gap = face_x - world_vertices(Q0)[:, 0].max()
    # bullet's convex hulls carry a 1 mm margin: the reported distance is the true gap − 1 mm
    assert verifier.min_clearance(Q0) == pytest.approx(gap - 1e-3, abs=2e-4)
    assert verifier.min_clearance(Q0, cap=0.5) == 0.5  # nothing within the cap


def test_box_through_forearm_collides_with_depth(verifier):
    verifier.set_scene([forearm_box()])
    assert verifier.scene_collision(Q0)
    assert verifier.collision_depth(Q0) > 0.01
    assert verifier.min_clearance(Q0) < -0.01
    traj = np.stack([Q0, Q0])
    traj[0, 0] = 1.5  # first waypoint swings the arm away
    check = verifier.check_trajectory(traj)
    assert check.scene_collision.tolist() == [False, True] and check.in_collision
    assert check.collision_depth[0] == 0.0 and check.max_collision_depth == check.collision_depth[1] > 0


@pytest.mark.parametrize("gap, contact", [(0.002, False), (-0.004, True)])
def test_gap_versus_penetration(verifier, gap, contact):
    top = world_vertices(Q0)[:, 2].max()
    verifier.set_scene([Cuboid([0.3, 0.0, top + gap + 0.05], [0.6, 0.6, 0.1])])
    assert verifier.scene_collision(Q0) is contact
    if contact:
        assert verifier.collision_depth(Q0) == pytest.approx(-gap + 1e-3, abs=3e-4)
    else:
        assert verifier.min_clearance(Q0) == pytest.approx(gap - 1e-3, abs=3e-4)


def test_base_link_on_table_is_not_a_collision(verifier):
    verifier.set_scene([Cuboid([0.0, 0.0, -0.03], [1.0, 1.0, 0.1])])  # top at z = 0.02 cuts link0
    assert world_vertices(Q0, skip_base=False)[:, 2].min() < 0.02 < world_vertices(Q0)[:, 2].min()
    assert not verifier.scene_collision(Q0)
    assert verifier.min_clearance(Q0) > 0.05
    verifier.set_scene([Cuboid([0.0, 0.0, 0.0], [1.0, 1.0, 0.4])])  # top at 0.2 reaches link1
    assert verifier.scene_collision(Q0)


def test_cylinder_axis_is_local_z(verifier):
    top = world_vertices(Q0)[np.argmax(world_vertices(Q0)[:, 2])]
    centre = top + [0, 0, 0.1]
    verifier.set_scene([Cylinder(centre, 0.02, 0.4)])  # vertical: reaches 0.1 below the top vertex
    assert verifier.scene_collision(Q0)
    lying = Rotation.from_euler("x", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    verifier.set_scene([Cylinder(centre, 0.02, 0.4, lying)])  # horizontal: bottom 8 cm above the top
    assert not verifier.scene_collision(Q0)
    assert verifier.min_clearance(Q0) == pytest.approx(0.08 - 1e-3, abs=2e-3)


# ------------------------------------------------------------------ self collision
def test_neutral_has_only_the_filtered_link7_hand_contact(verifier):
    verifier.set_scene([])
    assert ("panda_link7", "panda_hand") in verifier.self_contact_pairs(Q0, filtered=False)
    assert verifier.self_contact_pairs(Q0) == set()
    assert not verifier.self_collision(Q0)


def _fcl_self_pairs(q: np.ndarray) -> set[tuple[str, str]]:
    """Penetrating non-adjacent arm-link hull pairs by FCL (same filter), placed by raft_gym's FK."""
    poses = link_poses(torch.as_tensor(q))
    objs = {}
    for name in ARM:
        model = fcl.BVHModel()
        model.beginModel(len(HULLS[name].vertices), len(HULLS[name].faces))
        model.addSubModel(HULLS[name].vertices, HULLS[name].faces)
        model.endModel()
        objs[name] = fcl.CollisionObject(model, fcl.Transform(poses[name][:3, :3].numpy(), poses[name][:3, 3].numpy()))
    pairs = set()
    for i, a in enumerate(ARM):
        for b in ARM[i + 1:]:
            if abs(PB_INDEX[a] - PB_INDEX[b]) <= 1 or {a, b} == {"panda_link7", "panda_hand"}:
                continue
            if fcl.collide(objs[a], objs[b], fcl.CollisionRequest(), fcl.CollisionResult()):
                pairs.add((a, b))
    return pairs


def test_folded_configuration_self_collides_like_fcl(verifier):
    verifier.set_scene([])
    rng = np.random.default_rng(3)
    lim = JOINT_LIMITS.numpy()
    for _ in range(200):  # fold the elbow (q4 near its lower limit) with the shoulder pitched forward
        q = rng.uniform(lim[:, 0], lim[:, 1])
        q[3], q[1] = rng.uniform(-3.07, -2.8), rng.uniform(1.2, 1.76)
        fcl_pairs = _fcl_self_pairs(q)
        if fcl_pairs:
            break
    else:
        pytest.fail("no folded self-colliding configuration found")
    assert verifier.self_collision(q)
    assert fcl_pairs <= verifier.self_contact_pairs(q)
    assert not verifier.scene_collision(q)  # self contacts are not scene collisions
    check = verifier.check_trajectory(np.stack([Q0, q]))
    assert check.self_collision.tolist() == [False, True] and check.physical_violation


# ------------------------------------------------------------------ joint limits
def test_joint_limits_are_the_published_ones(verifier):
    assert PUBLISHED_JOINT_LIMITS[5, 0] == pytest.approx(-0.0175)
    cases = [(5, -0.01, False),  # outside the real limit (0.05) but inside the published one
             (5, -0.0175 - 5e-6, False), (5, -0.0175 - 2e-5, True), (0, 2.8973 + 2e-5, True),
             (3, -0.0698 + 5e-6, False), (3, -0.0698 + 2e-5, True)]
    traj = np.stack([Q0] * len(cases))
    for row, (j, value, _) in enumerate(cases):
        traj[row, j] = value
    check = verifier.check_trajectory(traj)
    assert check.joint_limit_violation.tolist() == [bad for *_, bad in cases]


# ------------------------------------------------------------------ success rule
def _rz(deg: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return out


@pytest.fixture()
def free_traj(verifier):
    verifier.set_scene([])
    traj = np.stack([Q0 + 0.2 * np.array([1, -1, 1, -1, 1, 1, 1]) * t for t in np.linspace(1, 0, 6)])
    return traj, fk(NEUTRAL).numpy()


def test_exact_target_succeeds_with_all_info_keys(verifier, free_traj):
    traj, target = free_traj
    info = verifier.evaluate(torch.as_tensor(traj, dtype=torch.float32), target)
    for key in ("min_clearance", "success", "collision", "self_collision", "joint_limit_violation",
                "position_error", "orientation_error", "in_target_volume", "ee_path_length",
                "success_robometrics", "collision_depth", "orientation_path_length"):
        assert isinstance(info[key], np.generic), key
    assert info["success"] and info["success_robometrics"] and info["in_target_volume"]
    assert info["position_error"] < 1e-6 and info["orientation_error"] < 1e-3
    assert info["min_clearance"] == 1.0  # empty scene: the cap


@pytest.mark.parametrize("miss, ok", [(0.008, True), (0.011, False), (0.012, False)])
def test_position_threshold(verifier, free_traj, miss, ok):
    traj, target = free_traj
    target = target.copy()
    target[:3, 3] += miss / math.sqrt(3)
    info = verifier.evaluate(traj, target)
    assert info["position_error"] == pytest.approx(miss, abs=1e-6)
    assert info["success"] == ok and info["success_robometrics"] == ok


@pytest.mark.parametrize("deg, ok", [(14.0, True), (16.0, False)])
def test_orientation_threshold(verifier, free_traj, deg, ok):
    traj, target = free_traj
    info = verifier.evaluate(traj, target @ _rz(deg))
    assert info["orientation_error"] == pytest.approx(deg, abs=1e-6)
    assert info["success"] == ok and info["success_robometrics"]  # robometrics has no orientation term


def test_orientation_double_cover_and_range(verifier, free_traj):
    traj, target = free_traj
    quat = Rotation.from_matrix(target[:3, :3]).as_quat()[[3, 0, 1, 2]]
    for sign in (1, -1):
        info = verifier.evaluate(traj, (target[:3, 3], sign * quat))
        assert info["orientation_error"] < 1e-4 and info["success"]
    assert verifier.evaluate(traj, target @ _rz(179))["orientation_error"] == pytest.approx(179, abs=1e-6)
    assert verifier.evaluate(traj, target @ _rz(181))["orientation_error"] == pytest.approx(179, abs=1e-6)
    rots = Rotation.random(50, random_state=0).as_matrix()
    expected = np.degrees((Rotation.from_matrix(rots) * Rotation.from_matrix(rots[::-1]).inv()).magnitude())
    np.testing.assert_allclose(orientation_error_deg(rots, rots[::-1]), expected, atol=1e-8)


def test_region_check(verifier, free_traj):
    traj, target = free_traj
    final = target[:3, 3]
    shifted = target.copy()
    shifted[:3, 3] += [0.008, 0, 0]  # 8 mm away: position alone would pass
    between = Cuboid(final - [0.046, 0, 0], [0.1, 0.1, 0.1])  # contains the final position, not the target
    info = verifier.evaluate(traj, shifted, negative_volumes=[between])
    assert info["in_negative_volume"] and not info["success"] and info["success_robometrics"]
    around_both = Cuboid(final, [0.1, 0.1, 0.1])  # contains the target itself: ignored
    assert verifier.evaluate(traj, shifted, negative_volumes=[around_both])["success"]
    inside = verifier.evaluate(traj, shifted, target_volume=Cylinder(final, 0.02, 0.05))
    assert inside["in_target_volume"] and inside["success"]
    outside = verifier.evaluate(traj, shifted, target_volume=Cuboid(final + [0.1, 0, 0], [0.05, 0.05, 0.05]))
    assert not outside["in_target_volume"] and not outside["success"]


def test_violations_fail_success(verifier, free_traj):
    traj, target = free_traj
    bad = traj.copy()
    bad[2, 5] = -0.1  # j6 below the published limit mid-trajectory
    info = verifier.evaluate(bad, target)
    assert info["joint_limit_violation"] and info["physical_violation"] and not info["success"]
    assert not info["success_robometrics"] and not info["collision"]
    verifier.set_scene([forearm_box()])
    info = verifier.evaluate(traj, target)
    assert info["collision"] and info["collision_depth"] > 0 and info["min_clearance"] < 0 and not info["success"]


def test_path_lengths_on_a_base_rotation(verifier):
    verifier.set_scene([])
    theta = 0.8
    traj = np.stack([Q0] * 201)
    traj[:, 0] = Q0[0] + np.linspace(0, theta, 201)
    p = fk(NEUTRAL).numpy()[:3, 3]
    info = verifier.evaluate(traj, fk(torch.as_tensor(traj[-1])).numpy())
    assert info["ee_path_length"] == pytest.approx(math.hypot(p[0], p[1]) * theta, rel=1e-4)
    assert info["orientation_path_length"] == pytest.approx(math.degrees(theta), rel=1e-6)
    assert info["success"] and info["num_waypoints"] == 201


# ------------------------------------------------------------------ trajectories, scenes, inputs
def test_resolution_catches_collision_between_waypoints(verifier):
    p = fk(NEUTRAL).numpy()[:3, 3]
    wall = Cuboid([p[0], 0.0, p[2]], [0.1, 0.01, 0.2])  # thin wall on the x axis, where the hand passes
    verifier.set_scene([wall])
    traj = np.stack([Q0, Q0])
    traj[:, 0] = [-0.6, 0.6]
    coarse = verifier.check_trajectory(traj)
    assert not coarse.in_collision and coarse.segment_scene_collision is None
    fine = verifier.check_trajectory(traj, resolution=0.05)
    assert fine.segment_scene_collision.tolist() == [True] and fine.in_collision
    assert fine.segment_collision_depth[0] > 0 and not fine.scene_collision.any()
    assert not verifier.evaluate(traj, fk(torch.as_tensor(traj[-1])).numpy(), resolution=0.05)["success"]
    assert verifier.evaluate(traj, fk(torch.as_tensor(traj[-1])).numpy())["success"]  # waypoints only


def test_set_scene_reuses_and_resets(verifier):
    import pybullet as pb

    hit = forearm_box()
    far = Cuboid([1.5, 0, 0.5], [0.2, 0.3, 0.4])
    zero = Cuboid([0.3, 0, 0.5], [0.0, 1.0, 1.0])  # zero volume: skipped
    verifier.set_scene([hit, far, zero])
    assert len(verifier.obstacles) == 2 and verifier.scene_collision(Q0)
    far_id = verifier.body_ids[1]
    moved_far = Cuboid([-1.5, 0, 0.5], [0.2, 0.3, 0.4])
    verifier.set_scene([Cylinder([0, 1.5, 0.5], 0.1, 0.3), moved_far])
    assert verifier.body_ids[1] == far_id  # same dims → same body, moved
    assert pb.getNumBodies(physicsClientId=verifier.client_id) == 3  # robot + 2: the hit box was removed
    assert not verifier.scene_collision(Q0)
    verifier.set_scene(Primitives.from_scene([hit, far, zero], num_cuboids=5, num_cylinders=2))
    assert verifier.scene_collision(Q0) and len(verifier.body_ids) == 2
    verifier.set_scene([])
    assert not verifier.scene_collision(Q0) and pb.getNumBodies(physicsClientId=verifier.client_id) == 1
    with pytest.raises(ValueError, match="batch shape"):
        verifier.set_scene(Primitives.stack([Primitives.from_scene([hit])] * 2))
    with pytest.raises(ValueError, match="Cuboid or Cylinder"):
        verifier.set_scene([hit, "box"])


def test_instances_are_independent():
    with BulletVerifier() as a, BulletVerifier([Cuboid([0.3, 0.0, 0.7], [0.3, 0.3, 0.3])]) as b:
        assert a.client_id != b.client_id
        assert not a.scene_collision(Q0) and b.scene_collision(Q0)
    with pytest.raises(ValueError, match="closed"):
        a.scene_collision(Q0)


def test_bad_inputs(verifier):
    with pytest.raises(ValueError, match="NaN"):
        verifier.scene_collision(np.full(7, np.nan))
    with pytest.raises(ValueError, match="shape"):
        verifier.check_trajectory(np.zeros((4, 6)))
    with pytest.raises(ValueError, match="resolution"):
        verifier.check_trajectory(np.stack([Q0, Q0]), resolution=0.0)
    with pytest.raises(ValueError, match="target_pose"):
        verifier.evaluate(np.stack([Q0, Q0]), np.eye(3))
    with pytest.raises(ValueError, match="rigid"):
        verifier.evaluate(np.stack([Q0, Q0]), 2 * np.eye(4))


def test_primitive_sdf_hand_values():
    box = Cuboid([1.0, 0.0, 0.0], [0.2, 0.4, 0.6], Rotation.from_euler("z", 90, degrees=True).as_quat()[[3, 0, 1, 2]])
    assert primitive_sdf(box, [1.0, 0.0, 0.0]) == pytest.approx(-0.1)  # nearest faces: rotated x extent 0.1
    assert primitive_sdf(box, [1.5, 0.0, 0.0]) == pytest.approx(0.3)  # rotated: x half-extent is 0.2
    assert primitive_sdf(box, [1.0, 0.2, 0.0]) == pytest.approx(0.1)  # y half-extent is 0.1
    cyl = Cylinder([0, 0, 0], 0.1, 0.4)
    assert primitive_sdf(cyl, [0.3, 0, 0]) == pytest.approx(0.2)
    assert primitive_sdf(cyl, [0.4, 0, 0.5]) == pytest.approx(math.hypot(0.3, 0.3))
    assert primitive_sdf(cyl, [0.0, 0.0, 0.15]) == pytest.approx(-0.05)


def test_world_rebuild_bounds_bullet_memory(monkeypatch):
    import raft_gym.sim.verifier as module

    monkeypatch.setattr(module, "_MAX_CREATED_BODIES", 5)
    with BulletVerifier() as v:
        for k in range(6):  # fresh dims every scene: 3 new bodies each time, a rebuild every other scene
            dims = 0.03 + 0.001 * k
            v.set_scene([Cuboid([1.5, 0, 0.5], [dims] * 3), Cuboid([-1.5, 0, 0.5], [dims] * 3), forearm_box()])
            assert v._created <= 5 and len(v.body_ids) == 3
            assert v.scene_collision(Q0) and not v.self_collision(Q0)
        v.set_scene([])
        assert not v.scene_collision(Q0) and v.self_contact_pairs(Q0, filtered=False) == {("panda_link7", "panda_hand")}
