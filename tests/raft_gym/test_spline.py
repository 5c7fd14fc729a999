"""The anchor spline against scipy's natural CubicSpline, and arc-length subsampling against a numpy polyline."""
import numpy as np
import pytest
import torch
from scipy.interpolate import CubicSpline

from raft_gym.geometry.spline import evaluate, interpolate, spline_weights, subsample_arc_length


def scipy_spline(anchors: np.ndarray, t: np.ndarray) -> np.ndarray:
    knots = np.linspace(0.0, 1.0, anchors.shape[-2])
    return CubicSpline(knots, anchors, axis=-2, bc_type="natural")(t)


@pytest.mark.parametrize("n,h", [(3, 50), (4, 17), (8, 50), (8, 64), (13, 200), (50, 50)])
def test_interpolate_matches_scipy_natural_spline(n, h):
    g = torch.Generator().manual_seed(n * 1000 + h)
    anchors = torch.randn(5, n, 7, generator=g, dtype=torch.float64)
    ours = interpolate(anchors, h).numpy()
    ref = scipy_spline(anchors.numpy(), np.linspace(0.0, 1.0, h))
    assert ours.shape == (5, h, 7)
    assert np.abs(ours - ref).max() < 1e-10


def test_evaluate_matches_scipy_at_arbitrary_t():
    g = torch.Generator().manual_seed(1)
    anchors = torch.randn(2, 3, 8, 7, generator=g, dtype=torch.float64)
    t = torch.cat([torch.rand(100, generator=g, dtype=torch.float64), torch.tensor([0.0, 1.0, 3 / 7])])
    ours = evaluate(anchors, t).numpy()
    assert ours.shape == (2, 3, 103, 7)
    assert np.abs(ours - scipy_spline(anchors.numpy(), t.numpy())).max() < 1e-10
    # evaluate and interpolate are the same curve
    grid = torch.linspace(0, 1, 29, dtype=torch.float64)
    assert torch.allclose(evaluate(anchors, grid), interpolate(anchors, 29), atol=1e-13, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_waypoints_at_knots_are_exactly_the_anchors(dtype):
    g = torch.Generator().manual_seed(2)
    anchors = torch.randn(4, 8, 7, generator=g, dtype=torch.float64).to(dtype)
    for h in (8, 15, 50, 71):  # (H − 1) a multiple of (N − 1) = 7
        dense = interpolate(anchors, h)
        step = (h - 1) // 7
        assert torch.equal(dense[:, ::step], anchors)
    # other H: the curve still passes through the anchors (checked at t = i / (N − 1) with evaluate)
    t = torch.arange(8, dtype=torch.float64) / 7
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (evaluate(anchors, t) - anchors).abs().max() < tol
    assert torch.equal(interpolate(anchors, 50)[:, [0, -1]], anchors[:, [0, -1]])


def test_two_anchors_give_the_straight_line():
    a = torch.tensor([[0.0, 1.0, -2.0], [1.0, 3.0, 2.0]], dtype=torch.float64)
    dense = interpolate(a, 11)
    s = torch.linspace(0, 1, 11, dtype=torch.float64)[:, None]
    assert torch.allclose(dense, (1 - s) * a[0] + s * a[1], atol=1e-15, rtol=0)


def test_natural_boundary_and_hand_worked_three_anchors():
    # N = 3, a = (0, 1, 0): g_1 = (0 − 2 + 0) / 4 = −1/2, so τ(1/4) = 1/2 + (1/8 − 1/2)(−1/2) = 11/16.
    a = torch.tensor([[0.0], [1.0], [0.0]], dtype=torch.float64)
    assert evaluate(a, torch.tensor([0.25])).item() == pytest.approx(11 / 16, abs=1e-15)
    # Natural ends: on segment 0, τ(t) = 2t + ((2t)³ − 2t) g_1 so τ''(t) = −24 t, zero at t = 0 (and by symmetry at 1).
    # A centred second difference of a cubic is exact: (τ(t−δ) − 2τ(t) + τ(t+δ)) / δ² = τ''(t).
    delta = 1e-3

    def second_derivative(t):
        vals = evaluate(a, torch.tensor([t - delta, t, t + delta], dtype=torch.float64))[:, 0]
        return ((vals[0] - 2 * vals[1] + vals[2]) / delta ** 2).item()

    for t in (2 * delta, 0.1, 0.25):
        assert second_derivative(t) == pytest.approx(-24 * t, abs=1e-6)
        assert second_derivative(1 - t) == pytest.approx(-24 * t, abs=1e-6)


def test_weights_rows_sum_to_one_and_match_interpolate():
    w = spline_weights(8, 50)
    assert w.shape == (50, 8) and w.dtype == torch.float64
    assert torch.allclose(w.sum(1), torch.ones(50, dtype=torch.float64), atol=1e-14, rtol=0)
    a = torch.randn(8, 7, dtype=torch.float64)
    assert torch.allclose(w @ a, interpolate(a, 50), atol=1e-15, rtol=0)
    w[:] = 0  # a copy: the cache is untouched
    assert torch.allclose(interpolate(a, 50), spline_weights(8, 50) @ a)


def test_batch_shapes_dtype_and_gradients():
    g = torch.Generator().manual_seed(3)
    for shape in [(6, 8, 7), (4, 3, 8, 7), (8, 7)]:
        a = torch.randn(*shape, generator=g).requires_grad_(True)
        dense = interpolate(a, 50)
        assert dense.shape == shape[:-2] + (50, 7) and dense.dtype == torch.float32
        weights = torch.randn(dense.shape, generator=g)
        (dense * weights).sum().backward()
        # the spline is linear: d/dA Σ c·(W A) = Wᵀ c
        expected = spline_weights(8, 50, dtype=torch.float32).T @ weights
        assert torch.allclose(a.grad, expected, atol=1e-5)


def test_gradient_in_t_matches_finite_differences():
    a = torch.randn(6, 2, dtype=torch.float64)
    t = torch.tensor([0.13, 0.5, 0.91], dtype=torch.float64, requires_grad=True)
    evaluate(a, t).sum().backward()
    eps = 1e-6
    fd = (evaluate(a, t.detach() + eps).sum(-1) - evaluate(a, t.detach() - eps).sum(-1)) / (2 * eps)
    assert torch.allclose(t.grad, fd, atol=1e-7)


def test_bad_input_raises():
    good = torch.zeros(8, 7)
    with pytest.raises(ValueError, match="N ≥ 2"):
        interpolate(torch.zeros(1, 7), 50)
    with pytest.raises(ValueError, match="shape"):
        interpolate(torch.zeros(7), 50)
    with pytest.raises(ValueError, match="NaN"):
        interpolate(torch.full((8, 7), float("nan")), 50)
    with pytest.raises(ValueError, match="floating"):
        interpolate(torch.zeros(8, 7, dtype=torch.long), 50)
    with pytest.raises(ValueError, match="num_waypoints"):
        interpolate(good, 1)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        evaluate(good, torch.tensor([1.5]))
    with pytest.raises(ValueError, match="num_anchors"):
        subsample_arc_length(torch.zeros(50, 7), 1)
    with pytest.raises(ValueError, match="H ≥ 2"):
        subsample_arc_length(torch.zeros(1, 7), 8)


def polyline_arc_coordinate(path: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """(distance from ``point`` to the polyline, arc-length coordinate of its closest point)."""
    best, coord, travelled = np.inf, 0.0, 0.0
    for a, b in zip(path[:-1], path[1:]):
        seg = b - a
        length = np.linalg.norm(seg)
        lam = 0.0 if length == 0 else np.clip(np.dot(point - a, seg) / length ** 2, 0, 1)
        dist = np.linalg.norm(a + lam * seg - point)
        if dist < best - 1e-14:
            best, coord = dist, travelled + lam * length
        travelled += length
    return best, coord


def test_subsample_uniform_arc_length_on_the_path():
    rng = np.random.default_rng(4)
    path = np.cumsum(rng.normal(size=(3, 40, 7)), axis=1)
    anchors = subsample_arc_length(torch.from_numpy(path), 8).numpy()
    assert anchors.shape == (3, 8, 7)
    for b in range(3):
        assert np.array_equal(anchors[b, 0], path[b, 0]) and np.array_equal(anchors[b, -1], path[b, -1])
        total = np.linalg.norm(np.diff(path[b], axis=0), axis=1).sum()
        coords = []
        for anchor in anchors[b]:
            dist, coord = polyline_arc_coordinate(path[b], anchor)
            assert dist < 1e-12
            coords.append(coord)
        assert np.abs(np.diff(coords) - total / 7).max() < 1e-9


def test_subsample_stationary_and_repeated_waypoints():
    still = torch.ones(2, 30, 7, dtype=torch.float64) * torch.arange(7.0, dtype=torch.float64)
    out = subsample_arc_length(still, 8)
    assert torch.equal(out, still[:, :8])
    # repeated waypoints (zero-length segments) anywhere, incl. the ends: no NaN, spacing still uniform
    line = torch.tensor([[0.0], [0.0], [0.0], [1.0], [1.0], [3.0], [7.0], [7.0]], dtype=torch.float64)
    out = subsample_arc_length(line, 8)
    assert torch.allclose(out[:, 0], torch.arange(8, dtype=torch.float64), atol=1e-14, rtol=0)
    t = line.clone().requires_grad_(True)
    subsample_arc_length(t, 5).sum().backward()
    assert torch.isfinite(t.grad).all()


def test_subsample_then_interpolate_recovers_a_smooth_path():
    # sampling a known spline densely, subsampling at its knots' arc lengths is not exact in general, but a straight
    # path must come back exactly: anchors on a line, spline through collinear evenly spaced points is the line.
    s = torch.linspace(0, 1, 200, dtype=torch.float64)[:, None]
    start, goal = torch.randn(7, dtype=torch.float64), torch.randn(7, dtype=torch.float64)
    dense = start + s ** 2 * (goal - start)  # non-uniform speed along a straight line
    anchors = subsample_arc_length(dense, 8)
    rebuilt = interpolate(anchors, 50)
    uniform = start + torch.linspace(0, 1, 50, dtype=torch.float64)[:, None] * (goal - start)
    assert torch.allclose(rebuilt, uniform, atol=1e-12, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    a = torch.randn(4, 8, 7, dtype=torch.float64)
    assert torch.allclose(interpolate(a.cuda(), 50).cpu(), interpolate(a, 50), atol=1e-12)
    path = torch.cumsum(torch.randn(4, 50, 7, dtype=torch.float64), 1)
    assert torch.allclose(subsample_arc_length(path.cuda(), 8).cpu(), subsample_arc_length(path, 8), atol=1e-12)


def test_caches_first_filled_under_inference_mode_still_serve_autograd():
    """A planner may call the spline under torch.inference_mode() first; the cached matrices must stay usable."""
    from raft_gym.geometry import spline

    spline._curvature_matrix.cache_clear()
    spline._grid_weights.cache_clear()
    a = torch.randn(7, 3, dtype=torch.float64)
    with torch.inference_mode():
        interpolate(a, 20)
        evaluate(a, torch.tensor([0.3], dtype=torch.float64))
    anchors = a.clone().requires_grad_(True)
    t = torch.tensor([0.2, 0.7], dtype=torch.float64, requires_grad=True)
    (interpolate(anchors, 20).sum() + evaluate(anchors, t).sum()).backward()
    assert anchors.grad is not None and t.grad is not None and torch.isfinite(t.grad).all()
