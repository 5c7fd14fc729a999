"""Robot / gripper surface points: on the URDF's visual meshes, rigid with the link poses, reproducible subsets."""
import math

import numpy as np
import pytest
import torch
import trimesh

from raft_gym import robot
from raft_gym.robot.points import (
    DATA_PATH, GRIPPER_LINK_NAMES, SURFACE_LINK_NAMES, RobotPointSampler, load_surface_points, sample_surface_points,
)

# Independent reading of pybullet_data's panda.urdf: visual mesh file and visual <origin> per link.
ROT_Z_PI = np.diag([-1.0, -1.0, 1.0, 1.0])
VISUALS = {
    "panda_link0": ("collision/link0.obj", np.eye(4)),
    **{f"panda_link{i}": (f"visual/link{i}.obj", np.eye(4)) for i in range(1, 7)},
    "panda_link7": ("collision/link7.obj", np.eye(4)),
    "panda_hand": ("visual/hand.obj", np.eye(4)),
    "panda_leftfinger": ("visual/finger.obj", np.eye(4)),
    "panda_rightfinger": ("visual/finger.obj", ROT_Z_PI),
}


@pytest.fixture(scope="module")
def stored():
    return load_surface_points()


@pytest.fixture(scope="module")
def sampler():
    return RobotPointSampler()


@pytest.fixture(scope="module")
def reference_meshes():
    meshes = {}
    for name, (path, origin) in VISUALS.items():
        mesh = trimesh.load(robot.URDF_PATH.parent / "meshes" / path, force="mesh", process=False)
        meshes[name] = mesh.apply_transform(origin)
    return meshes


def random_configs(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return (lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)).to(dtype)


def test_stored_file_layout(stored):
    assert DATA_PATH.stat().st_size < 300 * 1024
    assert stored["points"].shape == (4096, 3) and stored["points"].dtype == np.float32
    assert stored["gripper_points"].dtype == np.float32
    assert tuple(stored["link_names"]) == SURFACE_LINK_NAMES and "panda_link0" in SURFACE_LINK_NAMES
    counts = np.bincount(stored["link_index"], minlength=len(SURFACE_LINK_NAMES))
    assert np.array_equal(counts, stored["counts"]) and counts.sum() == 4096 and (counts > 0).all()
    # robofin's allotment (spec §5.2), which is ∝ oriented-bounding-box area as ours is: equal to within 2 per link
    robofin = [631, 537, 541, 507, 514, 604, 329, 158, 237, 19, 19]
    assert np.abs(counts - robofin).max() <= 2
    gripper_rows = np.isin(stored["link_index"], [SURFACE_LINK_NAMES.index(n) for n in GRIPPER_LINK_NAMES])
    assert np.array_equal(np.sort(stored["gripper_source"]), np.flatnonzero(gripper_rows))
    assert len(stored["gripper_points"]) == gripper_rows.sum() >= 128
    assert float(stored["finger_opening"]) == robot.FINGER_OPENING


def test_stored_points_are_what_the_seeded_sampler_makes(stored):
    fresh = sample_surface_points(4096, seed=int(stored["seed"]))
    for key in ("points", "link_index", "gripper_points", "gripper_source", "counts"):
        assert np.array_equal(fresh[key], stored[key]), key


def test_points_lie_on_the_visual_meshes_in_link_frames(stored, reference_meshes):
    for i, name in enumerate(SURFACE_LINK_NAMES):
        pts = stored["points"][stored["link_index"] == i].astype(np.float64)
        _, dist, _ = trimesh.proximity.closest_point(reference_meshes[name], pts)
        assert dist.max() < 1e-5, name
        # and they cover the link: spread over most of its bounding box
        extent = reference_meshes[name].bounds[1] - reference_meshes[name].bounds[0]
        assert ((pts.max(0) - pts.min(0)) > 0.6 * extent).all(), name


def test_right_finger_is_the_mirror_of_the_left(sampler, reference_meshes):
    # In the hand frame the fingers are symmetric under a half turn about z: a check of the visual origin and the
    # finger joint axes against the geometry, independent of the table above.
    q = random_configs(3, seed=5)
    posed = sampler.robot_points(q, num_points=None)
    poses = robot.link_poses(q)
    rows = sampler.link_slices["panda_rightfinger"]
    left_mesh = reference_meshes["panda_leftfinger"]
    for b in range(3):
        hand_inv = torch.linalg.inv(poses["panda_hand"][b])
        in_hand = posed[b, rows] @ hand_inv[:3, :3].T + hand_inv[:3, 3]
        mirrored = in_hand * torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64)
        left_inv = torch.linalg.inv(poses["panda_leftfinger"][b]) @ poses["panda_hand"][b]
        in_left = (mirrored @ left_inv[:3, :3].T + left_inv[:3, 3]).numpy()
        _, dist, _ = trimesh.proximity.closest_point(left_mesh, in_left)
        assert dist.max() < 1e-5


def test_posed_points_move_rigidly_with_their_links(sampler, stored):
    q = random_configs(6, seed=1)
    posed = sampler.robot_points(q, num_points=None).numpy()
    assert posed.shape == (6, 4096, 3)
    poses = {k: v.numpy() for k, v in robot.link_poses(q).items()}
    local = stored["points"].astype(np.float64)
    for i, name in enumerate(SURFACE_LINK_NAMES):
        rows = stored["link_index"] == i
        expected = np.einsum("bij,pj->bpi", poses[name][:, :3, :3], local[rows]) + poses[name][:, None, :3, 3]
        assert np.abs(posed[:, rows] - expected).max() < 1e-12, name
    # float32 follows the input dtype
    posed32 = sampler.robot_points(q.float(), num_points=None)
    assert posed32.dtype == torch.float32 and np.abs(posed32.numpy() - posed).max() < 1e-5


def test_gripper_cloud_is_the_hand_at_the_right_gripper_frame(sampler, stored):
    eye = torch.eye(4, dtype=torch.float64)
    at_identity = sampler.gripper_points(eye, num_points=None)
    assert torch.equal(at_identity, torch.from_numpy(stored["gripper_points"]).double())
    # a subset of all points at identity is a subset of the stored rows
    some = sampler.gripper_points(eye.float(), generator=torch.Generator().manual_seed(0))
    matches = (some[:, None, :] == torch.from_numpy(stored["gripper_points"])[None]).all(-1)
    assert some.shape == (128, 3) and (matches.sum(1) == 1).all()
    # the robot's own hand and fingers sit where the gripper cloud put at fk(q) sits (fk is checked vs pybullet)
    q = random_configs(4, seed=2)
    robot_cloud = sampler.robot_points(q, num_points=None)[:, torch.from_numpy(stored["gripper_source"])]
    gripper_cloud = sampler.gripper_points(robot.fk(q), num_points=None)
    assert (robot_cloud - gripper_cloud).abs().max() < 1e-6


def test_gripper_cloud_at_a_target_pose(sampler, stored):
    c, s = math.cos(0.7), math.sin(0.7)
    pose = torch.tensor([[c, -s, 0, 0.4], [s, c, 0, -0.2], [0, 0, 1, 0.5], [0, 0, 0, 1]], dtype=torch.float64)
    local = torch.from_numpy(stored["gripper_points"]).double()
    expected = local @ pose[:3, :3].T + pose[:3, 3]
    out = sampler.gripper_points(pose.expand(3, 4, 4), num_points=None)
    assert out.shape == (3, len(local), 3) and torch.allclose(out, expected.expand(3, -1, -1), atol=1e-12)


def test_random_subsets_are_reproducible_and_distinct(sampler):
    q = random_configs(4, seed=3, dtype=torch.float32)
    pose = robot.fk(q)
    a = sampler.robot_points(q, generator=torch.Generator().manual_seed(7))
    b = sampler.robot_points(q, generator=torch.Generator().manual_seed(7))
    c = sampler.robot_points(q, generator=torch.Generator().manual_seed(8))
    assert a.shape == (4, 2048, 3) and torch.equal(a, b) and not torch.equal(a, c)
    full = sampler.robot_points(q, num_points=None)
    chosen = []
    for k in range(4):
        matches = (a[k][:, None, :] == full[k][None]).all(-1)  # (2048, 4096)
        assert (matches.sum(1) >= 1).all()                     # every point is a stored point, posed
        assert matches.any(0).sum() == 2048                   # without replacement
        chosen.append(set(matches.any(0).nonzero().flatten().tolist()))
    assert chosen[0] != chosen[1]                              # each batch element draws its own subset
    g1 = sampler.gripper_points(pose, generator=torch.Generator().manual_seed(7))
    g2 = sampler.gripper_points(pose, generator=torch.Generator().manual_seed(7))
    assert g1.shape == (4, 128, 3) and torch.equal(g1, g2)
    assert sampler.robot_points(q[0]).shape == (2048, 3)


def test_bad_input_raises(sampler):
    q = torch.zeros(2, 7)
    with pytest.raises(ValueError, match="shape"):
        sampler.robot_points(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="NaN"):
        sampler.robot_points(torch.full((2, 7), float("nan")))
    for bad in (0, 4097, 2.5):
        with pytest.raises(ValueError, match="num_points"):
            sampler.robot_points(q, num_points=bad)
    with pytest.raises(ValueError, match="num_points"):
        sampler.gripper_points(torch.eye(4), num_points=sampler.num_gripper_points + 1)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        sampler.gripper_points(torch.eye(3))
    with pytest.raises(ValueError, match="orthonormal"):
        sampler.gripper_points(torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0])))
    with pytest.raises(ValueError, match="last row"):
        sampler.gripper_points(torch.ones(4, 4))
    with pytest.raises(ValueError, match="NaN"):
        sampler.gripper_points(torch.full((4, 4), float("nan")))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(sampler):
    cuda = RobotPointSampler(device="cuda")
    q = random_configs(3, seed=4)
    assert torch.allclose(cuda.robot_points(q.cuda(), None).cpu(), sampler.robot_points(q, None), atol=1e-10)
    gen = torch.Generator(device="cuda").manual_seed(0)
    assert cuda.robot_points(q.cuda().float(), generator=gen).shape == (3, 2048, 3)
    assert cuda.gripper_points(robot.fk(q.cuda()), generator=torch.Generator().manual_seed(0)).is_cuda
    with pytest.raises(ValueError, match="device"):
        cuda.robot_points(q)
