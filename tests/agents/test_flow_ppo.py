"""The noisy flow chain and FlowPPOLoss: the chain and its log-probability against a hand-rolled Euler loop with
torch.distributions (noise replayed from the generator), σ = 0 = agents.flow.sample_anchors, clipped action with the
pre-clip density, PPO ratio = 1 before the first update, the gradient there = the group-relative policy gradient,
clipping, the KL to the reference against torch's analytic KL, a toy problem whose reward improves, the dropout
guard, determinism and bad input."""
import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from agents.flow import sample_anchors
from agents.objectives.flow_chain import chain_log_prob, check_sigma, sample_noisy_chain
from agents.objectives.flow_ppo import FlowPPOLoss
from helpers import TinyFlowNet, labelled_points, objective_config, random_q
from raft_gym.robot import JOINT_LIMITS, normalize_joints, unnormalize_joints

N = 5


def problems(batch, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    q = random_q((2, batch), g, dtype)
    return torch.randn(batch, 16, 4, generator=g).to(dtype), q[0], q[1]


def hand_chain_means(model, feature, chain, eps=0.05):
    """μ_k (B, K, N, 7) by an explicit Euler loop over samples and steps (endpoints keep x_k's values)."""
    b, k1, n, _ = chain.shape
    k = k1 - 1
    out = torch.empty(b, k, n, 7, dtype=chain.dtype)
    for i in range(b):
        for step in range(k):
            x = chain[i, step]
            t = torch.ones(n, dtype=chain.dtype)
            t[1:-1] = step / k
            pred = model(x[None], t[None], feature[i:i + 1])[0]
            mu = x.clone()
            mu[1:-1] = x[1:-1] + (pred[1:-1] - x[1:-1]) / max(1 - step / k, eps) / k
            out[i, step] = mu
    return out


def hand_log_prob(chain, means, sigma):
    total = torch.zeros(chain.shape[0], dtype=chain.dtype)
    for step, s in enumerate(sigma):
        if s > 0:
            total = total + Normal(means[:, step, 1:-1], s).log_prob(chain[:, step + 1, 1:-1]).sum((-1, -2))
    return total


def collected(loss, rewards, groups, dtype=torch.float32, seed=3):
    points, q_start, q_goal = problems(len(rewards), dtype)
    td = loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(seed))
    td["points"] = points
    td["reward"] = torch.tensor(rewards, dtype=dtype)
    td["group"] = torch.tensor(groups)
    return td


def numpy_advantages(rewards, groups, delta=0.01, clip=5.0):
    r, g = np.asarray(rewards, float), np.asarray(groups)
    a = np.zeros_like(r)
    for gid in np.unique(g):
        sel = g == gid
        a[sel] = (r[sel] - r[sel].mean()) / (r[sel].std() + delta)
    return np.clip(a, -clip, clip)


REWARDS = [0.03, -0.02, 0.01, 0.05, 0.2, 0.0, -0.1, 0.04]
GROUPS = [0, 0, 0, 0, 1, 1, 1, 1]


def test_chain_and_log_prob_match_a_hand_loop_and_the_generator():
    model = TinyFlowNet(dtype=torch.float64)
    points, q_start, q_goal = problems(3, torch.float64)
    feature = model.encode(points)
    sigma = (0.1, 0.05)
    anchors, chain, log_prob = sample_noisy_chain(model, feature, q_start, q_goal, sigma, 2,
                                                  torch.Generator().manual_seed(4))
    assert chain.shape == (3, 3, N, 7) and anchors.shape == (3, N, 7) and log_prob.shape == (3,)
    with torch.no_grad():
        means = hand_chain_means(model, feature, chain)
        torch.testing.assert_close(log_prob, hand_log_prob(chain, means, sigma), rtol=1e-12, atol=1e-10)
        torch.testing.assert_close(chain_log_prob(model, feature, chain, sigma), log_prob, rtol=1e-12, atol=1e-10)
    g = torch.Generator().manual_seed(4)  # replay: x0 (B, N, 7), then ε_k (B, N−2, 7) per noisy step
    x0 = torch.randn(3, N, 7, generator=g, dtype=torch.float64)
    torch.testing.assert_close(chain[:, 0, 1:-1], x0[:, 1:-1], rtol=0, atol=0)
    for step, s in enumerate(sigma):
        eps = torch.randn(3, N - 2, 7, generator=g, dtype=torch.float64)
        torch.testing.assert_close(chain[:, step + 1, 1:-1], means[:, step, 1:-1] + s * eps, rtol=1e-12, atol=1e-12)
    for state in range(3):  # endpoints pinned, never noised
        torch.testing.assert_close(chain[:, state, 0], normalize_joints(q_start), rtol=0, atol=0)
        torch.testing.assert_close(chain[:, state, -1], normalize_joints(q_goal), rtol=0, atol=0)
    assert torch.equal(anchors[:, 0], q_start) and torch.equal(anchors[:, -1], q_goal)


def test_zero_sigma_is_the_deterministic_sampler_and_a_deterministic_last_step():
    model = TinyFlowNet(dtype=torch.float64)
    points, q_start, q_goal = problems(4, torch.float64)
    feature = model.encode(points)
    anchors, chain, log_prob = sample_noisy_chain(model, feature, q_start, q_goal, 0.0, 2,
                                                  torch.Generator().manual_seed(2))
    ref_anchors, ref_chain = sample_anchors(model, feature, q_start, q_goal, 2, torch.Generator().manual_seed(2),
                                            return_chain=True)
    torch.testing.assert_close(chain, ref_chain, rtol=0, atol=0)
    assert torch.equal(log_prob, torch.zeros(4, dtype=torch.float64))
    inside = (ref_chain[:, -1].abs() <= 1).all(-1)  # the noisy sampler clips the action, the ODE sampler does not
    torch.testing.assert_close(anchors[inside], ref_anchors[inside])
    _, chain, log_prob = sample_noisy_chain(model, feature, q_start, q_goal, (0.2, 0.0), 2,
                                            torch.Generator().manual_seed(2))
    with torch.no_grad():
        means = hand_chain_means(model, feature, chain)
    torch.testing.assert_close(chain[:, 2], means[:, 1], rtol=1e-12, atol=1e-12)  # last step: the mean itself
    torch.testing.assert_close(log_prob, hand_log_prob(chain, means, (0.2, 0.0)), rtol=1e-12, atol=1e-10)


def test_action_is_clipped_to_the_joint_limits_and_log_prob_is_pre_clip():
    model = TinyFlowNet(dtype=torch.float64)
    points, q_start, q_goal = problems(8, torch.float64)
    feature = model.encode(points)
    anchors, chain, log_prob = sample_noisy_chain(model, feature, q_start, q_goal, 1.0, 2,
                                                  torch.Generator().manual_seed(0))
    assert (chain[:, -1].abs() > 1).any()  # σ = 1 pushes some anchors past the limits
    lim = JOINT_LIMITS.double()
    assert ((anchors >= lim[:, 0]) & (anchors <= lim[:, 1])).all()
    clipped = torch.clamp(unnormalize_joints(chain[:, -1, 1:-1]), lim[:, 0], lim[:, 1])
    torch.testing.assert_close(anchors[:, 1:-1], clipped, rtol=0, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(log_prob, hand_log_prob(chain, hand_chain_means(model, feature, chain), (1.0, 1.0)))


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_ratio_is_one_before_the_first_update(dtype, tol):
    loss = FlowPPOLoss(TinyFlowNet(dropout=0.2, dtype=dtype).eval(), sigma=(0.1, 0.05), kl_coef=0.1)
    td = collected(loss, REWARDS, GROUPS, dtype)
    out = loss(td)
    assert out.batch_size == torch.Size([]) and sorted(out.keys()) == sorted(loss.out_keys)
    for key in ("mean_ratio", "max_ratio", "min_ratio"):
        assert out[key].item() == pytest.approx(1.0, abs=tol), key
    assert out["clip_fraction"].item() == 0.0 and abs(out["kl_approx"].item()) < tol
    assert out["kl"].item() == 0.0 and out["loss_kl"].item() == 0.0
    assert all(not out[k].requires_grad for k in loss.out_keys if not k.startswith("loss_"))
    torch.testing.assert_close(out["log_prob"], td["log_prob"].mean(), rtol=tol, atol=tol * 100)


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_gradient_at_ratio_one_is_the_group_relative_policy_gradient(reduction):
    model = TinyFlowNet(dtype=torch.float64)
    loss = FlowPPOLoss(model, sigma=0.1, log_prob_reduction=reduction, advantage_clip=1.0)
    td = collected(loss, REWARDS, GROUPS, torch.float64)
    out = loss(td)
    out["loss_objective"].backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    advantage = torch.tensor(numpy_advantages(REWARDS, GROUPS, clip=1.0))
    assert (advantage.abs() == 1.0).any()  # the clip to ±1 is exercised
    dims = 2 * (N - 2) * 7 if reduction == "mean" else 1
    torch.testing.assert_close(out["loss_objective"].detach(), -advantage.mean(), rtol=1e-10, atol=1e-12)
    log_prob = chain_log_prob(model, model.encode(td["points"]), td["chain"], (0.1, 0.1))
    (-(advantage * log_prob / dims).mean()).backward()
    for a, p in zip(grads, model.parameters()):
        torch.testing.assert_close(a, p.grad, rtol=1e-9, atol=1e-12)


def test_clipped_ratio_stops_the_gradient_of_positive_advantages():
    model = TinyFlowNet(dtype=torch.float64)
    loss = FlowPPOLoss(model, sigma=0.1, clip_epsilon=0.01)
    td = collected(loss, REWARDS, GROUPS, torch.float64)
    dims = 2 * (N - 2) * 7
    td["log_prob"] = td["log_prob"] - 0.1 * dims  # per-dimension ratio e^0.1 > 1 + ε for every sample
    out = loss(td)
    advantage = torch.tensor(numpy_advantages(REWARDS, GROUPS))
    rho = math.exp(0.1)
    expected = -torch.minimum(rho * advantage, (1.01) * advantage).mean()
    torch.testing.assert_close(out["loss_objective"].detach(), expected, rtol=1e-9, atol=1e-12)
    assert out["clip_fraction"].item() == 1.0 and out["mean_ratio"].item() == pytest.approx(rho, rel=1e-9)
    out["loss_objective"].backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    log_prob = chain_log_prob(model, model.encode(td["points"]), td["chain"], (0.1, 0.1))
    ratio = torch.exp((log_prob - td["log_prob"]) / dims)
    negative = advantage < 0  # min(ρA, (1+ε)A) = ρA only where A < 0; A > 0 terms are the constant (1+ε)A
    (-(ratio * advantage * negative).sum() / len(REWARDS)).backward()
    for a, p in zip(grads, model.parameters()):
        torch.testing.assert_close(a, p.grad, rtol=1e-9, atol=1e-12)


def test_kl_to_the_reference_matches_the_analytic_gaussian_kl():
    model = TinyFlowNet(dtype=torch.float64)
    loss = FlowPPOLoss(model, sigma=(0.1, 0.05), kl_coef=0.5)
    td = collected(loss, REWARDS, GROUPS, torch.float64)
    with torch.no_grad():
        for p in loss.policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    out = loss(td)
    with torch.no_grad():
        mu = hand_chain_means(loss.policy, loss.policy.encode(td["points"]), td["chain"])
        mu_ref = hand_chain_means(loss.reference, loss.reference.encode(td["points"]), td["chain"])
    kl = sum(kl_divergence(Normal(mu[:, k, 1:-1], s), Normal(mu_ref[:, k, 1:-1], s)).sum((-1, -2))
             for k, s in enumerate((0.1, 0.05)))
    expected = kl.mean() / (2 * (N - 2) * 7)
    torch.testing.assert_close(out["kl"], expected, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(out["loss_kl"].detach(), 0.5 * expected, rtol=1e-6, atol=1e-14)
    out["loss_kl"].backward()
    assert all(p.grad is not None for p in loss.policy.parameters())
    assert all(not p.requires_grad for p in loss.reference.parameters())
    loss.train()
    assert not loss.reference.training


def test_toy_problem_reward_improves():
    """One problem, G = 16 samples per iteration, reward = −mean |interior anchor − target| (normalised units):
    8 PPO iterations (4 epochs each) raise the mean reward of fresh samples."""
    model = TinyFlowNet(seed=3)
    loss = FlowPPOLoss(model, sigma=0.1, clip_epsilon=0.05)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    points, q_start, q_goal = problems(1)
    points, q_start, q_goal = (x.expand(16, *x.shape[1:]) for x in (points, q_start, q_goal))
    target = torch.linspace(-0.5, 0.5, 7)
    gen = torch.Generator().manual_seed(0)

    def reward(td):
        return -(normalize_joints(td["anchors"])[:, 1:-1] - target).abs().mean((-1, -2))

    start = reward(loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(123))).mean()
    for _ in range(8):
        td = loss.sample(points, q_start, q_goal, gen)
        td["points"], td["reward"], td["group"] = points, reward(td), torch.zeros(16, dtype=torch.long)
        for _ in range(4):
            opt.zero_grad()
            out = loss(td)
            (out["loss_objective"] + out["loss_kl"]).backward()
            opt.step()
    end = reward(loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(123))).mean()
    assert end > start + 0.05


def test_dropout_guard_determinism_and_set_keys():
    model = TinyFlowNet(dropout=0.1)
    loss = FlowPPOLoss(model)
    points, q_start, q_goal = problems(2)
    with pytest.raises(ValueError, match="dropout"):
        loss.sample(points, q_start, q_goal)
    model.eval()
    a = loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(9))
    b = loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(9))
    assert all(torch.equal(a[k], b[k]) for k in ("anchors", "chain", "log_prob"))
    td = collected(loss, REWARDS, GROUPS)
    model.train()
    with pytest.raises(ValueError, match="dropout"):
        loss(td)
    model.eval()
    out = loss(td)
    loss.set_keys(log_prob="action_log_prob", reward="clearance", group="problem")
    td_b = td.clone().rename_key_("log_prob", "action_log_prob").rename_key_("reward", "clearance")
    out_b = loss(td_b.rename_key_("group", "problem"))
    assert all(torch.equal(out[k], out_b[k]) for k in loss.out_keys)
    assert loss.in_keys == ["points", "chain", "action_log_prob", "clearance", "problem"]


def test_bad_input():
    for sigma, match in ((-0.1, "sigma"), (1.5, "sigma"), ((0.1,), "one value per step"), ((0.1, math.nan), "sigma")):
        with pytest.raises(ValueError, match=match):
            check_sigma(sigma, 2)
    with pytest.raises(ValueError, match="at least one step"):
        FlowPPOLoss(TinyFlowNet(), sigma=0.0)
    for kwargs in ({"clip_epsilon": 0.0}, {"kl_coef": -1.0}, {"log_prob_reduction": "max"}, {"advantage_clip": 0}):
        with pytest.raises(ValueError):
            FlowPPOLoss(TinyFlowNet(), **kwargs)
    loss = FlowPPOLoss(TinyFlowNet())
    td = collected(loss, REWARDS, GROUPS)
    with pytest.raises(KeyError, match="chain"):
        loss(td.exclude("chain"))
    for key, value, match in (("chain", td["chain"][:, :2], "steps"), ("chain", td["chain"][..., :6], "chain"),
                              ("log_prob", td["log_prob"].clone().requires_grad_(), "must not require grad"),
                              ("log_prob", torch.full((8,), math.inf), "log_prob"),
                              ("reward", torch.full((8,), math.nan), "reward"), ("group", torch.zeros(8), "group")):
        bad = td.clone()
        bad[key] = value
        with pytest.raises(ValueError, match=match):
            loss(bad)
    points, q_start, q_goal = problems(2)
    with pytest.raises(ValueError, match="num_anchors"):
        sample_noisy_chain(lambda *a: None, torch.zeros(2, 3), q_start, q_goal, 0.1)
    with pytest.raises(ValueError, match="q_start"):
        sample_noisy_chain(TinyFlowNet(), torch.zeros(2, 6), q_start[:1], q_goal, 0.1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    cpu = FlowPPOLoss(TinyFlowNet(dtype=torch.float64), sigma=0.1, kl_coef=0.1)
    gpu = FlowPPOLoss(TinyFlowNet(dtype=torch.float64), sigma=0.1, kl_coef=0.1).to("cuda")
    points, q_start, q_goal = problems(4, torch.float64)
    td_cpu = cpu.sample(points, q_start, q_goal, torch.Generator().manual_seed(5))
    td_gpu = gpu.sample(points.cuda(), q_start.cuda(), q_goal.cuda(), torch.Generator().manual_seed(5))
    for key in ("anchors", "chain", "log_prob"):
        torch.testing.assert_close(td_gpu[key].cpu(), td_cpu[key], rtol=1e-9, atol=1e-9)
    extra = {"points": points, "reward": torch.tensor(REWARDS[:4], dtype=torch.float64),
             "group": torch.tensor(GROUPS[:4])}
    td_cpu.update(extra)
    td_gpu.update({k: v.cuda() for k, v in extra.items()})
    out_cpu, out_gpu = cpu(td_cpu), gpu(td_gpu)
    for key in cpu.out_keys:
        torch.testing.assert_close(out_gpu[key].cpu(), out_cpu[key], rtol=1e-9, atol=1e-9)


def test_with_the_anchor_flow_model():
    """The real network (tiny config, dropout 0.2): the guard fires in training mode; in eval mode the chain's
    log-probability matches the hand loop and the ratio is 1 before the first update."""
    from agents.models import AnchorFlowModel

    model = AnchorFlowModel(objective_config(N, dropout=0.2), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():  # the zero-initialised output layer would predict x̂₁ = 0 whatever the input
        for p in model.final.parameters():
            p.copy_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    loss = FlowPPOLoss(model, sigma=(0.1, 0.05))
    _, q_start, q_goal = problems(4)
    points = labelled_points(4)
    with pytest.raises(ValueError, match="dropout"):
        loss.sample(points, q_start, q_goal)
    model.eval()
    td = loss.sample(points, q_start, q_goal, torch.Generator().manual_seed(0))
    with torch.no_grad():
        means = hand_chain_means(model, model.encode(points), td["chain"])
    torch.testing.assert_close(td["log_prob"], hand_log_prob(td["chain"], means, (0.1, 0.05)), rtol=1e-5, atol=1e-3)
    td.update({"points": points, "reward": torch.tensor(REWARDS[:4]), "group": torch.zeros(4, dtype=torch.long)})
    out = loss(td)
    assert out["mean_ratio"].item() == pytest.approx(1.0, abs=1e-5) and out["clip_fraction"].item() == 0.0
    out["loss_objective"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
