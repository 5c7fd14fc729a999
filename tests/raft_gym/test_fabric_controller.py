"""The reactive controller of the hybrid expert: kinematics against FK / the sphere model / finite differences,
the pose error by hand, repulsion terms against config_clearance, convergence on obstacle-free targets within
the Franka limits, determinism, dtype, bad input."""
import math

import numpy as np
import pytest
import torch

from raft_gym.experts.fabric_controller import FabricController, pose_twist_error
from raft_gym.geometry.clearance import config_clearance
from raft_gym.geometry.sdf import prepare_scene
from raft_gym.robot import ACCELERATION_LIMITS, JOINT_LIMITS, NEUTRAL, VELOCITY_LIMITS, fk, jacobian
from raft_gym.robot.spheres import load_self_collision_spheres
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives


@pytest.fixture(scope="module")
def controller():
    return FabricController()


def _random_q(n, seed, spread=1.0):
    g = torch.Generator().manual_seed(seed)
    lim = JOINT_LIMITS
    q = NEUTRAL + (torch.rand(n, 7, generator=g, dtype=torch.float64) - 0.5) * spread
    return q.clamp(lim[:, 0] + 0.05, lim[:, 1] - 0.05)


def test_kinematics_match_fk_jacobian_spheres_and_finite_differences(controller):
    q = _random_q(6, 0, spread=3.0)
    ee, jac, centers, cjac = controller._kinematics(q)
    torch.testing.assert_close(ee, fk(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(jac, jacobian(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(centers, load_self_collision_spheres().centers(q), atol=1e-12, rtol=0)
    h = 1e-6
    eye = torch.eye(7, dtype=q.dtype)
    fd = torch.stack([(controller._kinematics(q + h * eye[j])[2] - controller._kinematics(q - h * eye[j])[2]) / (2 * h)
                      for j in range(7)], -1)
    torch.testing.assert_close(cjac, fd, atol=1e-8, rtol=0)


def test_pose_twist_error_by_hand():
    pose = torch.eye(4, dtype=torch.float64)
    for theta in (0.3, 2.0, math.pi):
        target = torch.eye(4, dtype=torch.float64)
        target[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
        c, s = math.cos(theta), math.sin(theta)
        target[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        err = pose_twist_error(pose, target)
        torch.testing.assert_close(err[:3], torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64))
        assert err[3:].norm().item() == pytest.approx(theta, abs=1e-9)
        assert abs(err[5].item()) == pytest.approx(theta, abs=1e-9)  # about ±z (sign free at π)


def test_scene_repulsion_terms_match_config_clearance(controller):
    obstacles = [Cuboid([0.5, 0.0, 0.3], [0.2, 0.3, 0.4]), Cylinder([0.2, 0.5, 0.3], 0.08, 0.5)]
    prims = Primitives.from_scene(obstacles, dtype=torch.float64)
    scene = prepare_scene(Primitives.stack([prims] * 4))
    q = _random_q(4, 1, spread=1.5)
    spheres = controller.spheres
    non_base = (~spheres.is_base).nonzero()[:, 0]
    _, _, centers, cjac = controller._kinematics(q)
    dist, _, _, sjac = controller._scene_terms(centers, cjac, torch.zeros_like(q), scene, spheres.radii.double(),
                                               non_base)
    torch.testing.assert_close(dist.amin(1), config_clearance(q, prims, spheres=spheres), atol=1e-12, rtol=0)
    h = 1e-6
    eye = torch.eye(7, dtype=q.dtype)
    fd = []
    for j in range(7):
        d = [controller._scene_terms(*controller._kinematics(q + sign * h * eye[j])[2:], torch.zeros_like(q), scene,
                                     spheres.radii.double(), non_base)[0] for sign in (1, -1)]
        fd.append((d[0] - d[1]) / (2 * h))
    fd = torch.stack(fd, -1)
    # the SDF gradient is a 1 mm central difference: exact on faces, approximate near edges
    assert ((sjac - fd).norm(dim=-1) < 1e-2).float().mean() > 0.95


def test_converges_on_obstacle_free_targets_within_limits(controller):
    q0 = NEUTRAL.expand(4, 7).clone()
    goal = fk(_random_q(4, 2, spread=1.0))
    res = controller.track(q0, goal[:, None], [[] for _ in range(4)])
    assert bool(res.reached.all())
    assert (res.position_error < 0.005).all() and (res.orientation_error < 0.02).all()
    dt = controller.dt
    lim = JOINT_LIMITS.numpy()
    for b, path in enumerate(res.paths):
        p = path.numpy()
        np.testing.assert_array_equal(p[0], NEUTRAL.numpy())
        assert ((p >= lim[:, 0]) & (p <= lim[:, 1])).all()
        vel = np.diff(p, axis=0) / dt
        assert (np.abs(vel) <= VELOCITY_LIMITS.numpy() * (1 + 1e-9)).all()
        acc = np.diff(vel[1:], axis=0) / dt  # the first step's velocity is the 0.01 rad/s start
        assert (np.abs(acc) <= ACCELERATION_LIMITS.numpy() * (1 + 1e-6)).all()
        assert (fk(path[-1])[:3, 3] - goal[b, :3, 3]).norm() < 0.005  # independent of the controller's own error
    # a path of several waypoints is followed to its end
    wp = torch.stack([fk(NEUTRAL + t * (_random_q(1, 3, 0.8)[0] - NEUTRAL)) for t in torch.linspace(0, 1, 30)])
    res = controller.track(NEUTRAL[None].clone(), wp[None], [[]])
    assert bool(res.reached[0]) and res.position_error[0] < 0.005


def test_keeps_clear_of_an_obstacle_and_is_deterministic(controller):
    q0 = NEUTRAL[None].clone()
    start = fk(q0)[0]
    goal = start.clone()
    goal[1, 3] += 0.4
    wp = torch.stack([start + t * (goal - start) for t in torch.linspace(0, 1, 50)])
    box = [Cuboid([start[0, 3].item(), start[1, 3].item() + 0.25, start[2, 3].item() - 0.11], [0.3, 0.1, 0.2])]
    runs = [controller.track(q0, wp[None], [box]) for _ in range(2)]
    assert torch.equal(runs[0].paths[0], runs[1].paths[0])
    free = controller.track(q0, wp[None], [[]])
    # the clearance of the controller's spheres stays positive with the box, although the free run passes closer
    prims = Primitives.from_scene(box, dtype=torch.float64)
    clear_with = config_clearance(runs[0].paths[0], prims, spheres=controller.spheres).min()
    clear_free = config_clearance(free.paths[0], prims, spheres=controller.spheres).min()
    assert clear_with > 0 and clear_with > clear_free
    # a wider scene margin keeps the spheres farther off
    wide = FabricController(scene_margin=0.05).track(q0, wp[None], [box])
    assert config_clearance(wide.paths[0], prims, spheres=controller.spheres).min() > clear_with + 0.01


def test_float32_and_bad_input(controller):
    q0 = NEUTRAL[None].float()
    goal = fk(_random_q(1, 4, spread=0.6)).float()
    res = controller.track(q0, goal[:, None], [[]])
    assert res.paths[0].dtype == torch.float32 and bool(res.reached[0])
    with pytest.raises(ValueError, match="waypoints"):
        controller.track(q0, goal, [[]])
    with pytest.raises(ValueError, match="NaN"):
        controller.track(q0, torch.full((1, 2, 4, 4), float("nan")), [[]])
    with pytest.raises(ValueError, match="obstacles"):
        controller.track(q0, goal[:, None], [[], []])
    with pytest.raises(ValueError, match="joint limits"):
        controller.track(torch.full((1, 7), 5.0), goal[:, None], [[]])
    with pytest.raises(ValueError, match="dt"):
        FabricController(dt=0)
    with pytest.raises(ValueError, match="self_pairs"):
        FabricController(self_pairs=-1)


def test_a_stalled_problem_ends_after_stall_timeout_without_progress():
    """A 300-waypoint path straight through a wall: the gripper stops at the wall, the look-ahead target keeps
    moving on by waypoint_timeout, but the nearest waypoint stops advancing, so the problem ends (not reached)
    stall_timeout after its last progress instead of at max_duration; a free run of the same path is unaffected."""
    q0 = NEUTRAL[None].clone()
    start = fk(q0)[0]
    goal = start.clone()
    goal[1, 3] += 0.5
    wp = torch.stack([start + t * (goal - start) for t in torch.linspace(0, 1, 300)])[None]
    wall = [Cuboid([start[0, 3].item(), start[1, 3].item() + 0.2, start[2, 3].item()], [0.8, 0.05, 0.8])]
    max_steps = round(8.0 / 0.005)
    stalled = FabricController(max_duration=8.0, stall_timeout=1.0).track(q0, wp, [wall])
    endless = FabricController(max_duration=8.0, stall_timeout=0).track(q0, wp, [wall])
    assert not stalled.reached[0] and not endless.reached[0]
    assert int(endless.steps[0]) == max_steps and int(stalled.steps[0]) < max_steps / 2
    assert torch.equal(stalled.paths[0], endless.paths[0][:len(stalled.paths[0])])  # same motion until it stops
    free = FabricController(stall_timeout=1.0).track(q0, wp, [[]])
    assert bool(free.reached[0])
