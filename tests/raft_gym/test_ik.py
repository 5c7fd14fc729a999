"""Inverse kinematics against independent references: forward kinematics of every returned solution,
the generating configurations, link_poses geometry and pytorch-kinematics' numerical solver."""
import math

import pytest
import torch

from raft_gym import robot
from raft_gym.robot import ik


def random_configs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)


def fk_errors(q: torch.Tensor, target: torch.Tensor):
    """Position (m) and orientation (deg) error of fk(q) against target, computed from scratch."""
    pose = robot.fk(q.double())
    pos = (pose[..., :3, 3] - target[..., :3, 3].double()).norm(dim=-1)
    rel = target[..., :3, :3].double().transpose(-1, -2) @ pose[..., :3, :3]
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return pos, torch.rad2deg(torch.acos(cos))


@pytest.fixture(scope="module")
def solved():
    q = random_configs(64, seed=11)
    target = robot.fk(q)
    return q, target, ik.solve_ik(target, num_solutions=8, seed=3)


def test_dh_constants_match_link_poses():
    q = random_configs(50, seed=1)
    poses = robot.link_poses(q)
    p2, p4, p6 = (poses[f"panda_link{i}"][..., :3, 3] for i in (2, 4, 6))
    link6, link8 = poses["panda_link6"], poses["panda_link8"]
    def const(value):
        return torch.full((50,), value, dtype=torch.float64)

    torch.testing.assert_close(p2[:, :2], torch.zeros(50, 2, dtype=torch.float64), atol=1e-7, rtol=0)
    torch.testing.assert_close(p2[:, 2], const(ik.D1), atol=1e-7, rtol=0)
    torch.testing.assert_close((p4 - p2).norm(dim=-1), const(math.hypot(ik.A4, ik.D3)), atol=1e-7, rtol=0)
    torch.testing.assert_close((p6 - p4).norm(dim=-1), const(math.hypot(ik.A4, ik.D5)), atol=1e-7, rtol=0)
    p7 = link8[..., :3, 3] - ik.D_FLANGE * link8[..., :3, 2]
    torch.testing.assert_close(p7, poses["panda_link7"][..., :3, 3], atol=1e-7, rtol=0)
    torch.testing.assert_close(p7 - p6, ik.A7 * link6[..., :3, 0], atol=1e-7, rtol=0)
    # link6's x axis seen from link8 is (cos q7, −sin q7, 0).
    x6_in_8 = (link8[..., :3, :3].transpose(-1, -2) @ link6[..., :3, 0:1])[..., 0]
    expected = torch.stack([q[:, 6].cos(), -q[:, 6].sin(), torch.zeros(50, dtype=torch.float64)], -1)
    torch.testing.assert_close(x6_in_8, expected, atol=1e-7, rtol=0)


def test_analytic_ik_is_exact_and_recovers_the_generating_config():
    q = random_configs(300, seed=2)
    link8 = robot.fk(q, "panda_link8")
    sol, ok = ik.analytic_ik(link8, q[:, 6:7])
    assert sol.shape == (300, 1, 8, 7) and ok.shape == (300, 1, 8)
    assert torch.isnan(sol[~ok]).all() and not torch.isnan(sol[ok]).any()
    pose = robot.fk(sol[ok], "panda_link8")
    goal = link8[:, None, None].expand(-1, 1, 8, 4, 4)[ok]
    assert (pose - goal).abs().max() < 1e-6
    assert robot.within_limits(sol[ok], robot.JOINT_LIMITS, tol=0).all()
    dist = torch.where(ok[:, 0], (sol[:, 0] - q[:, None]).norm(dim=-1), math.inf).min(dim=1).values
    # Misses are near singularities (q2 ≈ 0 couples q1 and q3; the two elbows meet at q4 ≈ −0.467).
    assert (dist < 1e-4).double().mean() >= 0.95
    # He & Liu's 4 branches miss configurations with q4 > −0.467; the second elbow covers them.
    high_elbow = q[:, 3] > ik._THETA_H46 + ik._THETA_342 - math.pi + 0.01
    assert high_elbow.sum() > 10
    assert (dist[high_elbow] < 1e-3).all()


def test_refine_ik_converges_from_a_perturbed_config():
    q = random_configs(20, seed=4)
    target = robot.fk(q)
    start = q + 0.02 * torch.randn(20, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    pos, ang = fk_errors(ik.refine_ik(start, target, steps=6), target)
    assert pos.max() < 1e-8 and ang.max() < 1e-4  # acos resolution near 1 is ~1e-6°


def test_solutions_are_accurate_in_limits_and_distinct(solved):
    _, target, res = solved
    assert res.q.shape == (64, 8, 7) and res.valid.shape == (64, 8)
    q = res.q[res.valid]
    pos, ang = fk_errors(q, target[:, None].expand(-1, 8, 4, 4)[res.valid])
    assert pos.max() <= 1e-3 and ang.max() <= 1.0
    torch.testing.assert_close(res.position_error[res.valid], pos, atol=1e-9, rtol=0)
    torch.testing.assert_close(res.orientation_error_deg[res.valid], ang, atol=1e-5, rtol=0)
    assert robot.within_limits(q, robot.JOINT_LIMITS, tol=0).all()
    for b in range(64):
        sols = res.q[b, res.valid[b]]
        d = torch.cdist(sols, sols) + torch.eye(len(sols), dtype=sols.dtype) * 1e9
        assert d.min() >= 0.1
    assert torch.isnan(res.q[~res.valid]).all()
    # Valid slots come first.
    assert (res.valid.cummin(dim=1).values == res.valid).all()


def test_eight_solutions_on_reachable_targets(solved):
    _, _, res = solved
    # We measure 100 % of reachable targets with 8 distinct solutions; assert the 95 %.
    assert (res.valid.sum(1) >= 8).double().mean() >= 0.95


def test_known_config_is_recovered_first_with_reference():
    q = random_configs(32, seed=5)
    res = ik.solve_ik(robot.fk(q), reference=q, seed=0)
    d0 = (res.q[:, 0] - q).norm(dim=-1)
    assert res.valid[:, 0].all()
    assert (d0 < 1e-3).double().mean() >= 0.9
    # Sorted by joint distance to the reference.
    d = torch.where(res.valid, (res.q - q[:, None]).norm(dim=-1), math.inf)
    assert (d[:, 1:] >= d[:, :-1]).all()


def test_reference_sorting_with_a_shared_reference():
    target = robot.fk(random_configs(8, seed=6))
    res = ik.solve_ik(target, reference=robot.NEUTRAL, seed=1)
    d = torch.where(res.valid, (res.q - robot.NEUTRAL).norm(dim=-1), math.inf)
    assert (d[:, 1:] >= d[:, :-1]).all()
    # The first solution is the closest accepted candidate: no other returned one is closer.
    assert (d[:, 0] <= d.min(dim=1).values).all()


def test_collision_fn_filters_candidates():
    target = robot.fk(random_configs(16, seed=7))
    calls = []

    def reject_positive_q1(q):
        calls.append(q.shape)
        return q[:, 0] > 0

    res = ik.solve_ik(target, collision_fn=reject_positive_q1, seed=0)
    assert calls and all(len(s) == 2 and s[1] == 7 for s in calls)
    assert (res.q[res.valid][:, 0] <= 0).all()
    assert res.valid.sum() > 16 * 4
    with pytest.raises(ValueError, match="collision_fn"):
        ik.solve_ik(target, collision_fn=lambda q: torch.zeros(3, dtype=torch.bool))


def test_unreachable_target_is_all_invalid():
    target = robot.fk(robot.NEUTRAL)
    far = target.clone()
    far[:3, 3] += torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    res = ik.solve_ik(torch.stack([far, target]))
    assert not res.valid[0].any() and torch.isnan(res.q[0]).all()
    assert res.valid[1].sum() >= 8


def test_bad_input_raises():
    target = robot.fk(robot.NEUTRAL)
    bad_nan = target.clone()
    bad_nan[0, 3] = math.nan
    scaled = target.clone()
    scaled[:3, :3] *= 1.1
    mirrored = target.clone()
    mirrored[:3, 0] *= -1
    with pytest.raises(ValueError, match="NaN"):
        ik.solve_ik(bad_nan)
    with pytest.raises(ValueError, match="shape"):
        ik.solve_ik(target[:3])
    with pytest.raises(ValueError, match="shape"):
        ik.solve_ik(target[None, None])
    with pytest.raises(ValueError, match="rotation"):
        ik.solve_ik(scaled)
    with pytest.raises(ValueError, match="rotation"):
        ik.solve_ik(mirrored)
    with pytest.raises(ValueError, match="reference"):
        ik.solve_ik(target, reference=torch.zeros(6, dtype=torch.float64))
    with pytest.raises(ValueError, match="reference"):
        ik.solve_ik(target, reference=torch.full((7,), math.nan, dtype=torch.float64))
    with pytest.raises(ValueError, match="num_solutions"):
        ik.solve_ik(target, num_solutions=0)
    with pytest.raises(ValueError, match="limits"):
        ik.solve_ik(target, limits=robot.JOINT_LIMITS.flip(1))


def test_same_seed_same_output_and_dtypes():
    target = robot.fk(random_configs(6, seed=8))
    a, b = ik.solve_ik(target, seed=5), ik.solve_ik(target, seed=5)
    assert torch.equal(a.valid, b.valid) and torch.equal(torch.nan_to_num(a.q), torch.nan_to_num(b.q))
    c = ik.solve_ik(target, seed=torch.Generator().manual_seed(5))
    assert torch.equal(torch.nan_to_num(a.q), torch.nan_to_num(c.q))
    d = ik.solve_ik(target, seed=6)
    assert not torch.equal(torch.nan_to_num(a.q), torch.nan_to_num(d.q))
    single = ik.solve_ik(target[0].float(), seed=5)
    assert single.q.shape == (1, 8, 7) and single.q.dtype == torch.float32
    pos, ang = fk_errors(single.q[single.valid], target[0])
    assert pos.max() < 1e-3 and ang.max() < 1.0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    target = robot.fk(random_configs(16, seed=9))
    cpu = ik.solve_ik(target, seed=2)
    gpu = ik.solve_ik(target.cuda(), seed=2)
    assert gpu.q.is_cuda
    assert torch.equal(cpu.valid, gpu.valid.cpu())
    torch.testing.assert_close(torch.nan_to_num(gpu.q.cpu()), torch.nan_to_num(cpu.q), atol=1e-6, rtol=0)


def test_benchmark_and_pytorch_kinematics_comparison():
    out = ik.benchmark_ik(num_targets=8, seed=0, compare_pytorch_kinematics=True, pk_retries=16)
    assert out["frac_with_k"] >= 0.75 and 0 < out["ms_per_target"] < 1e3 and out["mean_solutions"] <= 8
    assert 0 <= out["pk_frac_with_k"] <= 1 and out["pk_ms_per_target"] > 0
