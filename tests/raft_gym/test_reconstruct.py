"""Point-cloud collision geometry: brute-force and primitive-SDF references, only the given points, densify, errors."""

import numpy as np
import pytest
import torch

from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.reconstruct import (PointCloudGeometry, configuration_clearance, densify_trajectories, endpoint_floor,
                                           trajectory_collision)
from raft_gym.robot import JOINT_LIMITS, NEUTRAL
from raft_gym.scene.pointcloud import surface_points
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives

BACKENDS = ["kdtree", "cdist"]
SCENE = [Cuboid([0.55, 0.0, 0.3], [0.2, 0.4, 0.3], [0.96, 0.0, 0.0, 0.28]),
         Cylinder([0.2, -0.5, 0.4], 0.06, 0.35, [0.9, 0.3, 0.1, 0.0]),
         Cuboid([0.3, 0.45, 0.1], [0.5, 0.02, 0.6])]          # a thin board


def dense_cloud(obstacles, per_obstacle: int, seed: int = 0) -> np.ndarray:
    return surface_points(obstacles, np.full(len(obstacles), per_obstacle), np.random.default_rng(seed))


def true_distance(x: torch.Tensor, obstacles) -> torch.Tensor:
    """Unsigned distance to the union's surface for points outside every obstacle (the primitive SDF)."""
    return torch.tensor([min(o.sdf(p) for o in obstacles) for p in x.numpy()], dtype=x.dtype)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_distance_is_the_brute_force_nearest_point(backend, dtype):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (500, 3))
    x = torch.as_tensor(rng.uniform(-1.5, 1.5, (7, 11, 3)), dtype=dtype)
    geo = PointCloudGeometry(torch.as_tensor(pts, dtype=dtype), backend=backend)
    ref = np.linalg.norm(x.double().numpy()[..., None, :] - pts, axis=-1).min(-1)
    d = geo.distance(x)
    assert d.shape == (7, 11) and d.dtype == dtype
    np.testing.assert_allclose(d.double().numpy(), ref, atol=1e-6 if dtype == torch.float32 else 1e-12)
    bounded = geo.distance(x, max_distance=0.1)
    np.testing.assert_allclose(bounded.double().numpy(), np.minimum(ref, 0.1), atol=1e-6)
    radii = torch.linspace(0.01, 0.1, 11, dtype=dtype)
    c = PointCloudGeometry(pts, margin=0.02, backend=backend).clearance(x, radii, max_clearance=0.05)
    np.testing.assert_allclose(c.double().numpy(), np.minimum(ref - radii.double().numpy() - 0.02, 0.05), atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_capped_clearance_of_far_spheres_is_exactly_the_cap(backend):
    """Far spheres report max_clearance itself (no rounding of bound − r − margin below it: a far sphere with
    cap 0 must not read as touching)."""
    pts = np.random.default_rng(4).uniform(-1, 1, (50, 3))
    far = torch.tensor([[3.0, 3.0, 3.0], [-4.0, 2.0, 1.0]])
    for margin in (0.0, 0.005, 0.01, 0.02, 0.0371):
        geo = PointCloudGeometry(pts, margin=margin, backend=backend)
        for cap in (0.0, 0.013):
            c = geo.clearance(far, torch.tensor([0.0784, 0.02042]), max_clearance=cap)
            assert (c == torch.tensor(cap, dtype=c.dtype)).all()


def test_clearance_against_primitive_sdf_within_point_spacing():
    """Dense surface samples: distance ≥ the true surface distance and ≤ it plus the samples' covering radius."""
    geo = PointCloudGeometry(dense_cloud(SCENE, 6000))
    # covering radius estimate: farthest fresh surface sample from the cloud
    eps = float(geo.distance(torch.as_tensor(dense_cloud(SCENE, 4000, seed=7))).max())
    assert eps < 0.02
    rng = np.random.default_rng(2)
    x = torch.as_tensor(rng.uniform([-0.1, -0.8, -0.3], [0.9, 0.8, 0.9], (3000, 3)))
    ref = true_distance(x, SCENE)
    x, ref = x[ref > 0], ref[ref > 0]
    d = geo.distance(x)
    assert (d >= ref - 1e-9).all()
    assert (d - ref).max() <= eps
    assert (d - ref).mean() < eps / 3


def test_from_observation_reads_only_obstacle_points():
    rng = np.random.default_rng(3)
    obstacle = rng.uniform(-1, 1, (300, 3))
    robot, target = rng.uniform(-1, 1, (200, 3)), rng.uniform(-1, 1, (50, 3))
    obs = np.concatenate([np.c_[robot, np.zeros(200)], np.c_[obstacle, np.ones(300)], np.c_[target, np.full(50, 2)]])
    x = torch.as_tensor(rng.uniform(-1, 1, (400, 3)))
    geo = PointCloudGeometry.from_observation(obs.astype(np.float32))
    ref = PointCloudGeometry(obstacle.astype(np.float32)).distance(x)
    assert geo.num_points == 300
    torch.testing.assert_close(geo.distance(x), ref)
    moved = obs.copy()
    moved[:200, :3] = x[:200].numpy()        # robot / target points exactly at the queries change nothing
    moved[500:, :3] = x[200:250].numpy()
    torch.testing.assert_close(PointCloudGeometry.from_observation(moved).distance(x), ref)


def _sweep(q0: torch.Tensor, joint: int, lo: float, hi: float, num: int) -> torch.Tensor:
    q = q0.repeat(num, 1)
    q[:, joint] = torch.linspace(lo, hi, num, dtype=q0.dtype)
    return q


def test_configuration_clearance_against_the_true_scene():
    """Sphere-model clearance from a dense cloud vs from the primitives on random configurations: never below it
    where free (margin 0), at most the covering radius above; penetrations deeper than 5 mm are all flagged."""
    geo = PointCloudGeometry(dense_cloud(SCENE, 8000))
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    q = lo + (hi - lo) * torch.rand(400, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    true = config_clearance(q, Primitives.from_scene(SCENE, torch.float64))
    est = configuration_clearance(geo, q)
    free, deep = true >= 0, true < -0.005
    assert free.sum() > 100 and deep.sum() > 20
    assert (est[free] >= true[free] - 1e-9).all()
    assert (est[free] - true[free]).max() < 0.01
    assert (est[deep] < 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_trajectory_collision_and_densify(backend):
    """A two-waypoint jump across the thin board is missed at its waypoints and caught with densify."""
    board = [Cuboid([0.3, 0.0, 0.45], [0.01, 1.2, 1.2])]
    geo = PointCloudGeometry(dense_cloud(board, 20000), backend=backend)
    q0 = NEUTRAL.double().clone()
    q0[0] = -1.2
    jump = torch.stack([q0, _sweep(q0, 0, 1.2, 1.2, 1)[0]])[None]     # base yaw −1.2 → 1.2: the arm sweeps the board
    truth = config_clearance(densify_trajectories(jump, 64), Primitives.from_scene(board, torch.float64))
    assert truth[0, 0] > 0 and truth[0, -1] > 0 and truth.min() < 0
    coarse = trajectory_collision(geo, jump)
    fine = trajectory_collision(geo, jump, densify=64)
    assert not coarse.collides[0] and fine.collides[0]
    assert fine.depth[0] == -fine.min_clearance[0] > 0 and coarse.depth[0] == 0
    capped = trajectory_collision(geo, jump, densify=64, max_clearance=0.0)
    torch.testing.assert_close(capped.depth, fine.depth)
    assert capped.min_clearance[0] == fine.min_clearance[0]
    shifted = trajectory_collision(PointCloudGeometry(geo.points, margin=0.01, backend=backend), jump)
    torch.testing.assert_close(shifted.min_clearance, coarse.min_clearance - 0.01)


def test_densify_trajectories_inserts_linear_steps():
    traj = torch.randn(3, 4, 7, dtype=torch.float64)
    dense = densify_trajectories(traj, 5)
    assert dense.shape == (3, 16, 7)
    torch.testing.assert_close(dense[:, ::5], traj, rtol=0, atol=0)
    torch.testing.assert_close(dense[:, 2], traj[:, 0] + 0.4 * (traj[:, 1] - traj[:, 0]))
    assert densify_trajectories(traj, 1) is traj


def test_bad_input_raises():
    pts = np.random.default_rng(0).uniform(-1, 1, (10, 3))
    with pytest.raises(ValueError, match="points"):
        PointCloudGeometry(pts[:, :2])
    with pytest.raises(ValueError, match="P >= 1"):
        PointCloudGeometry(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        PointCloudGeometry(np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="margin"):
        PointCloudGeometry(pts, margin=-0.1)
    with pytest.raises(ValueError, match="backend"):
        PointCloudGeometry(pts, backend="octree")
    with pytest.raises(ValueError, match="labels"):
        PointCloudGeometry.from_observation(np.c_[pts, np.full(10, 3.0)])
    with pytest.raises(ValueError, match="no obstacle points"):
        PointCloudGeometry.from_observation(np.c_[pts, np.zeros(10)])
    geo = PointCloudGeometry(pts)
    with pytest.raises(ValueError, match="max_distance"):
        geo.distance(torch.zeros(2, 3), max_distance=-1.0)
    with pytest.raises(ValueError, match="radii"):
        geo.clearance(torch.zeros(2, 3), torch.zeros(3))
    with pytest.raises(ValueError, match="radii must be >= 0"):
        geo.clearance(torch.zeros(2, 3), -torch.ones(2))
    with pytest.raises(ValueError, match="trajectories"):
        trajectory_collision(geo, torch.zeros(5, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="densify"):
        trajectory_collision(geo, JOINT_LIMITS.mean(1)[None, None].repeat(1, 2, 1), densify=0)
    with pytest.raises(ValueError, match="geometry"):
        configuration_clearance(object(), NEUTRAL[None])



def test_floor_tolerates_the_start_reading_but_not_a_deeper_dip():
    """With a floor = the clearance a trajectory may reach (its endpoints' reading), a path whose minimum is at the
    floor is free; one dipping below it is flagged with depth measured below the floor; floors must be <= 0."""
    board = [Cuboid([0.3, 0.0, 0.45], [0.01, 1.2, 1.2])]
    geo = PointCloudGeometry(dense_cloud(board, 20000))
    q0 = NEUTRAL.double().clone()
    q0[0] = -1.2
    sweep = _sweep(q0, 0, -1.2, 1.2, 41)[None]                       # crosses the board mid-way
    lowest = float(configuration_clearance(geo, sweep[0]).min())
    assert lowest < -0.02                                            # the sweep goes deep into the board
    plain = trajectory_collision(geo, sweep)
    assert plain.collides[0] and float(plain.depth[0]) == pytest.approx(-lowest)
    shallow = trajectory_collision(geo, sweep, floor=torch.tensor([-0.01], dtype=torch.float64))
    assert shallow.collides[0] and float(shallow.depth[0]) == pytest.approx(-0.01 - lowest)
    tolerant = trajectory_collision(geo, sweep, floor=torch.tensor([lowest - 1e-9], dtype=torch.float64))
    assert not tolerant.collides[0] and float(tolerant.depth[0]) == 0
    with pytest.raises(ValueError, match="floor"):
        trajectory_collision(geo, sweep, floor=torch.tensor([0.01], dtype=torch.float64))


@pytest.mark.parametrize("backend", BACKENDS)
def test_endpoint_floor_is_min_of_zero_and_the_endpoints_exact_clearance(backend):
    """endpoint_floor (bounded search, distinct endpoints once) = min(0, unbounded clearance at both ends), bit
    for bit, for candidates that share a start and, in groups, a goal — some endpoints in contact, some free."""
    geo = PointCloudGeometry(dense_cloud(SCENE, 400), backend=backend)
    rng = np.random.default_rng(3)
    lo, hi = JOINT_LIMITS[:, 0].double(), JOINT_LIMITS[:, 1].double()
    goals = lo + (hi - lo) * torch.as_tensor(rng.uniform(0.2, 0.8, (6, 7)))
    traj = (lo + (hi - lo) * torch.as_tensor(rng.uniform(0.2, 0.8, (30, 9, 7)))).float()
    traj[:, 0] = traj[0, 0]
    traj[:, -1] = goals.float().repeat_interleave(5, 0)
    exact = configuration_clearance(geo, traj[:, [0, -1]]).amin(-1)
    assert (exact < 0).any() and (exact > 0).any()
    assert torch.equal(endpoint_floor(geo, traj), exact.clamp(max=0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_local_endpoint_floor_excuses_only_what_is_near_an_endpoint(backend):
    """endpoint_floor with a radius r: (M, H) floors min_e f_e · max(0, 1 − ‖q_t − e‖ / r), f_e = min(0, exact
    clearance at e) — the endpoint's own reading at e, nothing beyond r of both ends; radius None keeps the
    whole-path floor; the bad radii are refused."""
    geo = PointCloudGeometry(dense_cloud(SCENE, 400), backend=backend)
    rng = np.random.default_rng(4)
    lo, hi = JOINT_LIMITS[:, 0].double(), JOINT_LIMITS[:, 1].double()
    traj = (lo + (hi - lo) * torch.as_tensor(rng.uniform(0.2, 0.8, (12, 9, 7)))).float()
    traj[:, 0] = traj[0, 0]
    f = configuration_clearance(geo, traj[:, [0, -1]]).clamp(max=0).double()                     # (M, 2)
    assert (f < 0).any()
    q = traj.double().numpy()
    for r in (0.3, 1.5):
        d = np.linalg.norm(q[:, :, None] - q[:, None, [0, -1]], axis=-1)                         # (M, H, 2)
        hand = (f.numpy()[:, None] * np.clip(1 - d / r, 0, None)).min(-1)
        local = endpoint_floor(geo, traj, r)
        assert local.shape == (12, 9)
        np.testing.assert_allclose(local.double().numpy(), hand, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(local[:, 0].double().numpy(), np.minimum(f[:, 0].numpy(), hand[:, 0]))
    far = np.linalg.norm(q - q[:, :1], axis=-1) > 0.3
    far &= np.linalg.norm(q - q[:, -1:], axis=-1) > 0.3
    assert far.any() and (endpoint_floor(geo, traj, 0.3).numpy()[far] == 0).all()
    assert torch.equal(endpoint_floor(geo, traj, None), f.float().amin(-1))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="radius"):
            endpoint_floor(geo, traj, bad)


def test_per_configuration_floor_flags_a_dip_the_start_reading_would_excuse():
    """A (M, H) floor is compared configuration by configuration: a path free of it except where one
    configuration's floor is 0 is flagged there, with depth = the dip below that floor; the (M,) floor at the
    path's deepest reading excuses the same dip."""
    board = [Cuboid([0.3, 0.0, 0.45], [0.01, 1.2, 1.2])]
    geo = PointCloudGeometry(dense_cloud(board, 20000))
    q0 = NEUTRAL.double().clone()
    q0[0] = -1.2
    sweep = _sweep(q0, 0, -1.2, 1.2, 41)[None]
    c = configuration_clearance(geo, sweep[0])                                                   # (41,)
    floor = c.clamp(max=0)[None].clone()
    free = trajectory_collision(geo, sweep, floor=floor)
    assert not free.collides[0] and float(free.depth[0]) == 0
    deepest = int(c.argmin())
    floor[0, deepest] = 0.0
    dip = trajectory_collision(geo, sweep, floor=floor)
    assert dip.collides[0] and float(dip.depth[0]) == pytest.approx(-float(c[deepest]))
    assert not trajectory_collision(geo, sweep, floor=c.min().reshape(1) - 1e-9).collides[0]
    with pytest.raises(ValueError, match="floor"):
        trajectory_collision(geo, sweep, floor=torch.zeros(1, 40))
