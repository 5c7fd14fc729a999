"""The global expert: verified, limit-respecting 50-step trajectories on sampled problems of every family,
failures reported (never returned as successes), determinism, every planner, and the batched checker."""
import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from raft_gym.data.compact import rebuild_global_path
from raft_gym.experts import ConfigChecker, GlobalExpert
from raft_gym.experts.config_checker import SceneAndSelfSpheres
from raft_gym.experts.global_expert import BatchedMotionValidator, ExpertResult
from raft_gym.experts.ompl_tools import ompl_modules
from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.sdf import prepare_scene
from raft_gym.problems import sample_problem
from raft_gym.robot import ACCELERATION_LIMITS, JOINT_LIMITS, VELOCITY_LIMITS, fk
from raft_gym.robot.spheres import load_self_collision_spheres
from raft_gym.scene.primitives import Cuboid
from raft_gym.sim.verifier import BulletVerifier


def self_collision_distance(q):
    return load_self_collision_spheres().self_distance(q)


# (scene type, problem type, seed): problems that the default expert solves in well under a second
FAMILY_PROBLEMS = [("tabletop", "task_oriented", 1), ("tabletop", "neutral_goal", 0), ("cubby", "neutral_goal", 0),
                   ("cubby", "neutral_start", 1), ("merged_cubby", "task_oriented", 3),
                   ("merged_cubby", "neutral_goal", 1), ("dresser", "neutral_start", 1), ("dresser", "neutral_goal", 1)]
VERIFY_RESOLUTION = 0.0025  # finer than the expert's 0.05 (coarse) / 0.01 (band) / 0.005 (its own verification)


@pytest.fixture(scope="module")
def expert():
    ex = GlobalExpert("rrtconnect", time_limit=5.0)
    yield ex
    ex.close()


@pytest.fixture(scope="module")
def problems():
    return {key: sample_problem(*key) for key in FAMILY_PROBLEMS + [("cubby", "task_oriented", 0)]}


def assert_valid_demo(result, problem, q_goal=None):
    q_goal = problem.q_goal if q_goal is None else q_goal
    traj, times = result.trajectory, result.times
    assert result.success and result.reason is None
    assert traj.shape == (50, 7) and traj.dtype == np.float64 and times.shape == (50,)
    np.testing.assert_array_equal(traj[0], problem.q_start)
    np.testing.assert_array_equal(traj[-1], q_goal)
    assert times[0] == 0 and result.duration == times[-1] > 0
    np.testing.assert_allclose(np.diff(times), times[-1] / 49, rtol=1e-9)
    lim = JOINT_LIMITS.numpy()
    assert ((traj >= lim[:, 0]) & (traj <= lim[:, 1])).all()
    dt = times[1]
    # finite differences of samples of q(t) are bounded by max |q̇|, max |q̈| (mean value theorem)
    assert (np.abs(np.diff(traj, axis=0)) / dt <= VELOCITY_LIMITS.numpy() * (1 + 1e-9)).all()
    assert (np.abs(np.diff(traj, 2, axis=0)) / dt**2 <= ACCELERATION_LIMITS.numpy() * (1 + 1e-9)).all()
    with BulletVerifier(problem.obstacles) as verifier:
        check = verifier.check_trajectory(traj, resolution=VERIFY_RESOLUTION)
    assert not check.physical_violation, (check.in_collision, check.in_self_collision, check.max_collision_depth)


@pytest.mark.parametrize("key", FAMILY_PROBLEMS, ids=lambda k: f"{k[0]}-{k[1]}-{k[2]}")
def test_expert_demo_per_family(expert, problems, key):
    problem = problems[key]
    result = expert.plan(problem)
    assert result is not None, expert.last_result.reason
    assert_valid_demo(result, problem)
    assert result.planner == "rrtconnect" and result.planning_time > 0
    np.testing.assert_array_equal(result.raw_path[[0, -1]], [problem.q_start, problem.q_goal])
    np.testing.assert_array_equal(result.path[[0, -1]], [problem.q_start, problem.q_goal])
    # what compact shards store instead of the 50 waypoints rebuilds them bit for bit
    assert result.max_deviation in (0.1, 0.025, 0.0)
    assert rebuild_global_path(result.path, result.max_deviation).tobytes() == result.trajectory.tobytes()
    assert result.stats["plan_motions"] >= 1 and result.timings["total"] >= result.planning_time


def test_goal_inside_obstacle_is_reported(expert, problems):
    problem = problems[("cubby", "neutral_goal", 0)]
    hand = fk(torch.as_tensor(problem.q_goal), frame="panda_hand")[:3, 3].numpy()
    blocked = dataclasses.replace(problem, obstacles=problem.obstacles + [Cuboid(hand, [0.05, 0.05, 0.05])])
    with BulletVerifier(blocked.obstacles) as verifier:  # MπNets' spheres leave every self check to bullet
        assert ConfigChecker(blocked.obstacles, verifier=verifier).valid(problem.q_start[None])[0]
    assert expert.plan(blocked) is None
    assert expert.last_result.success is False and expert.last_result.reason == "q_goal is in collision"
    assert expert.last_result.trajectory is None


def test_impossible_time_limit_is_reported(problems):
    with GlobalExpert(time_limit=1e-6) as ex:
        assert ex.plan(problems[("cubby", "task_oriented", 0)]) is None
        assert ex.last_result.reason.startswith("no exact solution within 1e-06 s")
        assert ex.last_result.raw_path is None and ex.last_result.trajectory is None


@pytest.mark.parametrize("clock", ["wall", "cpu"])
def test_the_time_limit_counts_the_clock_it_names(problems, monkeypatch, clock):
    """Every motion check sleeps 2 ms and fails (unsolvable, almost no CPU): a 0.02 s limit on the wall clock
    stops after about 0.02 s, one on the CPU clock only after the ~hundreds of checks that spend 0.02 s of CPU."""
    def sleepy_invalid(self, path, include_start=False):
        time.sleep(0.002)
        return False

    monkeypatch.setattr(ConfigChecker, "path_valid", sleepy_invalid)
    with GlobalExpert(time_limit=0.02, clock=clock) as ex:
        cpu = time.process_time()
        assert ex.plan(problems[("cubby", "task_oriented", 0)]) is None
        cpu = time.process_time() - cpu
        result = ex.last_result
    assert result.reason.startswith("no exact solution within 0.02 s" + (" of CPU" if clock == "cpu" else " ("))
    if clock == "wall":
        assert result.planning_time < 0.5
    else:
        assert result.planning_time > 0.1 and cpu >= 0.02


# a simplified path of `generate --seed 1 --type-mix splits` (shard 0, slot 218, cubby) whose sharp-corner
# retiming has a non-finite duration: its 0.0099 rad segment between two stops is one grid stage at rest at both ends
DEGENERATE_PATH = [
    [1.8642, 0.7647, -1.3918, -2.1804, -2.3072, 2.6, -2.2846], [1.8745, 0.7566, -1.3607, -2.1409, -2.3305, 2.6069, -2.2827],
    [1.9045, 0.733, -1.2702, -2.0256, -2.3987, 2.6271, -2.2773], [1.9192, 0.7126, -1.2256, -1.951, -2.4463, 2.6494, -2.2742],
    [1.9201, 0.7101, -1.223, -1.9439, -2.4512, 2.6525, -2.2739], [1.9292, 0.6199, -1.1941, -1.7393, -2.6046, 2.7741, -2.2683],
    [1.9287, 0.5355, -1.1941, -1.5681, -2.7391, 2.8915, -2.2643], [1.9264, 0.5159, -1.2007, -1.5333, -2.768, 2.9196, -2.2637],
    [1.9062, 0.4889, -1.2609, -1.5233, -2.7908, 2.9657, -2.2654], [1.8399, 0.4353, -1.4587, -1.5619, -2.8095, 3.0676, -2.2724],
    [1.8003, 0.4081, -1.5771, -1.5949, -2.8128, 3.1219, -2.2768]]


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_a_retiming_without_a_finite_duration_is_a_failed_retry_not_an_error(monkeypatch):
    """Every verification refused (monkeypatched), the sharp-corner retry of DEGENERATE_PATH (non-finite
    duration) ends the query as a failure with its reason instead of raising out of a generate run."""
    monkeypatch.setattr(GlobalExpert, "_verify", lambda self, checker, traj: "verification failed: refused")
    with GlobalExpert() as ex:
        result = ExpertResult(success=False, planner="rrtconnect")
        ex._time_and_verify(result, None, np.array(DEGENERATE_PATH))
    assert not result.success and result.stats["retime_attempts"] == 3
    assert result.reason == "time parametrisation failed (non-finite duration at max_deviation 0)"


def test_same_seed_same_trajectory(expert, problems):
    problem = problems[("cubby", "task_oriented", 0)]
    a, b = expert.solve(problem, seed=3), expert.solve(problem, seed=3)
    assert a.success and b.success
    np.testing.assert_array_equal(a.raw_path, b.raw_path)
    np.testing.assert_array_equal(a.trajectory, b.trajectory)
    with GlobalExpert(time_limit=5.0, seed=3) as other:
        c = other.solve(problem)
    np.testing.assert_array_equal(a.trajectory, c.trajectory)
    d = expert.solve(problem, seed=4)
    assert d.raw_path.shape != a.raw_path.shape or not np.array_equal(d.raw_path, a.raw_path)


@pytest.mark.parametrize("planner", ["bitstar", "aorrtc"])
def test_every_planner(problems, planner):
    problem = problems[("tabletop", "task_oriented", 1)]
    with GlobalExpert(planner, time_limit=5.0) as ex:
        result = ex.plan(problem)
        assert result is not None, ex.last_result.reason
    assert result.planner == planner
    assert_valid_demo(result, problem)


def test_goal_from_ik_and_tuple_query(expert, problems):
    problem = problems[("merged_cubby", "task_oriented", 3)]
    result = expert.plan(dataclasses.replace(problem, q_goal=None))
    assert result is not None, expert.last_result.reason
    pose = fk(torch.as_tensor(result.q_goal)).numpy()
    assert np.linalg.norm(pose[:3, 3] - problem.goal_pose[:3, 3]) < 1e-3
    assert_valid_demo(result, problem, q_goal=result.q_goal)
    # IK picks the collision-free solution nearest q_start: no farther than the sampler's own goal
    assert np.linalg.norm(result.q_goal - problem.q_start) <= np.linalg.norm(problem.q_goal - problem.q_start) + 1e-9
    tup = expert.plan((problem.obstacles, torch.as_tensor(problem.q_start), problem.q_goal))
    assert tup is not None
    assert_valid_demo(tup, problem)


def test_checker_against_pybullet(problems):
    problem = problems[("cubby", "task_oriented", 0)]
    rng = np.random.default_rng(0)
    lim = JOINT_LIMITS.numpy()
    q = np.concatenate([lim[:, 0] + (lim[:, 1] - lim[:, 0]) * rng.random((200, 7)),
                        problem.q_start + rng.normal(scale=0.05, size=(200, 7))])
    q = np.clip(q, lim[:, 0], lim[:, 1])
    with BulletVerifier(problem.obstacles) as verifier:
        check = verifier.check_trajectory(q)
        truth = ~(check.scene_collision | check.self_collision)
        checker = ConfigChecker(problem.obstacles, verifier=verifier)
        valid = checker.valid(q)
        assert checker.all_valid(q[valid]) and not checker.all_valid(q)
    # the scene spheres are conservative: free by the checker ⇒ no pybullet scene contact
    assert not (valid & check.scene_collision).any()
    assert (valid == truth).mean() >= 0.98
    strict = ConfigChecker(problem.obstacles).valid(q)  # no pybullet: unsure counts as collision
    assert not (strict & ~valid).any()
    assert ConfigChecker(problem.obstacles, dtype=torch.float64, verifier=None).valid(q).tolist() == strict.tolist()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_joint_sphere_pass_matches_clearance_and_self_distance(problems, dtype):
    problem = problems[("dresser", "neutral_start", 1)]
    prims = problem.primitives(dtype)
    sets = SceneAndSelfSpheres(prepare_scene(prims, dtype), dtype, torch.device("cpu"))
    lim = JOINT_LIMITS
    q = (lim[:, 0] + (lim[:, 1] - lim[:, 0]) * torch.rand(200, 7, generator=torch.Generator().manual_seed(0),
                                                          dtype=torch.float64)).to(dtype)
    clear, gap = sets.clearance_and_self(q)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(clear, config_clearance(q, prims), atol=tol, rtol=0)
    torch.testing.assert_close(gap, self_collision_distance(q), atol=tol, rtol=0)


def test_path_valid_and_batched_motion_validator(problems):
    problem = problems[("cubby", "task_oriented", 0)]
    with BulletVerifier(problem.obstacles) as verifier:
        checker = ConfigChecker(problem.obstacles, verifier=verifier, resolution=0.05)
        rng = np.random.default_rng(1)
        lim = JOINT_LIMITS.numpy()
        q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * rng.random((100, 7))
        ok = checker.valid(q)
        free, hit = q[ok][0], q[~ok][0]
        assert not checker.path_valid(np.stack([free, hit]))
        assert checker.path_valid(np.stack([hit, hit]), include_start=False) is False  # the end is checked
        assert not checker.path_valid(np.stack([hit, problem.q_start]), include_start=True)
        # the motion validator checks a whole segment in one batched call
        ob, og, _ = ompl_modules()
        space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        bounds.setLow(-4.0)
        bounds.setHigh(4.0)
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)
        validator = BatchedMotionValidator(si, checker)
        a, b = si.allocState(), si.allocState()
        goal = problem.q_start + np.array([0.3, -0.2, 0.1, 0.0, 0.2, 0.1, -0.4])
        for i in range(7):
            a[i], b[i] = float(problem.q_start[i]), float(goal[i])
        before = checker.stats()
        result = validator.checkMotion(a, b)
        after = checker.stats()
        assert after["calls"] - before["calls"] == 1
        n = math.ceil(0.4 / 0.05)
        assert after["configs"] - before["configs"] >= n  # n coarse samples (+ band re-samples)
        assert result == checker.path_valid(np.stack([problem.q_start, goal]))
        assert validator.valid_count + validator.invalid_count == 1


def test_bad_input_raises(expert):
    with pytest.raises(ValueError, match="planner"):
        GlobalExpert("aitstar")
    with pytest.raises(ValueError, match="verify_resolution"):
        GlobalExpert(validity_resolution=0.05, verify_resolution=0.05)
    with pytest.raises(ValueError, match="time_limit"):
        GlobalExpert(time_limit=0)
    with pytest.raises(ValueError, match="clock"):
        GlobalExpert(clock="sundial")
    with pytest.raises(ValueError, match="seed"):
        GlobalExpert(seed=-1)
    with pytest.raises(ValueError, match="query"):
        expert.plan("tabletop")
    with pytest.raises(ValueError, match="q_start"):
        expert.plan(([], np.zeros(6), np.zeros(7)))
    with pytest.raises(ValueError, match="configurations"):
        ConfigChecker([]).valid(np.zeros((3, 6)))
