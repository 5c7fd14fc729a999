"""Franka kinematics against independent references: pybullet's link poses and finite differences."""
import math

import numpy as np
import pybullet as p
import pytest
import torch

from raft_gym import robot


def random_configs(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return (lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)).to(dtype)


@pytest.fixture(scope="module")
def bullet():
    cid = p.connect(p.DIRECT)
    body = p.loadURDF(str(robot.URDF_PATH), useFixedBase=True, physicsClientId=cid)
    names = [p.getJointInfo(body, j, physicsClientId=cid)[12].decode() for j in range(p.getNumJoints(body, physicsClientId=cid))]
    yield cid, body, names
    p.disconnect(cid)


def test_link_poses_match_pybullet(bullet):
    cid, body, names = bullet
    qs = random_configs(200)
    poses = robot.link_poses(qs)
    worst_pos, worst_rot = 0.0, 0.0
    for i in range(len(qs)):
        for j in range(7):
            p.resetJointState(body, j, float(qs[i, j]), physicsClientId=cid)
        for j in (9, 10):  # finger joints
            p.resetJointState(body, j, robot.FINGER_OPENING, physicsClientId=cid)
        for link_index, name in enumerate(names):
            if name not in poses:
                continue
            state = p.getLinkState(body, link_index, computeForwardKinematics=True, physicsClientId=cid)
            rot = np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            worst_pos = max(worst_pos, np.abs(np.array(state[4]) - poses[name][i, :3, 3].numpy()).max())
            worst_rot = max(worst_rot, np.abs(rot - poses[name][i, :3, :3].numpy()).max())
    assert worst_pos < 1e-5, worst_pos
    assert worst_rot < 1e-5, worst_rot


def test_right_gripper_frame_definition():
    q = random_configs(16)
    link8 = robot.fk(q, "panda_link8")
    hand = robot.fk(q, "panda_hand")
    rg = robot.fk(q)
    c, s = math.cos(3 * math.pi / 4), math.sin(3 * math.pi / 4)
    offset = torch.tensor([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0.1], [0, 0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(rg, link8 @ offset)
    # Equivalent form of spec §2.1: right_gripper = hand · Trans(0,0,0.1) · Rz(π).
    rz_pi = torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0], dtype=torch.float64))
    rz_pi[2, 3] = 0.1
    torch.testing.assert_close(rg, hand @ rz_pi)
    torch.testing.assert_close(robot.fk(q, "panda_link7")[..., :3, 3] + 0.107 * robot.fk(q, "panda_link7")[..., :3, 2],
                               link8[..., :3, 3])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fk_batch_shapes_and_dtypes(dtype):
    q = random_configs(6, dtype=dtype).reshape(2, 3, 7)
    pose = robot.fk(q)
    assert pose.shape == (2, 3, 4, 4) and pose.dtype == dtype
    ref = robot.fk(q.reshape(6, 7).double()).reshape(2, 3, 4, 4)
    torch.testing.assert_close(pose.double(), ref, atol=1e-5, rtol=0)
    rot = pose[..., :3, :3].double()
    torch.testing.assert_close(rot @ rot.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(rot),
                               atol=1e-5, rtol=0)
    assert robot.fk(q[0, 0]).shape == (4, 4)


def test_jacobian_matches_finite_differences():
    q = random_configs(32, seed=1)
    jac = robot.jacobian(q)
    eps = 1e-6
    for j in range(7):
        dq = torch.zeros(7, dtype=torch.float64)
        dq[j] = eps
        plus, minus = robot.fk(q + dq), robot.fk(q - dq)
        lin = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * eps)
        # Angular velocity from dR Rᵀ (skew-symmetric): ω = vee((R+ − R−)/(2ε) · Rᵀ).
        r = robot.fk(q)[..., :3, :3]
        w_hat = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * eps) @ r.transpose(-1, -2)
        ang = torch.stack([w_hat[..., 2, 1], w_hat[..., 0, 2], w_hat[..., 1, 0]], dim=-1)
        torch.testing.assert_close(jac[..., :3, j], lin, atol=1e-7, rtol=0)
        torch.testing.assert_close(jac[..., 3:, j], ang, atol=1e-7, rtol=0)


def test_normalisation_round_trip_and_range():
    q = random_configs(100, seed=2)
    qn = robot.normalize_joints(q)
    assert qn.min() >= -1 and qn.max() <= 1
    torch.testing.assert_close(robot.unnormalize_joints(qn), q)
    lo = robot.normalize_joints(robot.JOINT_LIMITS[:, 0].clone())
    torch.testing.assert_close(lo, -torch.ones(7, dtype=torch.float64))


def test_constants():
    assert robot.JOINT_LIMITS.shape == (7, 2) and robot.NEUTRAL.shape == (7,)
    assert robot.JOINT_LIMITS[5, 0] == 0.05 and robot.PUBLISHED_JOINT_LIMITS[5, 0] == -0.0175
    assert bool(robot.within_limits(robot.NEUTRAL))
    assert not bool(robot.within_limits(robot.NEUTRAL + torch.tensor([0, 0, 0, 3.0, 0, 0, 0], dtype=torch.float64)))


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(6), r"shape \(\.\.\., 7\)"),
    (torch.zeros(3, 7, dtype=torch.int64), "floating"),
    (torch.full((7,), float("nan")), "NaN"),
    (np.zeros(7), "torch.Tensor"),
])
def test_bad_input_raises(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        robot.fk(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        robot.jacobian(bad)


def test_unknown_frame():
    with pytest.raises(ValueError, match="unknown frame"):
        robot.fk(robot.NEUTRAL, "tool0")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    q = random_configs(64)
    torch.testing.assert_close(robot.fk(q.cuda()).cpu(), robot.fk(q))
    torch.testing.assert_close(robot.jacobian(q.cuda()).cpu(), robot.jacobian(q))
