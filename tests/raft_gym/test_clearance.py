"""Robot clearance d_min: brute-force reference, pybullet sign and bound, chunking, validation."""

import numpy as np
import pybullet as p
import pytest
import torch

from raft_gym import robot
from raft_gym.geometry.clearance import config_clearance, min_clearance, scene_collision
from raft_gym.geometry.sdf import prepare_scene
from raft_gym.robot.spheres import load_collision_spheres
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def random_configs(shape, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return lo + (hi - lo) * torch.rand(*shape, 7, generator=g, dtype=torch.float64)


def random_scene(rng: np.random.Generator, n_cub: int = 3, n_cyl: int = 2) -> list:
    obs = [Cuboid(rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 1.0]), rng.uniform(0.03, 0.3, 3), rng.normal(size=4))
           for _ in range(n_cub)]
    obs += [Cylinder(rng.uniform([-0.6, -0.6, 0.0], [0.6, 0.6, 1.0]), rng.uniform(0.02, 0.1), rng.uniform(0.05, 0.4),
                     rng.normal(size=4)) for _ in range(n_cyl)]
    return obs


def brute_force_dmin(traj: torch.Tensor, obstacles: list) -> float:
    """min over waypoints, non-base spheres and obstacles of (numpy SDF of the centre − radius)."""
    model = load_collision_spheres()
    keep = ~model.is_base
    best = np.inf
    for q in traj:
        centres = model.centers(q)[keep].numpy()
        for c, r in zip(centres, model.radii[keep].numpy()):
            for o in obstacles:
                best = min(best, o.sdf(c) - r)
    return best


def test_min_clearance_matches_brute_force_loop():
    rng = np.random.default_rng(0)
    scenes = [random_scene(rng) for _ in range(3)]
    traj = random_configs((3, 6), seed=0)
    prims = Primitives.stack([Primitives.from_scene(s, dtype=torch.float64) for s in scenes])
    got = min_clearance(traj, prims)
    want = torch.tensor([brute_force_dmin(traj[b], scenes[b]) for b in range(3)], dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-9)
    # One shared scene for all trajectories.
    shared = min_clearance(traj, Primitives.from_scene(scenes[0], dtype=torch.float64))
    want0 = torch.tensor([brute_force_dmin(traj[b], scenes[0]) for b in range(3)], dtype=torch.float64)
    torch.testing.assert_close(shared, want0, rtol=0, atol=1e-9)
    # Per configuration: the min over waypoints of config_clearance is d_min.
    torch.testing.assert_close(config_clearance(traj, prims).amin(-1), got)


@pytest.mark.parametrize("device", DEVICES)
def test_chunking_and_dtypes_agree(device):
    rng = np.random.default_rng(1)
    prims = Primitives.stack([Primitives.from_scene(random_scene(rng), dtype=torch.float64) for _ in range(5)])
    prims = prims.to(device)
    traj = random_configs((5, 7), seed=1).to(device)
    full = min_clearance(traj, prims)
    for chunk in (1, 3, 7, 8, 1000):
        assert torch.equal(min_clearance(traj, prims, chunk_size=chunk), full)
    shared = prims[2]
    ref = config_clearance(traj, shared)
    for chunk in (1, 5, 13, 4096):
        assert torch.equal(config_clearance(traj, shared, chunk_size=chunk), ref)
    assert torch.equal(config_clearance(traj, prepare_scene(shared)), ref)
    f32 = min_clearance(traj.float(), prims.to(dtype=torch.float32))
    assert f32.dtype == torch.float32 and f32.device == traj.device
    torch.testing.assert_close(f32.double(), full, rtol=0, atol=2e-5)
    assert torch.equal(scene_collision(traj, shared), ref < 0)


class BulletScene:
    def __init__(self):
        self.cid = p.connect(p.DIRECT)
        self.robot = p.loadURDF(str(robot.URDF_PATH), useFixedBase=True, physicsClientId=self.cid)
        for j in (9, 10):
            p.resetJointState(self.robot, j, robot.FINGER_OPENING, physicsClientId=self.cid)

    def add(self, obstacle) -> int:
        xyzw = [*obstacle.quat[1:], obstacle.quat[0]]
        if isinstance(obstacle, Cuboid):
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(obstacle.dims / 2).tolist(),
                                           physicsClientId=self.cid)
        else:
            shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=obstacle.radius, height=obstacle.height,
                                           physicsClientId=self.cid)
        return p.createMultiBody(0, shape, basePosition=obstacle.center.tolist(), baseOrientation=xyzw,
                                 physicsClientId=self.cid)

    def distance(self, q, body, max_distance: float = 1.0) -> float:
        """Signed distance (bullet, margin included) between the non-base links and ``body``; penetration < 0."""
        for j in range(7):
            p.resetJointState(self.robot, j, float(q[j]), physicsClientId=self.cid)
        pts = p.getClosestPoints(self.robot, body, max_distance, physicsClientId=self.cid)
        return min((c[8] for c in pts if c[3] != -1), default=np.inf)

    def close(self):
        p.disconnect(self.cid)


def test_sign_agrees_with_pybullet_and_bounds_its_distance():
    sim = BulletScene()
    try:
        q = robot.NEUTRAL.clone()
        far = Cuboid([0.0, 0.9, 0.3], [0.2, 0.2, 0.2])
        through = robot.link_poses(q)["panda_link5"][:3, 3].numpy()  # a thin box through the forearm
        forearm = Cuboid(through + [0.0, 0.0, -0.1], [0.4, 0.02, 0.02])
        for obstacle, sign in ((far, 1), (forearm, -1)):
            body = sim.add(obstacle)
            bullet = sim.distance(q, body)
            ours = float(min_clearance(q[None, None], Primitives.from_scene([obstacle], dtype=torch.float64)))
            assert np.sign(bullet) == np.sign(ours) == sign, (obstacle, bullet, ours)
            p.removeBody(body, physicsClientId=sim.cid)
        # Conservative spheres: their clearance never exceeds bullet's distance (checked where bullet > 0).
        rng = np.random.default_rng(2)
        qs = random_configs((30,), seed=2)
        worst = np.inf
        for i in range(30):
            obstacle = random_scene(rng, 1, 0)[0] if i % 2 else random_scene(rng, 0, 1)[0]
            body = sim.add(obstacle)
            bullet = sim.distance(qs[i], body)
            ours = float(config_clearance(qs[i], Primitives.from_scene([obstacle], dtype=torch.float64)))
            if bullet > 0:
                worst = min(worst, bullet - ours)
            else:
                assert ours < 0
            p.removeBody(body, physicsClientId=sim.cid)
        assert worst >= -1e-6, worst
    finally:
        sim.close()


def test_empty_scene_is_infinitely_clear():
    empty = Primitives.from_scene([], dtype=torch.float64, num_cuboids=2, num_cylinders=1)
    assert torch.isinf(min_clearance(random_configs((2, 3), seed=3), empty)).all()


def test_bad_input_raises():
    prims = Primitives.from_scene([Cuboid([0.5, 0, 0.3], [0.1, 0.1, 0.1])], dtype=torch.float64)
    traj = random_configs((2, 4), seed=4)
    with pytest.raises(ValueError, match=r"\(B, H, 7\)"):
        min_clearance(traj[0], prims)
    with pytest.raises(ValueError, match="shape"):
        min_clearance(traj[..., :6], prims)
    bad = traj.clone()
    bad[1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        min_clearance(bad, prims)
    with pytest.raises(ValueError, match="scenes"):
        min_clearance(traj, Primitives.stack([prims, prims, prims]))
    with pytest.raises(ValueError, match="chunk_size"):
        config_clearance(traj, prims, chunk_size=0)
    with pytest.raises(ValueError, match="Primitives"):
        config_clearance(traj, [Cuboid([0, 0, 0], [1, 1, 1])])
