"""BulletWorld on the low-detail model: contact semantics against mesh geometry placed by our own FK (trimesh /
FCL references), the self-collision filter, scene reuse and the world rebuild."""
import math

import fcl
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from raft_gym.robot import JOINT_LIMITS, NEUTRAL, URDF_PATH, link_poses
from raft_gym.scene import Cuboid, Cylinder, Primitives
from raft_gym.scene.bullet_world import BulletWorld, filter_self_pairs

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


class LowDetail(BulletWorld):
    """The low-detail world with the one-configuration queries these tests use."""

    def __init__(self):
        super().__init__(URDF_PATH)

    def scene_collision(self, q) -> bool:
        return self.contacts(np.asarray(q, dtype=np.float64))[1]

    def collision_depth(self, q) -> float:
        return self.contacts(np.asarray(q, dtype=np.float64))[0]

    def self_contact_pairs(self, q) -> set[tuple[str, str]]:
        pairs = self.contacts(np.asarray(q, dtype=np.float64))[2]
        return {(self.link_name(a), self.link_name(b)) for a, b in sorted(pairs)}

    def clearance(self, q, cap: float = 1.0) -> float:
        return self.min_clearance(np.asarray(q, dtype=np.float64)[None], cap)


@pytest.fixture(scope="module")
def world():
    w = LowDetail()
    yield w
    w.close()


# ------------------------------------------------------------------ scene collision
def test_far_box_free_with_clearance_matching_mesh_geometry(world):
    face_x = 1.2
    world.set_scene([Cuboid([face_x + 0.5, 0.0, 0.5], [1.0, 3.0, 3.0])])
    assert not world.scene_collision(Q0)
    assert world.collision_depth(Q0) == 0.0
    gap = face_x - world_vertices(Q0)[:, 0].max()
    # bullet's convex hulls carry a 1 mm margin: the reported distance is the true gap − 1 mm
    assert world.clearance(Q0) == pytest.approx(gap - 1e-3, abs=2e-4)
    assert world.clearance(Q0, cap=0.5) == 0.5  # nothing within the cap


def test_box_through_forearm_collides_with_depth(world):
    world.set_scene([forearm_box()])
    assert world.scene_collision(Q0)
    assert world.collision_depth(Q0) > 0.01
    assert world.clearance(Q0) < -0.01
    away = Q0.copy()
    away[0] = 1.5  # swings the arm away
    assert not world.scene_collision(away) and world.collision_depth(away) == 0.0


@pytest.mark.parametrize("gap, contact", [(0.002, False), (-0.004, True)])
def test_gap_versus_penetration(world, gap, contact):
    top = world_vertices(Q0)[:, 2].max()
    world.set_scene([Cuboid([0.3, 0.0, top + gap + 0.05], [0.6, 0.6, 0.1])])
    assert world.scene_collision(Q0) is contact
    if contact:
        assert world.collision_depth(Q0) == pytest.approx(-gap + 1e-3, abs=3e-4)
    else:
        assert world.clearance(Q0) == pytest.approx(gap - 1e-3, abs=3e-4)


def test_base_link_on_table_is_not_a_collision(world):
    world.set_scene([Cuboid([0.0, 0.0, -0.03], [1.0, 1.0, 0.1])])  # top at z = 0.02 cuts link0
    assert world_vertices(Q0, skip_base=False)[:, 2].min() < 0.02 < world_vertices(Q0)[:, 2].min()
    assert not world.scene_collision(Q0)
    assert world.clearance(Q0) > 0.05
    world.set_scene([Cuboid([0.0, 0.0, 0.0], [1.0, 1.0, 0.4])])  # top at 0.2 reaches link1
    assert world.scene_collision(Q0)


def test_cylinder_axis_is_local_z(world):
    top = world_vertices(Q0)[np.argmax(world_vertices(Q0)[:, 2])]
    centre = top + [0, 0, 0.1]
    world.set_scene([Cylinder(centre, 0.02, 0.4)])  # vertical: reaches 0.1 below the top vertex
    assert world.scene_collision(Q0)
    lying = Rotation.from_euler("x", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    world.set_scene([Cylinder(centre, 0.02, 0.4, lying)])  # horizontal: bottom 8 cm above the top
    assert not world.scene_collision(Q0)
    assert world.clearance(Q0) == pytest.approx(0.08 - 1e-3, abs=2e-3)


# ------------------------------------------------------------------ self collision
def test_filtered_pairs_are_switched_off_and_neutral_is_free(world):
    import pybullet as pb

    world.set_scene([])
    assert world.self_contact_pairs(Q0) == set()
    # link7 and the hand always touch (the filtered pair): bullet reports it only with the filter pair on
    world.set_q(Q0)
    pb.setCollisionFilterPair(world.robot, world.robot, 6, 8, 1, physicsClientId=world.client)
    pb.performCollisionDetection(physicsClientId=world.client)
    touching = {(c[3], c[4]) for c in pb.getContactPoints(world.robot, world.robot, physicsClientId=world.client)
                if c[8] < 0}
    pb.setCollisionFilterPair(world.robot, world.robot, 6, 8, 0, physicsClientId=world.client)
    assert touching & {(6, 8), (8, 6)}
    assert filter_self_pairs({(6, 8), (0, 2), (3, 4), (2, 9), (-1, 1)}) == {(0, 2), (-1, 1)}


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


def test_folded_configuration_self_collides_like_fcl(world):
    world.set_scene([])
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
    assert fcl_pairs and fcl_pairs <= world.self_contact_pairs(q)
    assert not world.scene_collision(q)  # self contacts are not scene collisions


def test_set_scene_reuses_and_resets(world):
    import pybullet as pb

    hit = forearm_box()
    far = Cuboid([1.5, 0, 0.5], [0.2, 0.3, 0.4])
    zero = Cuboid([0.3, 0, 0.5], [0.0, 1.0, 1.0])  # zero volume: skipped
    world.set_scene([hit, far, zero])
    assert len(world.obstacles) == 2 and world.scene_collision(Q0)
    far_id = world.body_ids[1]
    moved_far = Cuboid([-1.5, 0, 0.5], [0.2, 0.3, 0.4])
    world.set_scene([Cylinder([0, 1.5, 0.5], 0.1, 0.3), moved_far])
    assert world.body_ids[1] == far_id  # same dims → same body, moved
    assert pb.getNumBodies(physicsClientId=world.client) == 3  # robot + 2: the hit box was removed
    assert not world.scene_collision(Q0)
    world.set_scene(Primitives.from_scene([hit, far, zero], num_cuboids=5, num_cylinders=2))
    assert world.scene_collision(Q0) and len(world.body_ids) == 2
    world.set_scene([])
    assert not world.scene_collision(Q0) and pb.getNumBodies(physicsClientId=world.client) == 1
    with pytest.raises(ValueError, match="batch shape"):
        world.set_scene(Primitives.stack([Primitives.from_scene([hit])] * 2))
    with pytest.raises(ValueError, match="Cuboid or Cylinder"):
        world.set_scene([hit, "box"])


def test_world_rebuild_bounds_bullet_memory(monkeypatch):
    import raft_gym.scene.bullet_world as module

    monkeypatch.setattr(module, "_MAX_CREATED_BODIES", 5)
    v = LowDetail()
    for k in range(6):  # fresh dims every scene: 3 new bodies each time, a rebuild every other scene
        dims = 0.03 + 0.001 * k
        v.set_scene([Cuboid([1.5, 0, 0.5], [dims] * 3), Cuboid([-1.5, 0, 0.5], [dims] * 3), forearm_box()])
        assert v._created <= 5 and len(v.body_ids) == 3
        assert v.scene_collision(Q0) and not v.self_contact_pairs(Q0)
    v.set_scene([])
    assert not v.scene_collision(Q0) and v.robot == 0  # the rebuilt world's robot is its first body
    v.close()


def test_a_query_does_not_depend_on_the_queries_before_it():
    """Near a dresser's obstacles, the contacts reported at each configuration (depth, hit, self pairs) are the same
    whether the configurations are asked in one order or the reverse — bullet's default 2 cm contact breaking
    threshold kept earlier configurations' points (5 of these 800 changed depth with the order) — and a fresh
    world asked one configuration alone agrees."""
    from raft_gym.problems import sample_problem

    problem = sample_problem("dresser", "task_oriented", 3)
    lim = JOINT_LIMITS.numpy()
    rng = np.random.default_rng(0)
    q = np.clip(np.concatenate([problem.q_start + rng.normal(0, 0.1, (400, 7)),
                                problem.q_goal + rng.normal(0, 0.1, (400, 7))]), lim[:, 0], lim[:, 1])
    w = BulletWorld(URDF_PATH)
    try:
        w.set_scene(problem.obstacles)
        forward = [w.contacts(x) for x in q]
        backward = [w.contacts(x) for x in q[::-1]][::-1]
        assert forward == backward and sum(hit for _, hit, _ in forward) >= 100
        hits = [i for i, (_, hit, _) in enumerate(forward) if hit][:5]
        for i in hits:
            w.set_scene(problem.obstacles[:0])
            w.set_scene(problem.obstacles)
            assert w.contacts(q[i]) == forward[i]
    finally:
        w.close()
