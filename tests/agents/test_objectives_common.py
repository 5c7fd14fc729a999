"""agents.objectives.common: the shared draws' order, the likelihood surrogate against the per-sample flow-matching
loss and a hand loop, a feature shared by several row blocks = the feature repeated, identical evaluations giving
identical surrogates (DPO's cancellation), flow_matching_terms = FlowMatchingLoss, each run of identical clouds
encoded once (same features and gradients), and the input checks."""
import pytest
import torch
from tensordict import TensorDict

from agents.objectives import FlowMatchingLoss
from agents.objectives.common import (encode_clouds, flow_matching_terms, frozen_copy, interior_mask, read_inputs,
                                      shared_draws, surrogate_nll)
from helpers import TinyFlowNet, hand_fm, random_q
from raft_gym.robot import normalize_joints

N = 5


def anchors(batch, seed=0, dtype=torch.float64):
    return random_q((batch, N), torch.Generator().manual_seed(seed), dtype)


def test_shared_draws_are_noise_then_times():
    x0, t = shared_draws(torch.Generator().manual_seed(3), 2, 4, N, "uniform", dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    torch.testing.assert_close(x0, torch.randn(8, N, 7, generator=g, dtype=torch.float64).reshape(2, 4, N, 7),
                               rtol=0, atol=0)
    torch.testing.assert_close(t, torch.rand(8, generator=g, dtype=torch.float64).reshape(2, 4), rtol=0, atol=0)
    assert shared_draws(torch.Generator(), 1, 3, N, "logit_normal")[1].shape == (1, 3)


def test_surrogate_is_the_interior_flow_matching_loss_averaged_over_draws():
    model = TinyFlowNet(dtype=torch.float64)
    x1 = normalize_joints(anchors(3))
    feature = model.encode(torch.randn(3, 8, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    x0, t = shared_draws(torch.Generator().manual_seed(2), 4, 3, N, "uniform", dtype=torch.float64)
    got = surrogate_nll(model, feature, x1, x0, t, 0.05)
    fm = FlowMatchingLoss(model, use_kin=False)
    per_draw = torch.stack([fm.per_sample_losses(x1=x1, x0=x0[m], t=t[m], feature=feature,
                                                 anchor_mask=interior_mask(N)) for m in range(4)])
    torch.testing.assert_close(got, per_draw.mean(0), rtol=1e-12, atol=0)
    hand = torch.stack([hand_fm(model, feature, x1, x0[m], t[m]) for m in range(4)]).mean(0)
    torch.testing.assert_close(got, hand, rtol=1e-10, atol=0)


def test_a_shared_feature_equals_the_feature_repeated():
    """x1 = [winners; losers] conditioned on the pairs' feature (B', F) = the same with the feature stacked twice."""
    model = TinyFlowNet(dtype=torch.float64)
    x1 = normalize_joints(torch.cat([anchors(2, 0), anchors(2, 1)]))
    feature = torch.randn(2, 6, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    x0, t = shared_draws(torch.Generator().manual_seed(5), 3, 4, N, "uniform", dtype=torch.float64)
    torch.testing.assert_close(surrogate_nll(model, feature, x1, x0, t, 0.05),
                               surrogate_nll(model, feature.repeat(2, 1), x1, x0, t, 0.05), rtol=0, atol=0)


def test_identical_models_give_identical_surrogates():
    model = TinyFlowNet()
    reference = frozen_copy(model)
    assert not reference.training and not any(p.requires_grad for p in reference.parameters())
    x1 = normalize_joints(anchors(3, dtype=torch.float32))
    feature = model.encode(torch.randn(3, 8, 4))
    x0, t = shared_draws(torch.Generator().manual_seed(0), 2, 3, N, "uniform")
    assert torch.equal(surrogate_nll(model, feature, x1, x0, t, 0.05),
                       surrogate_nll(reference, feature.detach(), x1, x0, t, 0.05))


def test_flow_matching_terms_are_the_flow_matching_loss():
    model = TinyFlowNet(dtype=torch.float64)
    a = anchors(4)
    points = torch.randn(4, 8, 4, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    loss = FlowMatchingLoss(model, use_kin=True, kin_weight=0.5, seed=9)
    out = loss(TensorDict({"points": points, "anchors": a}, batch_size=[4]))
    terms = flow_matching_terms(model, model.encode(points), normalize_joints(a), torch.Generator().manual_seed(9),
                                eps=0.05, time_distribution="uniform", use_kin=True, kin_weight=0.5)
    for key in out.keys():
        torch.testing.assert_close(terms[key], out[key], rtol=0, atol=0)


def test_runs_of_identical_clouds_are_encoded_once_with_the_same_features_and_gradients():
    model = TinyFlowNet(dtype=torch.float64)
    clouds = torch.randn(3, 8, 4, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    points = clouds[[0, 0, 0, 1, 2, 2, 0]]          # runs 3, 1, 2, 1: the last 0 is a run of its own
    seen = []
    encode = model.encode
    model.encode = lambda p: seen.append(len(p)) or encode(p)
    grads = []
    for fn in (lambda: model.encode(points), lambda: encode_clouds(model, points)):
        model.zero_grad()
        feature = fn()
        (feature * torch.arange(1.0, 8.0, dtype=torch.float64)[:, None]).sum().backward()
        grads.append([p.grad.clone() for p in model.parameters() if p.grad is not None])
        if len(grads) == 2:
            torch.testing.assert_close(feature, encode(points), rtol=0, atol=1e-12)
    assert seen == [7, 4] and grads[0] and len(grads[0]) == len(grads[1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert encode_clouds(model, clouds).shape == encode(clouds).shape and seen[-1] == 3   # no run: one call


def test_read_inputs_names_the_missing_key():
    with pytest.raises(KeyError, match="'reward'"):
        read_inputs({"points": 1}, ["points", "reward"])
    assert read_inputs({"a": 1, "b": 2}, ["b", "a"]) == [2, 1]
