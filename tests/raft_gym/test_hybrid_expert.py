"""The hybrid expert: the floating-gripper sphere model against the arm's spheres, the SE(3) plan (300 waypoints,
exact ends, clear, seeded), accepted trajectories pass pybullet at a finer resolution and the spec's rules,
failures are reported with a reason, bad input raises."""
import numpy as np
import pytest
import torch

from raft_gym.experts import HybridExpert, gripper_spheres
from raft_gym.experts.hybrid_expert import GripperChecker
from raft_gym.problems import sample_problem
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, VELOCITY_LIMITS, fk
from raft_gym.robot.spheres import load_collision_spheres
from raft_gym.scene.primitives import Cuboid
from raft_gym.sim.verifier import BulletVerifier

# problems that the default hybrid expert solves (measured), one tabletop and one merged cubby
SOLVED = [("tabletop", "task_oriented", 2), ("merged_cubby", "task_oriented", 0)]


@pytest.fixture(scope="module")
def expert():
    ex = HybridExpert(time_limit=5.0)
    yield ex
    ex.close()


@pytest.fixture(scope="module")
def solved(expert):
    problems = [sample_problem(*key) for key in SOLVED]
    return problems, expert.solve_batch(problems, seeds=[0, 0])


def test_gripper_spheres_ride_on_the_right_gripper_frame():
    """At any configuration, the arm's hand / finger spheres are the gripper spheres posed by FK(q)."""
    model = load_collision_spheres()
    names = [model.link_names[i] for i in model.link_index.tolist()]
    hand = torch.tensor([n in ("panda_hand", "panda_leftfinger", "panda_rightfinger") for n in names])
    g = gripper_spheres()
    assert g.shape == (int(hand.sum()), 4)
    q = NEUTRAL + torch.randn(3, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.5
    arm = model.centers(q)[:, hand]
    pose = fk(q)
    posed = g[:, :3] @ pose[:, :3, :3].transpose(-1, -2) + pose[:, None, :3, 3]
    torch.testing.assert_close(posed, arm, atol=1e-12, rtol=0)
    torch.testing.assert_close(g[:, 3], model.radii[hand])


def test_task_space_plan(expert):
    wall = Cuboid([0.5, 0.0, 0.4], [0.05, 0.6, 0.8])
    start, goal = np.eye(4), np.eye(4)
    start[:3, :3] = goal[:3, :3] = np.diag([1.0, -1.0, -1.0])  # pointing down
    start[:3, 3], goal[:3, 3] = [0.3, -0.1, 0.4], [0.7, 0.1, 0.4]
    poses, status = expert.plan_task_space([wall], start, goal, seed=3)
    assert poses is not None and poses.shape == (300, 4, 4), status
    np.testing.assert_array_equal(poses[0], start)
    np.testing.assert_array_equal(poses[-1], goal)
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (300, 1, 1)),
                               atol=1e-9)
    clear = GripperChecker([wall]).clearance(poses[:, :3, 3], poses[:, :3, :3])
    assert (clear >= expert.margin - 1e-6 - 1e-9).all()  # waypoints; the straight line would cross the wall
    few = HybridExpert(num_task_waypoints=4)  # fewer than the smoothed path's states: resampled, not kept
    short, _ = few.plan_task_space([wall], start, goal, seed=3)
    assert short.shape == (4, 4, 4)
    np.testing.assert_array_equal(short[[0, -1]], poses[[0, -1]])
    few.close()
    again, _ = expert.plan_task_space([wall], start, goal, seed=3)
    np.testing.assert_array_equal(poses, again)
    near = goal.copy()
    near[0, 3] = 0.5 + 0.025 + 0.01  # the fingers touch the wall's face: the threshold drops to the goal's clearance
    stats = {}
    expert.plan_task_space([wall], start, near, seed=3, stats=stats)
    depth = float(GripperChecker([wall]).clearance(near[None, :3, 3], near[None, :3, :3])[0])
    assert depth < 0 and stats["task_threshold"] == pytest.approx(depth - 1e-6, abs=1e-12)


def test_accepted_trajectories_pass_pybullet_and_the_rules(solved, expert):
    problems, results = solved
    lim = JOINT_LIMITS.numpy()
    for problem, result in zip(problems, results):
        assert result.success and result.reason is None, result.reason
        traj = result.trajectory
        assert traj.shape == (50, 7) and result.times.shape == (50,)
        np.testing.assert_array_equal(traj[0], problem.q_start)
        assert ((traj >= lim[:, 0]) & (traj <= lim[:, 1])).all()
        assert np.abs(np.diff(traj, 3, axis=0)).max() <= 0.15  # MAX_JERK
        dt = result.times[1]
        assert (np.abs(np.diff(traj, axis=0)) / dt <= VELOCITY_LIMITS.numpy() * (1 + 1e-9)).all()
        end = fk(torch.as_tensor(traj[-1])).numpy()
        np.testing.assert_allclose(result.reached_pose, end, atol=1e-12)
        assert np.linalg.norm(end[:3, 3] - problem.goal_pose[:3, 3]) <= 0.05  # no "miss"
        assert result.task_path.shape == (300, 4, 4)
        np.testing.assert_allclose(result.task_path[-1], problem.goal_pose)
        with BulletVerifier(problem.obstacles) as verifier:
            check = verifier.check_trajectory(traj, resolution=0.0025)
            assert not check.physical_violation
            info = verifier.evaluate(traj, result.reached_pose)  # hindsight goal: the reached pose
            assert info["success"]


def test_deterministic(solved, expert):
    problems, results = solved
    again = expert.solve(problems[0], seed=0)
    np.testing.assert_array_equal(again.trajectory, results[0].trajectory)


def test_failures_are_reported(expert):
    wall = Cuboid([0.5, 0.0, 0.4], [0.6, 0.6, 0.6])
    goal = fk(NEUTRAL).numpy()
    goal[:3, 3] = [0.5, 0.0, 0.4]  # deep inside the box, while the start is clear of it
    q0 = NEUTRAL.numpy().copy()
    q0[0] = 1.5
    result = HybridExpert(time_limit=0.3).solve(([wall], q0, goal), seed=1)
    # the task-space threshold follows the goal's own clearance (min(margin, ends) − 1 µm), so within OMPL's
    # wall-clock limit a plan into the box may or may not be found (found under load in one CI run): then the
    # controller cannot follow it — either way the failure and its reason are reported
    assert not result.success and result.trajectory is None
    assert "task-space plan" in result.reason or result.reason.startswith("miss:")
    out = q0.copy()
    out[3] = 0.5  # beyond joint 4's upper limit
    assert "joint limits" in expert.solve(([], out, goal)).reason


def test_bad_input(expert):
    with pytest.raises(ValueError, match="query"):
        expert.solve("nope")
    with pytest.raises(ValueError, match="goal_pose"):
        expert.solve(([], NEUTRAL.numpy(), np.zeros((4, 4))))
    with pytest.raises(ValueError, match="q_start"):
        expert.solve(([], np.zeros(6), np.eye(4)))
    with pytest.raises(ValueError, match="planner"):
        HybridExpert(planner="aitstar")
    with pytest.raises(ValueError, match="bounds"):
        HybridExpert(bounds=((0, 1), (0, 1)))
    with pytest.raises(ValueError, match="seeds"):
        expert.solve_batch([([], NEUTRAL.numpy(), fk(NEUTRAL).numpy())], seeds=[0, 1])
