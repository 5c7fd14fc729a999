"""RWRLoss: group advantages and weights against hand computations (the weights normalise per group, clip, order by
reward), the loss against a hand loop over the same draws, equal rewards = plain flow matching on the samples, a toy
problem where the higher-reward sample gains likelihood, determinism and bad input."""
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from agents.objectives.common import group_advantages, group_mean
from agents.objectives.rwr import RWRLoss, rwr_weights
from helpers import TinyFlowNet, hand_fm, labelled_points, objective_config, random_q
from raft_gym.robot import normalize_joints

N = 5


def sample_batch(rewards, groups, n=N, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    b = len(rewards)
    anchors = random_q((b, n), g, dtype)
    return TensorDict({"points": torch.randn(b, 16, 4, generator=g).to(dtype), "anchors": anchors,
                       "reward": torch.tensor(rewards, dtype=dtype), "group": torch.tensor(groups)}, batch_size=[b])


def hand_losses(model, td, seed, num_mc):
    """ℓ (B,) averaged over the loss's num_mc draws, replayed from its generator: x0 (M·B, N, 7) then t (M·B)."""
    g = torch.Generator().manual_seed(seed)
    b, n = td["anchors"].shape[:2]
    dtype = td["anchors"].dtype
    x0 = torch.randn(num_mc * b, n, 7, generator=g, dtype=dtype).reshape(num_mc, b, n, 7)
    t = torch.rand(num_mc * b, generator=g, dtype=dtype).reshape(num_mc, b)
    feature = model.encode(td["points"])
    x1 = normalize_joints(td["anchors"])
    return torch.stack([hand_fm(model, feature, x1, x0[m], t[m]) for m in range(num_mc)]).mean(0)


def numpy_weights(rewards, groups, beta, clip, delta):
    r, g = np.asarray(rewards, float), np.asarray(groups)
    z, w = np.zeros_like(r), np.zeros_like(r)
    for gid in np.unique(g):
        sel = g == gid
        z[sel] = (r[sel] - r[sel].mean()) / (r[sel].std() + delta)
        raw = np.minimum(np.exp(beta * z[sel]), clip)
        w[sel] = raw / raw.mean()
    return z, w


REWARDS = [0.03, -0.02, 0.01, 0.05, 0.2, 0.0, 0.0, -0.1]
GROUPS = [4, 4, 4, 4, 9, 9, 1, 2]  # two groups of 4 (one of 2) and two singletons, ids not contiguous


def test_group_advantages_and_weights_match_a_hand_computation():
    r, g = torch.tensor(REWARDS, dtype=torch.float64), torch.tensor(GROUPS)
    z_np, w_np = numpy_weights(REWARDS, GROUPS, beta=2.0, clip=100.0, delta=0.01)
    np.testing.assert_allclose(group_advantages(r, g, 0.01).numpy(), z_np, rtol=1e-12, atol=1e-15)
    w = rwr_weights(r, g, beta=2.0, weight_clip=100.0, std_eps=0.01)
    np.testing.assert_allclose(w.numpy(), w_np, rtol=1e-12)
    assert group_advantages(r, g)[6:].tolist() == [0.0, 0.0]  # singleton groups: no advantage, weight 1
    assert w[6:].tolist() == [1.0, 1.0]
    np.testing.assert_allclose(group_mean(r, g).numpy()[:4], np.mean(REWARDS[:4]), rtol=1e-12)


def test_weights_normalise_per_group_order_by_reward_and_clip():
    r, g = torch.tensor(REWARDS, dtype=torch.float64), torch.tensor(GROUPS)
    for beta in (0.5, 2.0, 50.0):
        w = rwr_weights(r, g, beta=beta)
        for gid in set(GROUPS):
            sel = g == gid
            assert w[sel].mean().item() == pytest.approx(1.0, rel=1e-12)
        order = torch.argsort(r[:4])
        steps = w[:4][order].diff()  # higher reward, higher weight (equal once both are clipped at β = 50)
        assert torch.all(steps > 0) if beta < 50 else torch.all(steps >= 0)
    raw = rwr_weights(r, g, beta=50.0, weight_clip=10.0, normalize=False)
    assert raw.max().item() == pytest.approx(10.0) and raw[0] == raw[3] == raw[4] == 10.0  # β z > ln 10
    torch.testing.assert_close(rwr_weights(r, g, beta=0.0), torch.ones(8, dtype=torch.float64))
    torch.testing.assert_close(rwr_weights(torch.full((8,), 0.3), g, beta=5.0), torch.ones(8))


def test_loss_is_the_weighted_hand_loss():
    td = sample_batch(REWARDS, GROUPS, dtype=torch.float64)
    loss = RWRLoss(TinyFlowNet(dtype=torch.float64), beta=2.0, num_mc=2, seed=4)
    out = loss(td)
    losses = hand_losses(loss.policy, td, seed=4, num_mc=2)
    w = rwr_weights(td["reward"], td["group"], beta=2.0)
    torch.testing.assert_close(out["loss_rwr"], (w * losses).mean(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["sample_fm"], losses.mean().detach(), rtol=1e-10, atol=1e-12)
    assert out["weight_max"].item() == pytest.approx(w.max().item())
    assert out["weight_ess"].item() == pytest.approx((w.sum() ** 2 / (8 * (w ** 2).sum())).item())
    assert out.batch_size == torch.Size([]) and sorted(out.keys()) == sorted(loss.out_keys)
    assert all(not out[k].requires_grad for k in loss.out_keys if k != "loss_rwr")
    out["loss_rwr"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.policy.parameters())


def test_equal_rewards_give_plain_flow_matching_on_the_samples():
    td = sample_batch([0.02] * 6, [0, 0, 0, 1, 1, 1])
    loss = RWRLoss(TinyFlowNet(), beta=3.0, seed=2)
    out = loss(td)
    torch.testing.assert_close(out["loss_rwr"], hand_losses(loss.policy, td, seed=2, num_mc=1).mean())
    assert out["weight_max"].item() == 1.0 and out["weight_ess"].item() == pytest.approx(1.0)


def test_toy_higher_reward_sample_gains_likelihood():
    """One context, two samples A and B. After 50 RWR steps the loss gap ℓ(A) − ℓ(B) (64 fresh draws) is lowest
    when A has the higher reward, highest when B has, and in between with equal rewards (plain FM)."""
    td = sample_batch([0.0, 0.0], [0, 0], seed=3)
    td["points"] = td["points"][:1].expand(2, -1, -1)  # the same context

    def gap_after_training(rewards):
        td["reward"] = torch.tensor(rewards)
        loss = RWRLoss(TinyFlowNet(seed=1), beta=2.0, num_mc=4, seed=0)
        opt = torch.optim.Adam(loss.policy.parameters(), lr=1e-3)
        for _ in range(50):
            opt.zero_grad()
            loss(td)["loss_rwr"].backward()
            opt.step()
        with torch.no_grad():
            after = hand_losses(loss.policy, td.expand(8, 2).reshape(16), seed=99, num_mc=4).reshape(8, 2).mean(0)
        return after[0] - after[1]

    assert gap_after_training([0.05, -0.05]) < gap_after_training([0.0, 0.0]) < gap_after_training([-0.05, 0.05])


def test_same_seed_same_result_and_set_keys():
    td = sample_batch(REWARDS, GROUPS)
    a, b = RWRLoss(TinyFlowNet(), seed=5), RWRLoss(TinyFlowNet(), seed=5)
    b.set_keys(anchors="samples", reward="clearance", group="problem")
    td_b = td.clone().rename_key_("anchors", "samples").rename_key_("reward", "clearance").rename_key_("group",
                                                                                                      "problem")
    out_a, out_b = a(td), b(td_b)
    for key in a.out_keys:
        assert torch.equal(out_a[key], out_b[key]), key
    assert b.in_keys == ["points", "samples", "clearance", "problem"]


def test_bad_input():
    td = sample_batch(REWARDS, GROUPS)
    for kwargs, match in (({"beta": -1.0}, "beta"), ({"weight_clip": 0.5}, "weight_clip"),
                          ({"std_eps": 0.0}, "std_eps"), ({"num_mc": 0}, "num_mc")):
        with pytest.raises(ValueError, match=match):
            RWRLoss(TinyFlowNet(), **kwargs)
    loss = RWRLoss(TinyFlowNet())
    with pytest.raises(KeyError, match="reward"):
        loss(td.exclude("reward"))
    for key, value, match in (("reward", torch.full((8,), math.nan), "reward"),
                              ("group", torch.zeros(8), "group"),
                              ("anchors", td["anchors"][:, :2], "N >= 3")):
        bad = td.clone()
        bad[key] = value
        with pytest.raises(ValueError, match=match):
            loss(bad)
    with pytest.raises(ValueError, match="group"):
        group_advantages(torch.zeros(3), torch.zeros(4, dtype=torch.long))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    td = sample_batch(REWARDS, GROUPS, dtype=torch.float64)
    cpu = RWRLoss(TinyFlowNet(dtype=torch.float64), beta=2.0, seed=1)
    gpu = RWRLoss(TinyFlowNet(dtype=torch.float64), beta=2.0, seed=1).to("cuda")
    out_cpu, out_gpu = cpu(td), gpu(td.to("cuda"))
    for key in cpu.out_keys:
        torch.testing.assert_close(out_gpu[key].cpu(), out_cpu[key], rtol=1e-9, atol=1e-12)


def test_with_the_anchor_flow_model():
    """The real network (tiny config): the loss equals the weighted hand loop and back-propagates."""
    from agents.models import AnchorFlowModel

    model = AnchorFlowModel(objective_config(N), generator=torch.Generator().manual_seed(0))
    td = sample_batch(REWARDS[:4], GROUPS[:4])
    td["points"] = labelled_points(4)
    loss = RWRLoss(model, beta=2.0, seed=3)
    out = loss(td)
    w = rwr_weights(td["reward"], td["group"], beta=2.0)
    torch.testing.assert_close(out["loss_rwr"], (w * hand_losses(model, td, seed=3, num_mc=1)).mean())
    out["loss_rwr"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
