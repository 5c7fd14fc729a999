"""The compiled sphere screens (issue 16) are exact: they give the torch passes' verdicts, and the experts and the
sampler give the same results with them as with the torch passes alone (SCREEN_EPS = inf sends every
configuration to torch)."""
import numpy as np
import pytest
import torch

from raft_gym.experts import GlobalExpert
from raft_gym.experts.config_checker import ConfigChecker
from raft_gym.geometry import sphere_kernel
from raft_gym.problems import sample_problem
from raft_gym.geometry.sdf import scene_sdf
from raft_gym.problems.poses import drawer_poses, tabletop_poses
from raft_gym.problems.sampling import SceneChecker
from raft_gym.robot import JOINT_LIMITS, RobotPointSampler
from raft_gym.robot.spheres import load_self_collision_spheres
from raft_gym.sim.verifier import BulletVerifier

LIM = JOINT_LIMITS.numpy()


def _configs(problem, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([LIM[:, 0] + (LIM[:, 1] - LIM[:, 0]) * rng.random((n, 7)),
                           problem.q_start + 0.3 * rng.standard_normal((n, 7)),
                           problem.q_goal + 0.3 * rng.standard_normal((n, 7))])


@pytest.fixture(scope="module", params=["tabletop", "dresser"])
def problem(request):
    return sample_problem(request.param, "task_oriented", 0)


def test_screen_values_are_the_torch_values_to_float32_rounding(problem):
    """Below the caps the same values to float32 rounding (far inside SCREEN_EPS), at or above them ≥ the cap."""
    checker = ConfigChecker(problem.obstacles)
    q = _configs(problem, 700)
    caps = (0.02, 0.03, 0.03)
    fast = checker.spheres.screen(q, checker.planes, *caps[:2])
    with torch.inference_mode():
        ref = checker.spheres.clearance_self_and_band(torch.from_numpy(q).float())
    for a, b, cap in zip(fast, ref, caps):
        b = b.double().numpy()
        below = b < cap - 1e-6
        assert below.any() and (a[~below] >= cap - 1e-6).all()
        assert np.abs(a - b)[below].max() < sphere_kernel.SCREEN_EPS / 20


def test_checker_verdicts_are_the_torch_pass_verdicts(problem):
    checker = ConfigChecker(problem.obstacles)
    q = _configs(problem, 700, seed=1)
    with torch.inference_mode():
        ref = checker.spheres.clearance_self_and_band(torch.from_numpy(q).float())
    for margin in (0.0, 0.01):
        hit, unsure, near = checker._spheres(q, margin, early_exit=False)
        want = checker._verdicts(*ref, margin)
        assert (hit == want[0].numpy()).all() and (unsure == want[1].numpy()).all()
        assert (near == want[2].numpy()).all() and (unsure & near).any() and (unsure & ~near).any()
        assert unsure.any() and hit.any() and (~hit & ~unsure).any()
    assert checker.stats()["torch_configs"] < len(q) // 20  # the torch pass only near the thresholds
    for part in (q[:40], q[-40:], q[300:305]):  # early exit: all collide as soon as one does
        with torch.inference_mode():
            want = checker._verdicts(*checker.spheres.clearance_self_and_band(torch.from_numpy(part).float()), 0.01)
        hit, unsure, near = checker._spheres(part, 0.01, early_exit=True)
        if want[0].any():
            assert hit.all() and not unsure.any() and near.all()  # nothing vouched for after an early exit
        else:
            assert (hit == want[0].numpy()).all() and (unsure == want[1].numpy()).all()


def test_screened_self_collision_is_the_rule(problem):
    q = _configs(problem, 1500, seed=2)
    want = load_self_collision_spheres().self_collision(torch.from_numpy(q)).numpy()
    got = sphere_kernel.self_collision(q)
    assert (got == want).all() and want.any() and not want.all()


def test_generator_rule_skips_only_checks_that_cannot_change_it(problem):
    with BulletVerifier(problem.obstacles) as verifier:
        q = _configs(problem, 150, seed=4)
        flags = verifier.config_flags(q)
        want = ~(flags.violation | flags.low_contact)
        assert (verifier.generator_valid(q) == want).all() and want.any() and not want.all()


def test_hull_screen_is_the_torch_screen(problem, monkeypatch):
    checker = SceneChecker(problem.obstacles)
    q = _configs(problem, 700, seed=3)
    fast = checker.surely_in_collision(q)
    monkeypatch.setattr(sphere_kernel, "SCREEN_EPS", np.inf)
    assert (checker.surely_in_collision(q) == fast).all() and fast.any() and not fast.all()


def test_gripper_screen_is_the_torch_screen(problem):
    checker = SceneChecker(problem.obstacles)
    poses = (drawer_poses(np.random.default_rng(0), problem.target_volume) if problem.scene_type == "dresser" else
             tabletop_poses(np.random.default_rng(0), problem.scene))
    poses = np.concatenate([poses, problem.goal_pose[None]])
    points = RobotPointSampler().gripper_points(torch.as_tensor(poses), num_points=None)
    want = (scene_sdf(points, checker.prims) >= 0).all(-1).numpy()
    assert (checker.gripper_clear(poses) == want).all() and want.any() and not want.all()


@pytest.mark.parametrize("family,kind,seed", [("cubby", "neutral_start", 0), ("dresser", "task_oriented", 1)])
def test_sampler_and_expert_give_the_same_results_as_the_torch_passes(family, kind, seed, monkeypatch):
    """Same problem (sampler) and same trajectory, bit for bit (a time limit no plan reaches)."""
    def run():
        problem = sample_problem(family, kind, seed)
        with GlobalExpert(time_limit=60) as expert:
            result = expert.solve(problem, seed=seed)
        return problem, result

    problem, result = run()
    monkeypatch.setattr(sphere_kernel, "SCREEN_EPS", np.inf)
    ref_problem, ref = run()
    for name in ("q_start", "q_goal", "goal_pose"):
        assert np.array_equal(getattr(problem, name), getattr(ref_problem, name))
    assert result.success and ref.success and result.reason == ref.reason
    assert np.array_equal(result.trajectory, ref.trajectory) and np.array_equal(result.raw_path, ref.raw_path)
    assert result.stats["bullet_configs"] == ref.stats["bullet_configs"]
