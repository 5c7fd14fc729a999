"""Time parametrisation: limits by finite differences on a dense grid, exact ends, monotone time, and the
analytic trapezoid / bang-bang durations of straight moves."""
import math

import numpy as np
import pytest
import torch

from raft_gym.experts.timing import TimedPath, drop_redundant, retime, time_parametrize
from raft_gym.robot import ACCELERATION_LIMITS, VELOCITY_LIMITS

V = VELOCITY_LIMITS.numpy()
A = ACCELERATION_LIMITS.numpy()


def trapezoid_duration(distance: float, v: float, a: float) -> float:
    """Rest-to-rest minimum time over ``distance`` with |q̇| ≤ v, |q̈| ≤ a (triangle when v is not reached)."""
    if distance >= v * v / a:
        return distance / v + v / a
    return 2 * math.sqrt(distance / a)


def finite_difference_ratios(timed: TimedPath, samples: int = 100_001) -> tuple[float, float]:
    """max |Δq/Δt| / v_max and max |Δ²q/Δt²| / a_max over a dense uniform time grid."""
    t = np.linspace(0.0, timed.duration, samples)
    dt = t[1] - t[0]
    q = timed.sample(t)[0]
    vel = np.diff(q, axis=0) / dt
    acc = np.diff(q, 2, axis=0) / dt**2
    return float((np.abs(vel) / V).max()), float((np.abs(acc) / A).max())


def random_path(seed: int, n: int = 8, scale: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(scale=scale, size=(n, 7)), axis=0)


@pytest.mark.parametrize("joint, distance", [(0, 1.0), (1, 0.2), (3, 0.01), (5, 2.5), (6, -1.3)])
def test_single_joint_move_matches_trapezoid(joint, distance):
    path = np.zeros((2, 7))
    path[1, joint] = distance
    timed = time_parametrize(path)
    expected = trapezoid_duration(abs(distance), V[joint], A[joint])
    assert timed.duration == pytest.approx(expected, rel=2e-3)
    vel, acc = finite_difference_ratios(timed)
    assert vel <= 1 + 1e-6 and acc <= 1 + 1e-3
    assert vel > 0.99 or acc > 0.99  # time-optimal: some limit is reached


def test_multi_joint_straight_move_is_synchronised_trapezoid():
    # along a line q = q0 + s·d the limits are ṡ ≤ min v_j/|d_j| and s̈ ≤ min a_j/|d_j|
    d = np.array([0.9, -0.4, 0.2, 0.0, 1.5, -0.3, 0.7])
    timed = time_parametrize(np.stack([np.zeros(7), d]))
    nz = d != 0
    sdot, sddot = (V[nz] / np.abs(d[nz])).min(), (A[nz] / np.abs(d[nz])).min()
    assert timed.duration == pytest.approx(trapezoid_duration(1.0, sdot, sddot), rel=2e-3)
    q = timed.sample(np.linspace(0, timed.duration, 1001))[0]
    # the configurations stay on the segment: q = s·d with s ∈ [0, 1] increasing
    s = q @ d / (d @ d)
    np.testing.assert_allclose(q, s[:, None] * d[None], atol=1e-9)
    assert (np.diff(s) >= -1e-12).all() and s[0] == 0 and s[-1] == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("max_deviation", [0.0, 0.1])
def test_limits_hold_on_dense_grid(seed, max_deviation):
    timed = time_parametrize(random_path(seed), max_deviation=max_deviation)
    vel, acc = finite_difference_ratios(timed)
    assert vel <= 1 + 1e-3 and acc <= 1 + 1e-2
    q, qd, qdd = timed.sample(np.linspace(0, timed.duration, 20001))
    assert (np.abs(qd) / V).max() <= 1 + 1e-9 and (np.abs(qdd) / A).max() <= 1 + 1e-9
    assert np.abs(qd[0]).max() < 1e-9 and np.abs(qd[-1]).max() < 1e-9  # rest to rest


def distance_to_polyline(q: np.ndarray, path: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance of points q (N, D) to the polyline path (K, D)."""
    best = np.full(len(q), np.inf)
    for a, b in zip(path[:-1], path[1:]):
        t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        best = np.minimum(best, np.linalg.norm(q - (a + t[:, None] * (b - a)), axis=1))
    return best


def test_blends_stay_near_corners_and_are_faster():
    path = np.zeros((4, 7))
    path[1, 0], path[2, :2], path[3, :3] = 1.0, 1.0, (1.0, 1.0, -0.5)
    sharp, smooth = time_parametrize(path, max_deviation=0.0), time_parametrize(path, max_deviation=0.05)
    assert smooth.duration < sharp.duration
    q = smooth.sample(np.linspace(0, smooth.duration, 5001))[0]
    dist = distance_to_polyline(q, path)
    assert dist.max() <= 0.05 + 1e-9 and dist.max() > 0.01  # the corners are cut, within the bound
    qs = sharp.sample(np.linspace(0, sharp.duration, 5001))[0]
    assert distance_to_polyline(qs, path).max() < 1e-9
    # the sharp corners are traversed at rest
    t = np.linspace(0, sharp.duration, 20001)
    qq, qd, _ = sharp.sample(t)
    for corner in path[1:3]:
        assert np.linalg.norm(qd[np.linalg.norm(qq - corner, axis=1).argmin()]) < 0.05


@pytest.mark.parametrize("seed", range(3))
def test_aligned_sharp_corners_are_samples(seed):
    path = random_path(seed, n=6)
    timed = time_parametrize(path, max_deviation=0.0)
    aligned = timed.aligned(49)
    assert len(aligned.stop_times) == 6 and aligned.duration >= timed.duration
    traj, times = retime(path, max_deviation=0.0)
    assert times[-1] == pytest.approx(aligned.duration)
    for corner in path:  # every waypoint is a sample, exactly ...
        assert (traj == corner).all(axis=1).any()
    assert distance_to_polyline(traj, path).max() < 1e-12  # ... and every sample lies on the path
    vel, acc = finite_difference_ratios(aligned)
    assert vel <= 1 + 1e-3 and acc <= 1 + 1e-2
    assert aligned.aligned(3) is aligned  # more sections than intervals: unchanged


@pytest.mark.parametrize("seed", range(3))
def test_retime_ends_exact_and_time_monotone(seed):
    path = random_path(seed, n=12)
    traj, times = retime(path, num_waypoints=50)
    assert traj.shape == (50, 7) and times.shape == (50,) and traj.dtype == np.float64
    np.testing.assert_array_equal(traj[0], path[0])
    np.testing.assert_array_equal(traj[-1], path[-1])
    assert times[0] == 0 and (np.diff(times) > 0).all()
    np.testing.assert_allclose(np.diff(times), times[-1] / 49, rtol=1e-9)  # equally spaced
    # 50-sample finite-difference velocities stay within the limits (mean value theorem)
    assert (np.abs(np.diff(traj, axis=0)) / np.diff(times)[:, None] / V).max() <= 1 + 1e-9


def test_retime_accepts_torch_and_custom_limits():
    path = torch.tensor(random_path(0, n=5))
    traj, times = retime(path, num_waypoints=20, velocity_limits=1.0, acceleration_limits=torch.full((7,), 2.0))
    timed = time_parametrize(path, velocity_limits=1.0, acceleration_limits=2.0)
    assert times[-1] == pytest.approx(timed.duration)
    _, qd, qdd = timed.sample(np.linspace(0, timed.duration, 5001))
    assert np.abs(qd).max() <= 1 + 1e-9 and np.abs(qdd).max() <= 2 + 1e-9
    np.testing.assert_array_equal(traj[-1], path[-1].numpy())


def test_drop_redundant():
    p = np.array([[0.0, 0], [0.0, 0], [0.5, 0], [1.0, 0], [1.0, 1.0], [1.0, 1.0 + 1e-12]])
    np.testing.assert_array_equal(drop_redundant(p), [[0.0, 0], [1.0, 0], [1.0, 1.0 + 1e-12]])
    # a reversal is a corner, not a redundant point
    r = np.array([[0.0, 0], [1.0, 0], [0.5, 0]])
    np.testing.assert_array_equal(drop_redundant(r), r)
    tp = time_parametrize(np.pad(r, ((0, 0), (0, 5))))
    assert tp.duration > trapezoid_duration(1.0, V[0], A[0]) + trapezoid_duration(0.5, V[0], A[0]) - 1e-3


def test_stationary_path():
    q = np.full((3, 7), 0.3)
    traj, times = retime(q, num_waypoints=5)
    np.testing.assert_array_equal(traj, np.full((5, 7), 0.3))
    np.testing.assert_array_equal(times, np.zeros(5))


@pytest.mark.parametrize("bad, match", [
    (np.zeros((0, 7)), "shape"), (np.full((2, 7), np.nan), "NaN"), (np.zeros(7), "shape")])
def test_bad_paths_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        retime(bad)


def test_bad_arguments_raise():
    path = random_path(0, n=3)
    with pytest.raises(ValueError, match="velocity_limits"):
        time_parametrize(path, velocity_limits=np.ones(6))
    with pytest.raises(ValueError, match="acceleration_limits"):
        time_parametrize(path, acceleration_limits=-1.0)
    with pytest.raises(ValueError, match="max_deviation"):
        time_parametrize(path, max_deviation=float("nan"))
    with pytest.raises(ValueError, match="num_waypoints"):
        retime(path, num_waypoints=1)
