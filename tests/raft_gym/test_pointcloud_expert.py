"""The point-cloud OMPL expert: validity follows the observed points, never the scene's primitives (a cloud that
disagrees with the true scene, brute-force distances with scipy), the endpoint relaxation by hand, plans start
exactly at q_start and end exactly at an IK solution of the goal pose (FK vs scipy rotations), determinism, and
bad input."""
import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from raft_gym.data.splits import load_split
from raft_gym.envs import PlanningVectorEnv
from raft_gym.experts.pointcloud_expert import ENDPOINT_SLACK, PointCloudChecker, PointCloudExpert
from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.reconstruct import PointCloudGeometry
from raft_gym.problems import save_problems
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.robot.spheres import load_collision_spheres, load_self_collision_spheres
from raft_gym.scene.pointcloud import LABEL_OBSTACLE, sample_obstacle_points
from raft_gym.scene.primitives import Cuboid

#: bundled mini-split slots: tabletop neutral_start, tabletop neutral_goal, merged_cubby task_oriented
SLOTS = (8, 14, 30)


@pytest.fixture(scope="module")
def observed(tmp_path_factory):
    problems = [load_split("mini")[i] for i in SLOTS]
    path = tmp_path_factory.mktemp("split") / "p.json"
    save_problems(path, problems)
    env = PlanningVectorEnv(len(problems), split=path, verify="spheres")
    obs, _ = env.reset(seed=0)
    env.close()
    return problems, obs


def brute_clearance(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) min over non-base collision spheres of (distance to the nearest point − radius), by scipy cdist."""
    model = load_collision_spheres()
    qt = torch.as_tensor(q, dtype=torch.float64)
    centers = model.centers(qt, include_base=False).numpy()                     # (N, S, 3)
    radii = model.radii_like(qt, include_base=False).numpy()
    d = cdist(centers.reshape(-1, 3), points).min(1).reshape(centers.shape[:2])
    return (d - radii).min(1)


def self_gap(q: np.ndarray) -> np.ndarray:
    return load_self_collision_spheres().self_distance(torch.as_tensor(q, dtype=torch.float64)).numpy()


def random_configs(n: int, seed: int) -> np.ndarray:
    lim = JOINT_LIMITS.numpy()
    return np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], (n, 7))


def test_validity_follows_the_points_not_the_primitives(observed):
    problems, _ = observed
    problem = problems[0]                                      # true scene: a table with objects
    fake = [Cuboid([0.0, 0.5, 0.85], [0.4, 0.4, 0.4])]         # a box in the air where the true scene is empty
    points = sample_obstacle_points(fake, 1024, rng=0)
    checker = PointCloudChecker(PointCloudGeometry(points), threshold=0.005, self_margin=0.0)
    q = random_configs(600, seed=1)
    cloud = brute_clearance(q, points)
    true = config_clearance(torch.as_tensor(q), problem.primitives(torch.float64)).numpy()
    gap = self_gap(q)
    got = checker.valid(q)
    decided = np.abs(cloud - 0.005) > 1e-5                    # away from the threshold's rounding
    np.testing.assert_array_equal(got[decided], ((cloud >= 0.005) & (gap >= 0.0))[decided])
    clean = gap >= 0.0
    hits_truth_only = clean & (true < -0.05) & (cloud > 0.05)
    hits_cloud_only = clean & (cloud < -0.05) & (true > 0.05)
    assert hits_truth_only.sum() >= 5 and hits_cloud_only.sum() >= 5
    assert got[hits_truth_only].all() and not got[hits_cloud_only].any()
    with pytest.raises(ValueError, match="tuple"):             # a PlanningProblem (with primitives) is refused
        PointCloudExpert().solve(problem)


def test_endpoint_relaxation_by_hand(observed):
    _, obs = observed
    points = obs["points"][0]
    cloud_points = points[points[:, 3] == LABEL_OBSTACLE, :3].astype(np.float64)[::4]   # 1024 of the 4096
    checker = PointCloudChecker(PointCloudGeometry(cloud_points), threshold=0.005, endpoint_tolerance=0.02,
                                endpoint_radius=0.3, self_margin=0.0)
    q = random_configs(800, seed=2)
    c, gap = brute_clearance(q, cloud_points), self_gap(q)
    pick = np.flatnonzero((c > -0.01) & (c < 0.0) & (gap >= 0.0))
    assert len(pick)
    e = q[pick[0]]
    assert not checker.valid(e[None])[0] and checker.endpoint_valid(e[None])[0]
    checker.set_endpoints(e[None])
    assert checker.valid(e[None])[0]
    allowance = 0.005 - c[pick[0]] + ENDPOINT_SLACK
    rng = np.random.default_rng(3)
    steps = rng.normal(size=(200, 7))
    steps /= np.linalg.norm(steps, axis=1, keepdims=True)
    around = e + steps * rng.uniform(0, 0.45, (200, 1))        # inside and beyond the 0.3 rad radius
    dist = np.linalg.norm(around - e, axis=1)
    required = 0.005 - allowance * np.clip(1 - dist / 0.3, 0, None)
    cq, gq = brute_clearance(around, cloud_points), self_gap(around)
    decided = np.abs(cq - required) > 1e-5
    expected = (cq >= required) & (gq >= 0.0)
    np.testing.assert_array_equal(checker.valid(around)[decided], expected[decided])
    assert (expected & (cq < 0.005)).any() and (~expected & (gq >= 0.0)).any()   # relaxed ones and rejected ones


def test_plans_start_at_q_start_and_end_at_an_ik_goal(observed):
    problems, obs = observed
    expert = PointCloudExpert(time_limit=1.0)
    solved = 0
    for b in range(len(problems)):
        points, q_start, goal7 = obs["points"][b], obs["q_start"][b], obs["goal_pose"][b]
        result = expert.solve((points, q_start, goal7), seed=5)
        if not result.success:
            assert result.reason and result.trajectory is None
            continue
        solved += 1
        traj = result.trajectory
        assert traj.shape == (50, 7) and traj.dtype == np.float64
        np.testing.assert_array_equal(traj[0], q_start.astype(np.float64))
        np.testing.assert_array_equal(traj[-1], result.q_goal)
        pose = fk(torch.as_tensor(result.q_goal)).numpy()
        assert np.linalg.norm(pose[:3, 3] - goal7[:3]) < 1e-3
        target = Rotation.from_quat(np.r_[goal7[4:], goal7[3]])                     # scipy: x, y, z, w
        assert np.degrees((Rotation.from_matrix(pose[:3, :3]) * target.inv()).magnitude()) < 1.0
        lim = JOINT_LIMITS.numpy()
        assert ((traj >= lim[:, 0]) & (traj <= lim[:, 1])).all()
        cloud = points[points[:, 3] == LABEL_OBSTACLE, :3].astype(np.float64)
        c = brute_clearance(traj, cloud)
        far = np.minimum(np.linalg.norm(traj - traj[0], axis=1), np.linalg.norm(traj - traj[-1], axis=1)) >= 0.3
        assert (c[far] >= 0.005 - 1e-5).all() and (c >= 0.005 - 0.02 - 2 * ENDPOINT_SLACK).all()
        assert (self_gap(traj) >= -1e-6).all()  # MπNets' sphere self check
    assert solved >= 2                                          # open tabletop / merged-cubby problems
    again = expert.solve((obs["points"][0], obs["q_start"][0], obs["goal_pose"][0]), seed=5)
    first = expert.solve((obs["points"][0], obs["q_start"][0], obs["goal_pose"][0]), seed=5)
    if again.success and first.success:
        np.testing.assert_array_equal(again.trajectory, first.trajectory)


def test_bad_input(observed):
    _, obs = observed
    expert = PointCloudExpert()
    p, q, g = obs["points"][0], obs["q_start"][0], obs["goal_pose"][0]
    with pytest.raises(ValueError, match="points"):
        expert.solve((p[:, :2], q, g))
    with pytest.raises(ValueError, match="q_start"):
        expert.solve((p, np.full(7, np.nan), g))
    with pytest.raises(ValueError, match="goal_pose"):
        expert.solve((p, q, np.zeros(7)))
    no_obstacles = p.copy()
    no_obstacles[:, 3] = 0
    with pytest.raises(ValueError, match="no obstacle points"):
        expert.solve((no_obstacles, q, g))
    with pytest.raises(ValueError, match="endpoint_tolerance"):
        PointCloudExpert(endpoint_tolerance=-0.01)
    with pytest.raises(ValueError, match="threshold"):
        PointCloudChecker(PointCloudGeometry(p[:10, :3]), threshold=float("nan"))
    with pytest.raises(ValueError, match="PointCloudGeometry"):
        PointCloudChecker(p[:, :3])
    with pytest.raises(ValueError, match=r"\(N >= 1, 7\)"):
        PointCloudChecker(PointCloudGeometry(p[:10, :3])).valid(np.zeros((3, 6)))
