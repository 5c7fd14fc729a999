"""agents.flow: the linear path with clean endpoints, the clipped velocity, flow-time densities (KS tests against
scipy), and the Euler sampler against a hand-rolled loop, an oracle x1-predictor and exact endpoint copies."""
import numpy as np
import pytest
import torch
from scipy import stats

from agents.flow import (LOGIT_NORMAL_MEAN, LOGIT_NORMAL_STD, anchor_times, euler_step, gaussian_noise,
                         noisy_anchors, sample_anchors, sample_flow_time, velocity)
from raft_gym.robot import JOINT_LIMITS, NEUTRAL, normalize_joints, unnormalize_joints

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


class TinyFlowModel(torch.nn.Module):
    """A real (small) x1-predictor with the AnchorFlowModel interface; records the (x_t, t) it is called with."""

    def __init__(self, feature_dim=5, hidden=16, dtype=torch.float64, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.cfg = type("Cfg", (), {"num_anchors": 6})()
        self.enc = torch.nn.Linear(4, feature_dim, dtype=dtype)
        self.net = torch.nn.Sequential(torch.nn.Linear(7 + 1 + feature_dim, hidden, dtype=dtype), torch.nn.Tanh(),
                                       torch.nn.Linear(hidden, 7, dtype=dtype))
        self.calls = []

    def encode(self, points):
        return self.enc(points).mean(1)

    def forward(self, x_t, t, feature):
        self.calls.append((x_t.clone(), t.clone()))
        f = feature[:, None].expand(-1, x_t.shape[1], -1)
        return self.net(torch.cat([x_t, t[..., None], f], -1))


class OracleModel(torch.nn.Module):
    """Predicts the given clean anchors x1 (normalised) whatever its input."""

    def __init__(self, x1):
        super().__init__()
        self.x1 = x1

    def forward(self, x_t, t, feature):
        return self.x1.to(x_t.dtype).expand_as(x_t)


def random_q(shape, generator, dtype=torch.float64):
    u = torch.rand(*shape, 7, generator=generator, dtype=torch.float64)
    lim = JOINT_LIMITS
    return (lim[:, 0] + 0.1 + u * (lim[:, 1] - lim[:, 0] - 0.2)).to(dtype)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(123)


# ---------------------------------------------------------------- path and velocity

def test_noisy_anchors_interpolates_interior_and_keeps_endpoints_clean(gen):
    x1, x0 = torch.randn(3, 5, 7, generator=gen), torch.randn(3, 5, 7, generator=gen)
    ti = torch.tensor([0.0, 0.3, 0.9])
    x_t, t = noisy_anchors(x1, x0, ti)
    assert torch.equal(x_t[:, 0], x1[:, 0]) and torch.equal(x_t[:, -1], x1[:, -1])
    assert torch.equal(t[:, [0, -1]], torch.ones(3, 2))
    assert torch.equal(t[:, 1:-1], ti[:, None].expand(3, 3))
    for b in range(3):
        for i in range(1, 4):
            ref = (1 - ti[b]) * x0[b, i] + ti[b] * x1[b, i]
            torch.testing.assert_close(x_t[b, i], ref, rtol=0, atol=1e-6)
    assert torch.equal(x_t[0, 1:-1], x0[0, 1:-1])  # t = 0: pure noise on the interior


def test_noisy_anchors_endpoints_clean_even_with_huge_noise():
    x1 = torch.randn(2, 4, 7, dtype=torch.float64)
    x0 = torch.full_like(x1, 1e300)
    x_t, _ = noisy_anchors(x1, x0, torch.tensor([0.5, 0.5], dtype=torch.float64))
    assert torch.equal(x_t[:, [0, -1]], x1[:, [0, -1]])


Z, T = torch.zeros(2, 4, 7), torch.tensor([0.2, 0.4])


@pytest.mark.parametrize("x1, x0, t, match", [
    (torch.zeros(2, 4, 6), torch.zeros(2, 4, 6), T, "x1"), (Z, torch.zeros(2, 3, 7), T, "x0"),
    (torch.zeros(2, 1, 7), torch.zeros(2, 1, 7), T, "N >= 2"), (Z, Z, torch.tensor([0.5, 1.5]), "t_interior"),
    (Z, Z, torch.tensor([0.5]), "t_interior"), (Z, torch.full((2, 4, 7), float("nan")), T, "x0"),
])
def test_noisy_anchors_rejects_bad_input(x1, x0, t, match):
    with pytest.raises(ValueError, match=match):
        noisy_anchors(x1, x0, t)


def test_velocity_clips_denominator():
    x_t = torch.zeros(1, 3, 7)
    x1_hat = torch.ones(1, 3, 7)
    t = torch.tensor([[0.5, 0.99, 1.0]])
    u = velocity(x1_hat, x_t, t, eps=0.05)
    torch.testing.assert_close(u[0, 0], torch.full((7,), 2.0))
    torch.testing.assert_close(u[0, 1], torch.full((7,), 20.0))  # 1 − t = 0.01 clipped to 0.05
    torch.testing.assert_close(u[0, 2], torch.full((7,), 20.0))
    torch.testing.assert_close(velocity(x1_hat, x_t, t, eps=0.001)[0, 1], torch.full((7,), 100.0))
    with pytest.raises(ValueError, match="eps"):
        velocity(x1_hat, x_t, t, eps=0.0)


def test_anchor_times():
    t = anchor_times(torch.tensor([0.25, 0.5]), 4)
    assert torch.equal(t, torch.tensor([[1, 0.25, 0.25, 1], [1, 0.5, 0.5, 1]]))


# ---------------------------------------------------------------- flow time and noise

def test_uniform_flow_time_matches_scipy_and_is_seeded():
    t = sample_flow_time(4000, torch.Generator().manual_seed(0))
    assert t.shape == (4000,) and t.dtype == torch.float32 and (t >= 0).all() and (t < 1).all()
    assert stats.kstest(t.numpy(), "uniform").pvalue > 1e-3
    assert torch.equal(t, sample_flow_time(4000, torch.Generator().manual_seed(0)))
    assert not torch.equal(t, sample_flow_time(4000, torch.Generator().manual_seed(1)))


def test_logit_normal_flow_time_matches_scipy():
    t = sample_flow_time(4000, torch.Generator().manual_seed(0), "logit_normal", dtype=torch.float64)
    z = np.log(t.numpy() / (1 - t.numpy()))
    assert stats.kstest(z, "norm", args=(LOGIT_NORMAL_MEAN, LOGIT_NORMAL_STD)).pvalue > 1e-3
    t2 = sample_flow_time(4000, torch.Generator().manual_seed(0), "logit_normal", logit_mean=0.5, logit_std=0.2,
                          dtype=torch.float64)
    z2 = np.log(t2.numpy() / (1 - t2.numpy()))
    assert stats.kstest(z2, "norm", args=(0.5, 0.2)).pvalue > 1e-3


def test_flow_time_rejects_bad_input():
    with pytest.raises(ValueError, match="distribution"):
        sample_flow_time(3, None, "beta")
    with pytest.raises(ValueError, match="batch"):
        sample_flow_time(0)
    with pytest.raises(ValueError, match="logit_std"):
        sample_flow_time(3, None, "logit_normal", logit_std=0.0)


@pytest.mark.parametrize("device", DEVICES)
def test_cpu_generator_gives_same_draws_on_any_device(device):
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = gaussian_noise((2, 3, 7), g1, device, torch.float64)
    assert a.device.type == device and a.dtype == torch.float64
    torch.testing.assert_close(a.cpu(), torch.randn(2, 3, 7, generator=g2, dtype=torch.float64))
    assert sample_flow_time(3, g1, device=device).device.type == device


# ---------------------------------------------------------------- sampler

def hand_euler(model, feature, q_start, q_goal, noise, k_steps, eps=0.05):
    """Independent loop: per sample and anchor, x ← x + (1/K)(x̂1 − x)/max(1 − t, ε), endpoints reset each step."""
    batch, n, _ = noise.shape
    xs, xg = normalize_joints(q_start), normalize_joints(q_goal)
    x = noise.clone()
    x[:, 0], x[:, -1] = xs, xg
    for k in range(k_steps):
        tk = k / k_steps
        t = torch.full((batch, n), tk, dtype=x.dtype)
        t[:, 0] = t[:, -1] = 1.0
        x1_hat = model(x, t, feature)
        new = x.clone()
        for b in range(batch):
            for i in range(n):
                new[b, i] = x[b, i] + (x1_hat[b, i] - x[b, i]) / max(1 - t[b, i].item(), eps) / k_steps
        new[:, 0], new[:, -1] = xs, xg
        x = new
    out = unnormalize_joints(x)
    out[:, 0], out[:, -1] = q_start, q_goal
    return out


@pytest.mark.parametrize("k_steps", [1, 2, 3])
def test_sampler_matches_hand_rolled_euler(gen, k_steps):
    model = TinyFlowModel()
    q_s, q_g = random_q((3,), gen), random_q((3,), gen)
    noise = torch.randn(3, 6, 7, generator=gen, dtype=torch.float64)
    feature = torch.randn(3, 5, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        ref = hand_euler(model, feature, q_s, q_g, noise, k_steps)
    model.calls.clear()
    out, chain = sample_anchors(model, feature, q_s, q_g, num_steps=k_steps, noise=noise, return_chain=True)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    assert chain.shape == (3, k_steps + 1, 6, 7)
    # the network saw clean endpoints at t = 1 and interior time k/K
    assert len(model.calls) == k_steps
    for k, (x_in, t_in) in enumerate(model.calls):
        assert torch.equal(x_in, chain[:, k])
        assert torch.equal(t_in[:, [0, -1]], torch.ones(3, 2))
        assert torch.allclose(t_in[:, 1:-1], torch.full((3, 4), k / k_steps, dtype=torch.float64))
    assert torch.equal(chain[:, 0, 1:-1], noise[:, 1:-1])
    assert torch.equal(chain[:, :, 0], normalize_joints(q_s)[:, None].expand(3, k_steps + 1, 7))
    torch.testing.assert_close(unnormalize_joints(chain[:, -1, 1:-1]), out[:, 1:-1], rtol=0, atol=1e-12)


def test_two_steps_land_on_the_prediction(gen):
    model = TinyFlowModel()
    q_s, q_g = random_q((2,), gen), random_q((2,), gen)
    feature = torch.randn(2, 5, generator=gen, dtype=torch.float64)
    out, chain = sample_anchors(model, feature, q_s, q_g, num_steps=2, generator=gen, return_chain=True)
    x0 = chain[:, 0]
    with torch.no_grad():
        t0 = anchor_times(torch.zeros(2, dtype=torch.float64), 6)
        torch.testing.assert_close(chain[:, 1, 1:-1], (0.5 * x0 + 0.5 * model(x0, t0, feature))[:, 1:-1])
        last = model(chain[:, 1], anchor_times(torch.full((2,), 0.5, dtype=torch.float64), 6), feature)
    torch.testing.assert_close(chain[:, 2, 1:-1], last[:, 1:-1], rtol=0, atol=1e-14)


@pytest.mark.parametrize("k_steps", [1, 2, 3, 5])
def test_oracle_model_returns_the_clean_anchors(gen, k_steps):
    q = random_q((4, 6), gen)
    model = OracleModel(normalize_joints(q))
    out = sample_anchors(model, torch.zeros(4, 1, dtype=torch.float64), q[:, 0], q[:, -1], num_steps=k_steps,
                         generator=gen, num_anchors=6)
    torch.testing.assert_close(out, q, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sampler_endpoints_bitwise_and_seeded(dtype):
    g = torch.Generator().manual_seed(7)
    model = TinyFlowModel(dtype=dtype)
    q_s, q_g = random_q((3,), g, dtype), random_q((3,), g, dtype)
    feature = torch.randn(3, 5, generator=g, dtype=dtype)
    a = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(1))
    b = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(1))
    c = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(2))
    assert a.shape == (3, 6, 7) and a.dtype == dtype
    assert torch.equal(a[:, 0], q_s) and torch.equal(a[:, -1], q_g)
    assert torch.equal(a, b) and not torch.equal(a[:, 1:-1], c[:, 1:-1])
    noise = torch.randn(3, 6, 7, generator=torch.Generator().manual_seed(1), dtype=dtype)
    assert torch.equal(a, sample_anchors(model, feature, q_s, q_g, noise=noise))


def test_sampler_output_dtype_follows_q_start():
    g = torch.Generator().manual_seed(3)
    model = TinyFlowModel(dtype=torch.float32)
    q_s, q_g = random_q((2,), g), random_q((2,), g)  # float64 joints, float32 network
    out = sample_anchors(model, torch.randn(2, 5, generator=g), q_s, q_g, generator=g)
    assert out.dtype == torch.float64 and torch.equal(out[:, 0], q_s) and torch.equal(out[:, -1], q_g)


def test_euler_step_is_differentiable(gen):
    model = TinyFlowModel()
    x = torch.randn(2, 6, 7, generator=gen, dtype=torch.float64)
    feature = torch.randn(2, 5, generator=gen, dtype=torch.float64)
    out = euler_step(model, feature, x, torch.tensor([0.0, 0.5], dtype=torch.float64), 0.5)
    assert torch.equal(out[:, [0, -1]], x[:, [0, -1]])
    out.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.net.parameters())


@pytest.mark.parametrize("kwargs, match", [
    (dict(q_start=torch.zeros(2, 6)), "q_start"), (dict(q_goal=torch.full((2, 7), float("nan"))), "q_goal"),
    (dict(q_goal=torch.zeros(3, 7)), "q_goal"), (dict(num_steps=0), "num_steps"),
    (dict(noise=torch.zeros(2, 6, 6)), "noise"), (dict(feature=torch.zeros(3, 5)), "feature"),
    (dict(noise=torch.full((2, 6, 7), float("nan"))), "noise"),
])
def test_sampler_rejects_bad_input(kwargs, match):
    model = TinyFlowModel(dtype=torch.float32)
    args = dict(feature=torch.zeros(2, 5), q_start=NEUTRAL.float().expand(2, 7), q_goal=NEUTRAL.float().expand(2, 7))
    args |= kwargs
    with pytest.raises(ValueError, match=match):
        sample_anchors(model, **args)


def test_sampler_needs_a_number_of_anchors():
    model = OracleModel(torch.zeros(1, 4, 7))
    q = NEUTRAL.float().expand(1, 7)
    with pytest.raises(ValueError, match="num_anchors"):
        sample_anchors(model, torch.zeros(1, 3), q, q)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_sampler_cuda_matches_cpu():
    g = torch.Generator().manual_seed(0)
    model = TinyFlowModel(dtype=torch.float64)
    q_s, q_g = random_q((2,), g), random_q((2,), g)
    feature = torch.randn(2, 5, generator=g, dtype=torch.float64)
    cpu = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(4))
    gpu = sample_anchors(model.cuda(), feature.cuda(), q_s.cuda(), q_g.cuda(), generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(gpu.cpu(), cpu)
    assert torch.equal(gpu[:, 0].cpu(), q_s)
