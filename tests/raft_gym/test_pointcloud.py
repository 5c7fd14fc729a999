"""Obstacle surface sampling (spec §5.2) and the labelled observation layout (spec §5.1)."""
import numpy as np
import pytest
import torch

from raft_gym.geometry.sdf import cuboid_sdf, cylinder_sdf
from raft_gym.robot import NEUTRAL, RobotPointSampler, fk
from raft_gym.scene import Cuboid, Cylinder, Primitives, generate_scene
from raft_gym.scene.pointcloud import (
    obstacle_point_counts, observation_points, observation_points_batch, sample_obstacle_points,
    sample_obstacle_points_batch, surface_points,
)
from raft_gym.scene.camera import CameraConfig

TILTED = [Cuboid([0.5, 0.1, 0.3], [0.1, 0.25, 0.4], [0.8, 0.3, -0.2, 0.5]),
          Cylinder([0.4, -0.3, 0.2], 0.07, 0.3, [0.6, 0.5, 0.3, 0.1])]
Q_START = torch.tensor([0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5], dtype=torch.float64)


def _per_primitive_sdf(points, obstacles) -> torch.Tensor:
    """(P, K) signed distance of each point to each non-zero-volume obstacle (float64)."""
    prims = Primitives.from_scene(obstacles, dtype=torch.float64)
    pts = torch.as_tensor(np.asarray(points, dtype=np.float64))
    d = torch.cat([cuboid_sdf(pts, prims.cuboid_centers, prims.cuboid_dims, prims.cuboid_quats),
                   cylinder_sdf(pts, prims.cylinder_centers, prims.cylinder_radii, prims.cylinder_heights,
                                prims.cylinder_quats)], -1)
    return d[:, torch.cat([prims.cuboid_mask, prims.cylinder_mask])]


@pytest.mark.parametrize("scene_type", ["tabletop", "cubby", "merged_cubby", "dresser"])
def test_points_lie_on_surfaces(scene_type):
    scene = generate_scene(scene_type, 0)
    pts = sample_obstacle_points(scene.obstacles, 4096, rng=0)
    assert pts.shape == (4096, 3) and pts.dtype == np.float64
    assert _per_primitive_sdf(pts, scene.obstacles).abs().min(1).values.max() < 1e-6
    assert len(np.unique(pts, axis=0)) == 4096


def test_pool_counts_and_surfaces():
    kept, counts = obstacle_point_counts(TILTED, 4096)
    assert [id(o) for o in kept] == [id(o) for o in TILTED] and (counts >= 500).all()
    pool = surface_points(TILTED, counts, rng=1)
    assert pool.shape == (counts.sum(), 3)
    d = _per_primitive_sdf(pool, TILTED).abs()
    owner = np.repeat([0, 1], counts)
    assert d[torch.arange(len(pool)), owner].max() < 1e-6        # grouped by obstacle, in order


def test_area_proportional_allotment():
    small, big = Cuboid([0.0, 0.0, 0.0], [0.1, 0.1, 0.1]), Cuboid([1.0, 0.0, 0.0], [0.2, 0.2, 0.2])  # 4× area
    _, counts = obstacle_point_counts([small, big], 4096)
    # hand-worked: shares 0.2 / 0.8 → ⌊819.2⌋ + 500, ⌊3276.8⌋ + 500; the area part is exactly 4×
    np.testing.assert_array_equal(counts, [1319, 3776])
    # final subsample: obstacle i keeps N·nᵢ/Σn points on average (hypergeometric, sd ≈ 12 here)
    n_big = [(sample_obstacle_points([small, big], 4096, rng=s)[:, 0] > 0.5).sum() for s in range(5)]
    expected = 4096 * 3776 / 5095
    assert abs(np.mean(n_big) - expected) < 4 * 12.4 / np.sqrt(5)


def test_face_and_cap_distributions():
    box = Cuboid([0.0, 0.0, 0.0], [0.1, 0.2, 0.4])
    pts = surface_points([box], np.array([30_000]), rng=3)
    half = box.dims / 2
    on_face = np.isclose(np.abs(pts), half, atol=1e-12)          # which axis each point sits on
    assert (on_face.sum(1) >= 1).all()
    face_area = np.array([0.2 * 0.4, 0.1 * 0.4, 0.1 * 0.2])
    frac = on_face.mean(0)
    assert np.all(np.abs(frac - face_area / face_area.sum()) < 4 * np.sqrt(0.25 / len(pts)))
    x_face = pts[on_face[:, 0]]                                   # uniform on the ±x faces
    assert abs((x_face[:, 0] > 0).mean() - 0.5) < 0.02
    np.testing.assert_allclose(x_face[:, 1:].var(0), (box.dims[1:] ** 2) / 12, rtol=0.05)

    cyl = Cylinder([0.0, 0.0, 0.0], 0.1, 0.3)
    pts = surface_points([cyl], np.array([30_000]), rng=4)
    rho, z = np.linalg.norm(pts[:, :2], axis=1), pts[:, 2]
    cap = np.isclose(np.abs(z), 0.15, atol=1e-12) & (rho < 0.1 - 1e-9)
    assert abs(cap.mean() - 0.1 / 0.4) < 0.01                     # caps: 2πr² / (2πrh + 2πr²) = r/(h + r)
    assert np.allclose(rho[~cap], 0.1) and abs(z[~cap].var() - 0.3 ** 2 / 12) < 3e-4
    # upstream cap radius ~ U[0, r] (denser near the axis): mean r/2, not the area-uniform 2r/3
    assert abs(rho[cap].mean() - 0.05) < 0.002


def test_zero_volume_primitives_get_no_points():
    board = Cuboid([0.0, 0.0, 0.5], [0.5, 0.5, 0.0])
    box = Cuboid([1.0, 0.0, 0.0], [0.2, 0.2, 0.2])
    kept, counts = obstacle_point_counts([board, box, Cylinder([2.0, 0, 0], 0.1, 0.0)], 4096)
    assert len(kept) == 1 and kept[0] is box and counts.tolist() == [4096 + 500]
    pts = sample_obstacle_points([board, box], 4096, rng=0)
    assert (np.abs(pts[:, 0] - 1.0) <= 0.1 + 1e-12).all()        # all on the box, none on the board
    merged = generate_scene("merged_cubby", 0)
    boards = [o for o in merged.obstacles if o.is_zero_volume]
    assert boards
    pts = sample_obstacle_points(merged.obstacles, 4096, rng=0)
    others = [o for o in merged.obstacles if not o.is_zero_volume]
    assert _per_primitive_sdf(pts, others).abs().min(1).values.max() < 1e-6
    with pytest.raises(ValueError, match="non-zero volume"):
        sample_obstacle_points([board], 4096, rng=0)
    with pytest.raises(ValueError, match="zero-volume"):
        surface_points([board], np.array([10]), rng=0)


def test_reproducible():
    scene = generate_scene("dresser", 1)
    a = sample_obstacle_points(scene.obstacles, 4096, rng=7)
    np.testing.assert_array_equal(a, sample_obstacle_points(scene.obstacles, 4096, rng=np.random.default_rng(7)))
    assert not np.array_equal(a, sample_obstacle_points(scene.obstacles, 4096, rng=8))
    o1 = observation_points(scene.obstacles, Q_START, fk(Q_START), target_points=True, rng=3)
    np.testing.assert_array_equal(o1, observation_points(scene.obstacles, Q_START, fk(Q_START),
                                                         target_points=True, rng=3))


def test_observation_layout():
    scene = generate_scene("tabletop", 2)
    goal = fk(NEUTRAL.double())
    obs = observation_points(scene.obstacles, Q_START, rng=0)
    assert obs.shape == (6144, 4) and obs.dtype == np.float32
    full = observation_points(scene.obstacles, Q_START, goal, target_points=True, rng=0)
    assert full.shape == (6272, 4)
    np.testing.assert_array_equal(full[:, 3], np.repeat([0.0, 1.0, 2.0], [2048, 4096, 128]))
    sampler = RobotPointSampler()
    robot_all = sampler.robot_points(Q_START, None)
    d_robot = torch.cdist(torch.as_tensor(full[:2048, :3], dtype=torch.float64), robot_all).min(1).values
    assert d_robot.max() < 1e-6 and len(np.unique(full[:2048, :3], axis=0)) == 2048
    gripper_all = sampler.gripper_points(goal, None)
    d_target = torch.cdist(torch.as_tensor(full[-128:, :3], dtype=torch.float64), gripper_all).min(1).values
    assert d_target.max() < 1e-6
    assert _per_primitive_sdf(full[2048:6144, :3], scene.obstacles).abs().min(1).values.max() < 1e-6
    # (7,) goal = xyz + wxyz gives the same cloud as the matrix
    m = goal.numpy()
    w = np.sqrt(1 + np.trace(m[:3, :3])) / 2
    quat = [w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)]
    seven = observation_points(scene.obstacles, Q_START, np.r_[m[:3, 3], quat], target_points=True, rng=0)
    np.testing.assert_allclose(seven, full, atol=1e-6)


def test_observation_partial_view():
    box = Cuboid([0.6, 0.5, 0.2], [0.2, 0.2, 0.4])
    small = CameraConfig.mpinets("tabletop", width=160, height=120, fx=154.1, fy=154.05, cx=77.6, cy=77.6)
    obs = observation_points([box], NEUTRAL, num_obstacle=2000, rng=0, partial_view=small)
    assert obs.shape == (2048 + 2000, 4)
    obstacle = obs[2048:, :3]
    assert _per_primitive_sdf(obstacle, [box]).abs().max() < 0.01
    assert len(np.unique(obstacle, axis=0)) < 2000               # the camera saw fewer: drawn with replacement
    many = observation_points([box], NEUTRAL, num_obstacle=50, rng=0, partial_view=small)
    assert len(np.unique(many[2048:, :3], axis=0)) == 50         # enough seen: without replacement
    away = CameraConfig(position=(0.0, 0.0, 5.0), target=(0.0, 0.0, 9.0), up=(1.0, 0.0, 0.0), width=32, height=24,
                        fx=30.0, fy=30.0, cx=16.0, cy=12.0)
    with pytest.raises(ValueError, match="sees no obstacle"):
        observation_points([box], NEUTRAL, rng=0, partial_view=away)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_sampler(dtype):
    scenes = [generate_scene("merged_cubby", 0).obstacles, TILTED, generate_scene("tabletop", 3).obstacles]
    prims = Primitives.stack([Primitives.from_scene(s) for s in scenes]).to(dtype=dtype)
    gen = torch.Generator().manual_seed(0)
    pts = sample_obstacle_points_batch(prims, 1024, gen)
    assert pts.shape == (3, 1024, 3) and pts.dtype == dtype
    tol = 1e-6 if dtype == torch.float64 else 1e-5
    for obstacles, cloud in zip(scenes, pts):
        assert _per_primitive_sdf(cloud.double(), obstacles).abs().min(1).values.max() < tol
    again = sample_obstacle_points_batch(prims, 1024, torch.Generator().manual_seed(0))
    torch.testing.assert_close(pts, again, rtol=0, atol=0)
    # same allotment rule as the numpy sampler: expected share of the big box over repeated draws
    two = Primitives.from_scene([Cuboid([0.0, 0.0, 0.0], [0.1, 0.1, 0.1]), Cuboid([1.0, 0, 0], [0.2, 0.2, 0.2])])
    big = (sample_obstacle_points_batch(Primitives.stack([two] * 5), 4096, gen)[..., 0] > 0.5).sum(-1)
    assert abs(big.double().mean().item() - 4096 * 3776 / 5095) < 4 * 12.4 / np.sqrt(5)
    single = sample_obstacle_points_batch(two.to(dtype=dtype), 64, gen)
    assert single.shape == (64, 3)


def test_batched_observation():
    scenes = [generate_scene("cubby", 1).obstacles, TILTED]
    prims = Primitives.stack([Primitives.from_scene(s) for s in scenes])
    q = torch.stack([Q_START, NEUTRAL.double()]).float()
    obs = observation_points_batch(prims, q, fk(q), target_points=True, generator=torch.Generator().manual_seed(1))
    assert obs.shape == (2, 6272, 4) and obs.dtype == torch.float32
    torch.testing.assert_close(obs[..., 3], torch.tensor([0.0, 1.0, 2.0]).repeat_interleave(
        torch.tensor([2048, 4096, 128])).expand(2, -1))
    robot_all = RobotPointSampler().robot_points(q, None)
    assert torch.cdist(obs[:, :2048, :3].double(), robot_all.double()).min(-1).values.max() < 1e-5


def test_bad_input():
    with pytest.raises(ValueError, match="num_points"):
        sample_obstacle_points(TILTED, 0)
    with pytest.raises(ValueError, match="Cuboid or Cylinder"):
        sample_obstacle_points([TILTED[0], "box"], 10)
    with pytest.raises(ValueError, match="counts"):
        surface_points(TILTED, np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="q_start"):
        observation_points(TILTED, torch.zeros(6), rng=0)
    with pytest.raises(ValueError, match="goal_pose"):
        observation_points(TILTED, Q_START, target_points=True, rng=0)
    with pytest.raises(ValueError, match="goal_pose"):
        observation_points(TILTED, Q_START, np.eye(3), target_points=True, rng=0)
    with pytest.raises(ValueError, match="prims"):
        sample_obstacle_points_batch(TILTED, 10)
