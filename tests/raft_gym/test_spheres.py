"""Collision spheres: the scene set is conservative against pybullet's collision hulls, centres follow the links;
the self set gives MπNets' own verdicts (robofin)."""
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import torch

from raft_gym import robot
from raft_gym.geometry.clearance import scene_collision
from raft_gym.robot.spheres import SphereModel, load_collision_spheres
from raft_gym.scene.primitives import Primitives

ARM_JOINTS = range(7)
FINGER_JOINTS = (9, 10)


def random_configs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)


class Bullet:
    """One DIRECT client with the Panda and a pool of static obstacles."""

    PARK = (10.0, 10.0, 10.0)

    def __init__(self, pool: int = 0, seed: int = 0):
        self.cid = p.connect(p.DIRECT)
        self.robot = p.loadURDF(str(robot.URDF_PATH), useFixedBase=True, physicsClientId=self.cid)
        for j in FINGER_JOINTS:
            p.resetJointState(self.robot, j, robot.FINGER_OPENING, physicsClientId=self.cid)
        rng = np.random.default_rng(seed)
        self.boxes, self.cylinders = [], []
        for _ in range(pool):
            half = rng.uniform(0.01, 0.15, 3)
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist(), physicsClientId=self.cid)
            body = p.createMultiBody(0, shape, basePosition=self.PARK, physicsClientId=self.cid)
            self.boxes.append((body, 2 * half))
            radius, height = rng.uniform(0.01, 0.1), rng.uniform(0.02, 0.3)
            shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=self.cid)
            body = p.createMultiBody(0, shape, basePosition=self.PARK, physicsClientId=self.cid)
            self.cylinders.append((body, radius, height))
        # pybullet's collision hull vertices of every non-base link, in the link's inertial frame
        self.hulls = {j: np.asarray(p.getMeshData(self.robot, j, physicsClientId=self.cid)[1])
                      for j in list(range(7)) + [8, 9, 10]}

    def set_q(self, q) -> None:
        for j in ARM_JOINTS:
            p.resetJointState(self.robot, j, float(q[j]), physicsClientId=self.cid)

    def hull_point(self, link: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random hull vertex of ``link`` and its outward direction from the hull centroid, world frame
        (at the configuration last set)."""
        pos, orn = p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.cid)[:2]
        rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        hull = self.hulls[link]
        v = hull[rng.integers(len(hull))]
        out = rot @ (v - hull.mean(0))
        return rot @ v + np.asarray(pos), out / np.linalg.norm(out)

    def scene_contact(self, obstacles) -> bool:
        """Penetration between any non-base robot link and one of ``obstacles`` (bullet's own base rule)."""
        p.performCollisionDetection(physicsClientId=self.cid)
        for body in obstacles:
            for c in p.getContactPoints(self.robot, body, physicsClientId=self.cid):
                if c[8] < 0 and c[3] != -1:
                    return True
        return False

    def close(self):
        p.disconnect(self.cid)


def xyzw_to_wxyz(q):
    return [q[3], q[0], q[1], q[2]]


def near_obstacle_trials(n: int, seed: int = 0):
    """n random configurations, each with one box and one cylinder placed near random points of the links.

    Returns (q (n, 7), Primitives batch (n,), pybullet penetration (n,) bool).
    """
    rng = np.random.default_rng(seed)
    sim = Bullet(pool=48, seed=seed)
    qs = random_configs(n, seed)
    links = list(sim.hulls)
    C = dict(centers=np.zeros((n, 1, 3)), dims=np.zeros((n, 1, 3)), quats=np.zeros((n, 1, 4)))
    Y = dict(centers=np.zeros((n, 1, 3)), radii=np.zeros((n, 1)), heights=np.zeros((n, 1)), quats=np.zeros((n, 1, 4)))
    hit = np.zeros(n, dtype=bool)
    try:
        for i in range(n):
            sim.set_q(qs[i])
            box, bdims = sim.boxes[rng.integers(len(sim.boxes))]
            cyl, radius, height = sim.cylinders[rng.integers(len(sim.cylinders))]
            placed = []
            for body in (box, cyl):
                point, outward = sim.hull_point(links[rng.integers(len(links))], rng)
                u = outward + 0.7 * rng.normal(size=3)
                u /= np.linalg.norm(u)
                quat = rng.normal(size=4)
                quat /= np.linalg.norm(quat)  # pybullet order (x, y, z, w)
                rot = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
                local = rot.T @ u  # support of the obstacle towards the robot point, along −u
                if body == box:
                    support = np.abs(local) @ (bdims / 2)
                else:
                    support = radius * np.sqrt(max(0.0, 1 - local[2] ** 2)) + height / 2 * abs(local[2])
                centre = point + u * (support + rng.uniform(-0.005, 0.15))
                p.resetBasePositionAndOrientation(body, centre.tolist(), quat.tolist(), physicsClientId=sim.cid)
                placed.append((body, centre, xyzw_to_wxyz(quat)))
            hit[i] = sim.scene_contact([box, cyl])
            (_, C["centers"][i, 0], C["quats"][i, 0]), (_, Y["centers"][i, 0], Y["quats"][i, 0]) = placed
            C["dims"][i, 0], Y["radii"][i, 0], Y["heights"][i, 0] = bdims, radius, height
            for body in (box, cyl):
                p.resetBasePositionAndOrientation(body, Bullet.PARK, [0, 0, 0, 1], physicsClientId=sim.cid)
    finally:
        sim.close()
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    ones = torch.ones(n, 1, dtype=torch.bool)
    prims = Primitives(t(C["centers"]), t(C["dims"]), t(C["quats"]), ones, t(Y["centers"]), t(Y["radii"]),
                       t(Y["heights"]), t(Y["quats"]), ones.clone())
    return qs, prims, torch.as_tensor(hit)


def test_spheres_conservative_vs_pybullet_near_obstacles():
    """10,000 configs with obstacles near the links: pybullet penetration ⇒ sphere collision, always."""
    n = 10_000
    qs, prims, bullet_hit = near_obstacle_trials(n, seed=0)
    sphere_hit = scene_collision(qs, prims)
    missed = int((bullet_hit & ~sphere_hit).sum())
    false_hit = int((sphere_hit & ~bullet_hit).sum())
    free = int((~bullet_hit).sum())
    print(f"\npybullet colliding {bullet_hit.float().mean():.1%}; sphere-free but pybullet-colliding {missed}; "
          f"false collisions {false_hit} = {false_hit / n:.1%} of all, {false_hit / max(free, 1):.1%} of pybullet-free")
    assert 0.25 < bullet_hit.float().mean() < 0.75, "the trials should collide often but not always"
    assert missed == 0


def test_centers_follow_link_poses():
    model = load_collision_spheres()
    q = random_configs(32, seed=1)
    c = model.centers(q)
    poses = robot.link_poses(q)
    for s in range(model.num_spheres):
        pose = poses[model.link_names[model.link_index[s]]]
        expected = pose[:, :3, :3] @ model.local_centers[s] + pose[:, :3, 3]
        torch.testing.assert_close(c[:, s], expected)
    # Moving only joint 7 moves nothing before link7 and every sphere from link7 on.
    q2 = q.clone()
    q2[:, 6] += 0.3
    moved = (model.centers(q2) - c).norm(dim=-1).amax(0) > 1e-9
    after = torch.tensor([model.link_names[i] in ("panda_link7", "panda_hand", "panda_leftfinger",
                                                  "panda_rightfinger") for i in model.link_index])
    link7 = model.link_index == model.link_names.index("panda_link7")
    on_axis = (model.local_centers[:, :2].norm(dim=-1) < 1e-9) & link7
    assert not moved[~after].any()
    assert moved[after & ~on_axis].all()
    assert torch.equal(model.centers(q, include_base=False), c[:, ~model.is_base])
    single = model.centers(q[0].float())
    assert single.dtype == torch.float32 and single.shape == (model.num_spheres, 3)
    torch.testing.assert_close(single.double(), c[0], rtol=0, atol=1e-5)
    assert torch.equal(model.centers(q.reshape(4, 8, 7)), c.reshape(4, 8, -1, 3))


def test_sphere_data_shape_and_counts():
    model = load_collision_spheres()
    assert load_collision_spheres() is model  # cached
    assert set(model.link_names) == {"panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4",
                                     "panda_link5", "panda_link6", "panda_link7", "panda_hand",
                                     "panda_leftfinger", "panda_rightfinger"}
    assert 40 <= model.num_spheres <= 90
    assert model.is_base.sum() >= 1
    assert all(model.link_names[i] == "panda_link0" for i in model.link_index[model.is_base])
    with pytest.raises(ValueError, match="unknown link"):
        SphereModel({"panda_link9": [[0, 0, 0, 0.1]]})
    with pytest.raises(ValueError, match="r > 0"):
        SphereModel({"panda_link1": [[0, 0, 0, -0.1]]})
    with pytest.raises(ValueError, match="NaN"):
        model.centers(torch.full((7,), float("nan")))


def test_spheres_cover_pybullet_hulls_with_margin():
    """Every point of pybullet's collision hull of each link (vertices, dense surface samples) lies inside a
    sphere of that link by more than bullet's 1 mm margin."""
    from scipy.spatial import ConvexHull

    model = load_collision_spheres()
    sim = Bullet()
    rng = np.random.default_rng(3)
    index = {"panda_link0": -1, **{p.getJointInfo(sim.robot, j, physicsClientId=sim.cid)[12].decode(): j
                                    for j in range(p.getNumJoints(sim.robot, physicsClientId=sim.cid))}}
    try:
        for li, name in enumerate(model.link_names):
            j = index[name]
            verts = np.asarray(p.getMeshData(sim.robot, j, physicsClientId=sim.cid)[1])
            pos, orn = p.getDynamicsInfo(sim.robot, j, physicsClientId=sim.cid)[3:5]
            verts = verts @ np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3).T + pos  # link frame
            tri = verts[ConvexHull(verts).simplices]
            w = rng.dirichlet(np.ones(3), size=(len(tri), 40))
            pts = np.concatenate([verts, np.einsum("fsk,fkd->fsd", w, tri).reshape(-1, 3)])
            sel = model.link_index == li
            c, r = model.local_centers[sel].numpy(), model.radii[sel].numpy()
            slack = (r - np.linalg.norm(pts[:, None] - c[None], axis=-1)).max(1).min()
            assert slack > 0.001, (name, slack)
    finally:
        sim.close()


def test_self_collision_matches_mpinets_robofin():
    """400 uniform configurations scored by robofin 0.0.4.4's FrankaCollisionSpheres.has_self_collision
    (MπNets' authors' code, fingers 0.025; made once in a venv of its own): the same verdict on every one."""
    from raft_gym.robot.spheres import load_self_collision_spheres, self_collision

    assert not bool(self_collision(robot.NEUTRAL))
    assert not bool(self_collision(robot.NEUTRAL.float()))
    data = np.load(Path(__file__).with_name("data") / "robofin_self_collision.npz")
    qs = torch.as_tensor(data["q"])
    ours = self_collision(qs)
    assert 0.3 < data["self_collision"].mean() < 0.7
    np.testing.assert_array_equal(ours.numpy(), data["self_collision"])
    model = load_self_collision_spheres()
    assert torch.equal(model.self_distance(qs, chunk_size=300) < 0, ours)
    # the pair list skips exactly the same-or-adjacent links (fingers count as the hand)
    group = {n: min(i, 8) for i, n in enumerate(model.link_names)}
    g = torch.tensor([group[model.link_names[k]] for k in model.link_index])
    i, j = model.self_pairs.unbind(1)
    assert ((g[i] - g[j]).abs() > 1).all()
    assert len(i) == int(((g[:, None] - g[None, :]).abs() > 1).sum()) // 2
