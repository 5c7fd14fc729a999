"""BulletVerifier = MπNets' validity rule (spec §6.2–§6.3): hand-worked cases of each term (low- AND high-detail
scene collision, bullet OR sphere self collision, published limits ± 1e-5), the success rule and its dense
column, the generator's rule, inputs."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from raft_gym.robot import JOINT_LIMITS, NEUTRAL, PUBLISHED_JOINT_LIMITS, fk, link_poses
from raft_gym.robot.spheres import self_collision
from raft_gym.scene import Cuboid, Cylinder
from raft_gym.sim import BulletVerifier, orientation_error_deg, primitive_sdf

Q0 = NEUTRAL.numpy()


def _low_detail_hull(link: str):
    import trimesh

    from raft_gym.robot import URDF_PATH

    return trimesh.load(URDF_PATH.parent / "meshes" / "collision" / f"{link.removeprefix('panda_')}.obj",
                        force="mesh").convex_hull


def link_box(link: str, size: float, q=NEUTRAL, point=None) -> Cuboid:
    """A cube of side ``size`` at ``point`` (link frame; default the centroid of the link's low-detail hull),
    posed at q by our FK."""
    point = _low_detail_hull(link).centroid if point is None else point
    pose = link_poses(torch.as_tensor(q, dtype=torch.float64))[link].numpy()
    return Cuboid(pose[:3, :3] @ point + pose[:3, 3], [size] * 3)


def concavity_point(link: str) -> tuple[np.ndarray, float]:
    """The point of the link's low-detail hull farthest from both that hull's surface and every high-detail
    piece (among 20,000 uniform samples), and that distance: a spot only the low-detail model occupies."""
    import trimesh

    from raft_gym.robot.hd_model import link_pieces

    hull = _low_detail_hull(link)
    box = np.random.default_rng(0).uniform(*hull.bounds, (20000, 3))
    inside = box[hull.contains(box)]
    pieces = [trimesh.load(f, force="mesh").apply_transform(pose).convex_hull for f, pose in link_pieces(link)]
    to_piece = np.max([trimesh.proximity.signed_distance(p, inside) for p in pieces], axis=0)  # < 0: outside all
    margin = np.minimum(-to_piece, trimesh.proximity.signed_distance(hull, inside))
    return inside[margin.argmax()], float(margin.max())


@pytest.fixture(scope="module")
def verifier():
    with BulletVerifier() as v:
        yield v


# ------------------------------------------------------------------ scene collision: low AND high detail
def test_low_detail_contact_alone_is_valid(verifier):
    """A 3 cm cube in the forearm's concavity: inside the low-detail hull, clear of every high-detail piece —
    only one model penetrates, so MπNets' rule calls it free."""
    point, margin = concavity_point("panda_link5")
    assert margin > 0.03 * 3 ** 0.5 / 2 + 0.005  # the cube's half-diagonal fits with 5 mm to spare
    verifier.set_scene([link_box("panda_link5", 0.03, point=point)])
    low, high = verifier._low.contacts(Q0), verifier._high.contacts(Q0)
    assert low[1] and not high[1]
    flags = verifier.config_flags(Q0)
    assert not flags.scene[0] and not flags.violation[0] and flags.low_contact[0]
    assert verifier.valid(Q0)[0] and not verifier.generator_valid(Q0)[0]  # the generator wants no contact at all
    assert not verifier.scene_collision(Q0) and verifier.collision_depth(Q0) == 0.0


def test_both_models_in_contact_is_a_collision(verifier):
    verifier.set_scene([link_box("panda_link5", 0.15)])
    assert verifier._low.contacts(Q0)[1] and verifier._high.contacts(Q0)[1]
    assert verifier.scene_collision(Q0) and verifier.collision_depth(Q0) > 0.01
    away = Q0.copy()
    away[1] = 0.5  # leans the arm forward, away from the box
    check = verifier.check_trajectory(np.stack([away, Q0]))
    assert check.scene_collision.tolist() == [False, True] and check.in_collision and check.physical_violation
    assert check.collision_depth[0] == 0.0 and check.max_collision_depth == check.collision_depth[1] > 0


# ------------------------------------------------------------------ self collision: bullet OR spheres
def test_sphere_self_collision_that_bullet_misses_is_invalid(verifier):
    verifier.set_scene([])
    rng = np.random.default_rng(0)
    lim = JOINT_LIMITS.numpy()
    for q in rng.uniform(lim[:, 0], lim[:, 1], (300, 7)):
        if self_collision(torch.as_tensor(q)).item() and not verifier._low.contacts(q)[2] \
                and not verifier._high.contacts(q)[2]:
            break
    else:
        pytest.fail("no configuration with sphere-only self collision among 300")
    assert verifier.self_collision(q) and not verifier.valid(q)[0]
    assert not verifier.scene_collision(q)


def test_bullet_self_contact_counts(verifier):
    verifier.set_scene([])
    rng = np.random.default_rng(3)
    lim = JOINT_LIMITS.numpy()
    for _ in range(300):  # fold the elbow (q4 near its lower limit) with the shoulder pitched forward
        q = rng.uniform(lim[:, 0], lim[:, 1])
        q[3], q[1] = rng.uniform(-3.07, -2.8), rng.uniform(1.2, 1.76)
        if verifier.self_contact_pairs(q, model="high"):
            break
    else:
        pytest.fail("no folded configuration with high-detail self contact")
    assert verifier.self_collision(q) and not verifier.scene_collision(q)
    assert not verifier.self_collision(Q0) and verifier.self_contact_pairs(Q0, model="high") == set()


# ------------------------------------------------------------------ joint limits
def test_joint_limits_are_the_published_ones(verifier):
    verifier.set_scene([])
    assert PUBLISHED_JOINT_LIMITS[5, 0] == pytest.approx(-0.0175)
    cases = [(5, -0.01, False),  # outside the real limit (0.05) but inside the published one
             (5, -0.0175 - 5e-6, False), (5, -0.0175 - 1e-4, True), (0, 2.8973 + 1e-5 - 1e-9, False),
             (0, 2.8973 + 1e-4, True), (3, -0.0698 + 5e-6, False), (3, -0.0698 + 1e-4, True)]
    traj = np.stack([Q0] * len(cases))
    for row, (j, value, _) in enumerate(cases):
        traj[row, j] = value
    check = verifier.check_trajectory(traj)
    assert check.joint_limit_violation.tolist() == [bad for *_, bad in cases]
    # joint 6 near its lower limit folds the wrist onto the forearm: MπNets' spheres flag every such row
    assert self_collision(torch.as_tensor(traj[:3])).all()
    assert verifier.valid(traj[3:]).tolist() == [not bad for *_, bad in cases[3:]]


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
    verifier.set_scene([link_box("panda_link5", 0.15)])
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


# ------------------------------------------------------------------ between waypoints: the dense column
def test_collision_only_between_waypoints_fails_dense_success(verifier):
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
    info = verifier.evaluate(traj, fk(torch.as_tensor(traj[-1])).numpy())
    assert info["success"] and not info["success_dense"]  # MπNets scores the waypoints only
    assert not verifier.dense_valid(traj) and verifier.all_valid(traj)
    verifier.set_scene([])
    info = verifier.evaluate(traj, fk(torch.as_tensor(traj[-1])).numpy())
    assert info["success"] and info["success_dense"] and verifier.dense_valid(traj)


def test_generator_rule_adds_low_detail_contacts(verifier):
    verifier.set_scene([link_box("panda_link5", 0.03, point=concavity_point("panda_link5")[0])])
    traj = np.stack([Q0, Q0])
    traj[0, 0] = 1.5  # swings the forearm away from the box
    check = verifier.check_trajectory(traj)
    assert not check.physical_violation and check.generator_violation
    assert check.low_detail_contact.tolist() == [False, True]
    assert verifier.all_valid(traj) and not verifier.all_valid(traj, generator=True)


def test_scenes_are_built_when_a_query_needs_them():
    """set_scene checks the obstacles at once but builds a world's scene only when a query asks that world:
    the generator's rule never builds the high-detail scene, a low-detail contact does; the verdicts are those
    of a verifier built with the scene up front."""
    box = link_box("panda_link5", 0.15)
    with BulletVerifier() as lazy, BulletVerifier([box]) as eager:
        lazy.set_scene([box])
        assert lazy.obstacles == [box] and lazy._worlds["low"].obstacles == lazy._worlds["high"].obstacles == []
        with pytest.raises(ValueError, match="Cuboid or Cylinder"):
            lazy.set_scene(["box"])
        assert lazy.obstacles == [box]  # a rejected scene leaves the current one
        away = Q0.copy()
        away[1] = 0.5  # leans the arm forward, away from the box
        assert lazy.generator_valid(np.stack([away, Q0])).tolist() == [True, False]
        assert lazy._worlds["low"].obstacles == [box] and lazy._worlds["high"].obstacles == []
        assert lazy.collision_depth(Q0) == eager.collision_depth(Q0) > 0.01
        assert lazy._worlds["high"].obstacles == [box]
        lazy.set_scene([])
        assert not lazy.scene_collision(Q0) and lazy._worlds["low"].obstacles == []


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
    with pytest.raises(ValueError, match="resolution"):
        verifier.evaluate(np.stack([Q0, Q0]), np.eye(4), dense_resolution=-1.0)
    with pytest.raises(ValueError, match="target_pose"):
        verifier.evaluate(np.stack([Q0, Q0]), np.eye(3))
    with pytest.raises(ValueError, match="rigid"):
        verifier.evaluate(np.stack([Q0, Q0]), 2 * np.eye(4))
    with pytest.raises(ValueError, match="'low' or 'high'"):
        verifier.self_contact_pairs(Q0, model="medium")


def test_primitive_sdf_hand_values():
    box = Cuboid([1.0, 0.0, 0.0], [0.2, 0.4, 0.6], Rotation.from_euler("z", 90, degrees=True).as_quat()[[3, 0, 1, 2]])
    assert primitive_sdf(box, [1.0, 0.0, 0.0]) == pytest.approx(-0.1)  # nearest faces: rotated x extent 0.1
    assert primitive_sdf(box, [1.5, 0.0, 0.0]) == pytest.approx(0.3)  # rotated: x half-extent is 0.2
    assert primitive_sdf(box, [1.0, 0.2, 0.0]) == pytest.approx(0.1)  # y half-extent is 0.1
    cyl = Cylinder([0, 0, 0], 0.1, 0.4)
    assert primitive_sdf(cyl, [0.3, 0, 0]) == pytest.approx(0.2)
    assert primitive_sdf(cyl, [0.4, 0, 0.5]) == pytest.approx(math.hypot(0.3, 0.3))
    assert primitive_sdf(cyl, [0.0, 0.0, 0.15]) == pytest.approx(-0.05)


def test_self_contacts_come_from_an_obstacle_free_high_detail_world():
    """The rule asks self contacts of a high-detail world without obstacles (cheaper): on configurations near a
    dresser's obstacles, including self-colliding ones, its filtered pairs equal those of the world holding the
    scene, and the rule's verdicts equal the verdicts computed with the scene world alone."""
    from raft_gym.problems import sample_problem

    problem = sample_problem("dresser", "task_oriented", 3)
    rng = np.random.default_rng(0)
    lo, hi = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()
    qs = np.concatenate([problem.q_start + rng.normal(0, 0.4, (150, 7)), rng.uniform(lo, hi, (150, 7))])
    with BulletVerifier(problem.obstacles) as verifier:
        assert verifier._high_self.obstacles == [] and verifier._high.obstacles
        pairs = [(verifier._high.contacts(q)[2], verifier._high_self.contacts(q)[2]) for q in qs]
        assert all(a == b for a, b in pairs) and sum(bool(a) for a, _ in pairs) >= 10
        flags = verifier.config_flags(qs)
        spheres = self_collision(torch.as_tensor(qs)).numpy()
        for i, q in enumerate(qs):
            low = verifier._low.contacts(q)
            depth, hit, high_self = verifier._high.contacts(q)
            assert flags.scene[i] == (low[1] and hit) and flags.self[i] == (spheres[i] or bool(high_self)), i
