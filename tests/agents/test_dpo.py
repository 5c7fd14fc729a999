"""DPOLoss: log 2 at initialisation, β = 0 is plain flow matching (value and gradient), the loss against a hand loop
over the shared draws, a toy problem with a known preferred sample, the likelihood-drift diagnostic, the frozen
reference, determinism and bad input."""
import math

import pytest
import torch
from tensordict import TensorDict

from agents.objectives.dpo import DPOLoss
from agents.objectives.flow_matching import FlowMatchingLoss
from helpers import TinyFlowNet, hand_fm, labelled_points, objective_config, random_q
from raft_gym.robot import normalize_joints

N = 5


def pair_batch(batch=3, n=N, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    q_start, q_goal = random_q((batch,), g, dtype), random_q((batch,), g, dtype)

    def seq():
        a = random_q((batch, n), g, dtype)
        a[:, 0], a[:, -1] = q_start, q_goal
        return a

    return TensorDict({"points": torch.randn(batch, 16, 4, generator=g).to(dtype), "winner": seq(),
                       "loser": seq(), "anchors": seq()}, batch_size=[batch])


def replay_draws(seed, td, num_mc):
    """The loss's draws from its generator: expert (x0, t) first, then M × B pair draws (x0, t)."""
    g = torch.Generator().manual_seed(seed)
    b, n = td["winner"].shape[:2]
    dtype = td["winner"].dtype
    torch.randn(td["anchors"].shape, generator=g, dtype=dtype)
    torch.rand(b, generator=g, dtype=dtype)
    x0 = torch.randn(num_mc * b, n, 7, generator=g, dtype=dtype).reshape(num_mc, b, n, 7)
    t = torch.rand(num_mc * b, generator=g, dtype=dtype).reshape(num_mc, b)
    return x0, t


def hand_margin(policy, reference, td, seed, num_mc):
    """m = (r_θ^w − r_θ^l) − (r_ref^w − r_ref^l) per pair, r = −mean over draws of hand_fm."""
    x0, t = replay_draws(seed, td, num_mc)
    out = {}
    for name, model in (("policy", policy), ("reference", reference)):
        feature = model.encode(td["points"])
        for side in ("winner", "loser"):
            x1 = normalize_joints(td[side])
            out[name, side] = torch.stack([hand_fm(model, feature, x1, x0[m], t[m]) for m in range(num_mc)]).mean(0)
    margin = (out["policy", "loser"] - out["policy", "winner"]) - (out["reference", "loser"]
                                                                    - out["reference", "winner"])
    return margin, out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_loss_is_log2_at_initialisation(dtype):
    model = TinyFlowNet(dropout=0.2, dtype=dtype).eval()  # eval: dropout off, policy == reference exactly
    loss = DPOLoss(model, beta=100.0)
    out = loss(pair_batch(dtype=dtype))
    assert out.batch_size == torch.Size([])
    assert out["loss_dpo"].dtype == dtype
    assert out["loss_dpo"].item() == pytest.approx(math.log(2), abs=1e-7)
    for key in ("reward_margin", "implicit_accuracy", "winner_fm_delta", "loser_fm_delta", "likelihood_drift"):
        assert out[key].item() == 0.0, key
    assert out["winner_fm"].item() == out["winner_fm_ref"].item() > 0
    assert sorted(out.keys()) == sorted(loss.out_keys)
    assert all(not out[k].requires_grad for k in loss.out_keys if not k.startswith("loss_"))


def test_beta_zero_leaves_the_flow_matching_loss():
    td = pair_batch()
    model = TinyFlowNet()
    dpo = DPOLoss(model, beta=0.0, seed=7)
    out = dpo(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    grads = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    fm = FlowMatchingLoss(model, use_kin=False, seed=7)(td.select("points", "anchors"))
    fm["loss_fm"].backward()
    assert out["loss_dpo"].item() == pytest.approx(math.log(2), abs=1e-7)
    assert out["loss_fm"].item() == fm["loss_fm"].item()
    assert out["loss_kin"].item() == 0.0
    for g, p in zip(grads, model.parameters()):
        torch.testing.assert_close(g, p.grad, rtol=0, atol=0)


def test_loss_matches_a_hand_loop_over_shared_draws():
    td = pair_batch(batch=2, dtype=torch.float64)
    model = TinyFlowNet(dtype=torch.float64)
    loss = DPOLoss(model, beta=3.0, num_mc=3, seed=11)
    with torch.no_grad():  # move the policy away from the reference
        for p in loss.policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    out = loss(td)
    margin, parts = hand_margin(loss.policy, loss.reference, td, seed=11, num_mc=3)
    expected = -torch.nn.functional.logsigmoid(3.0 * margin).mean()
    torch.testing.assert_close(out["loss_dpo"], expected, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["reward_margin"], margin.mean().detach(), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["implicit_accuracy"], (margin > 0).double().mean())
    torch.testing.assert_close(out["winner_fm"], parts["policy", "winner"].mean().detach())
    torch.testing.assert_close(out["loser_fm_ref"], parts["reference", "loser"].mean().detach())
    # the gradient of the DPO term flows into the policy only
    out["loss_dpo"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.policy.parameters())
    assert all(p.grad is None and not p.requires_grad for p in loss.reference.parameters())


@pytest.mark.parametrize("seed", [5, 7])
def test_toy_preference_moves_likelihood_towards_the_winner(seed):
    """One context, two known sequences A and B and an expert term. The margin of A over B (surrogate likelihood
    ratios to the reference, on 64 fresh draws) is positive when A is preferred, negative when B is, and on either
    side of the β = 0 control (FM only, which moves the margin too: by +31 for seed 5 and −80 for seed 7)."""
    td = pair_batch(batch=1, seed=seed)
    td16 = TensorDict({k: v.expand(16, *v.shape[1:]) for k, v in td.items()}, batch_size=[16])
    swapped = td.clone()
    swapped["winner"], swapped["loser"] = td["loser"], td["winner"]

    def train(data, beta):
        loss = DPOLoss(TinyFlowNet(seed=2), beta=beta, num_mc=4, seed=0)
        opt = torch.optim.Adam(loss.policy.parameters(), lr=3e-3)
        for _ in range(60):
            opt.zero_grad()
            out = loss(data)
            sum(v for k, v in out.items() if k.startswith("loss_")).backward()
            opt.step()
        with torch.no_grad():
            margin, parts = hand_margin(loss.policy, loss.reference, td16, seed=99, num_mc=4)
        return margin.mean(), parts, out

    margin_a, parts, out = train(td, beta=1.0)
    margin_b, _, _ = train(swapped, beta=1.0)
    margin_0, _, _ = train(td, beta=0.0)
    assert margin_a > max(0.0, margin_0) and margin_b < min(0.0, margin_0)
    assert out["implicit_accuracy"].item() == 1.0 and out["loss_dpo"].item() < math.log(2) - 0.1
    assert parts["policy", "loser"].mean() > parts["reference", "loser"].mean()  # the loser's likelihood fell


def test_likelihood_drift_when_both_losses_rise():
    td = pair_batch(batch=4)
    loss = DPOLoss(TinyFlowNet(), beta=100.0)
    with torch.no_grad():
        loss.policy.net[-1].bias.add_(5.0)  # every prediction shifted: winner and loser losses both rise
    out = loss(td)
    assert out["winner_fm_delta"] > 0 and out["loser_fm_delta"] > 0
    assert out["likelihood_drift"].item() == 1.0


def test_reference_is_a_frozen_copy():
    model = TinyFlowNet(dropout=0.3)
    loss = DPOLoss(model)
    assert loss.policy is model and loss.reference is not model
    loss.train()
    assert model.training and not loss.reference.training
    assert all(not p.requires_grad for p in loss.reference.parameters())
    assert all(p.requires_grad for p in loss.policy.parameters())
    before = [p.clone() for p in loss.reference.parameters()]
    opt = torch.optim.SGD(loss.policy.parameters(), lr=0.1)
    out = loss(pair_batch())
    (out["loss_dpo"] + out["loss_fm"]).backward()
    opt.step()
    assert all(torch.equal(a, b) for a, b in zip(before, loss.reference.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(before, loss.policy.parameters()))


def test_same_seed_same_result_and_set_keys():
    td = pair_batch()
    a = DPOLoss(TinyFlowNet(), beta=5.0, seed=3)
    b = DPOLoss(TinyFlowNet(), beta=5.0, seed=3)
    with torch.no_grad():
        for pa, pb in zip(a.policy.parameters(), b.policy.parameters()):
            noise = 0.1 * torch.randn_like(pa)
            pa.add_(noise)
            pb.add_(noise)
    b.set_keys(winner="chosen", loser="rejected", anchors="expert")
    td_b = td.clone().rename_key_("winner", "chosen").rename_key_("loser", "rejected").rename_key_("anchors", "expert")
    out_a, out_b = a(td), b(td_b)
    for key in a.out_keys:
        assert torch.equal(out_a[key], out_b[key]), key
    assert b.in_keys == ["points", "chosen", "rejected", "expert"]
    assert not torch.equal(a(td)["loss_dpo"], out_a["loss_dpo"])  # fresh draws on the next call


def test_bad_input():
    td = pair_batch()
    with pytest.raises(ValueError, match="beta"):
        DPOLoss(TinyFlowNet(), beta=-1.0)
    with pytest.raises(ValueError, match="num_mc"):
        DPOLoss(TinyFlowNet(), num_mc=0)
    loss = DPOLoss(TinyFlowNet())
    with pytest.raises(ValueError, match="accepted"):
        loss.set_keys(chosen="x")
    with pytest.raises(KeyError, match="loser"):
        loss(td.exclude("loser"))
    bad = td.clone()
    bad["loser"] = bad["loser"][:, :-1]
    with pytest.raises(ValueError, match="same shape"):
        loss(bad)
    bad = td.clone()
    bad["winner"][0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="winner"):
        loss(bad)
    with pytest.raises(ValueError, match="N >= 3"):
        loss(TensorDict({k: v[:, :2] if k != "points" else v for k, v in td.items()}, batch_size=[3]))
    with pytest.raises(ValueError, match="expert"):
        loss(TensorDict({**td.to_dict(), "anchors": td["anchors"][:2]}, batch_size=[]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    td = pair_batch(dtype=torch.float64)
    cpu = DPOLoss(TinyFlowNet(dtype=torch.float64), beta=5.0, seed=1)
    with torch.no_grad():
        for p in cpu.policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    gpu = DPOLoss(TinyFlowNet(dtype=torch.float64), beta=5.0, seed=1)
    gpu.load_state_dict(cpu.state_dict())
    out_cpu, out_gpu = cpu(td), gpu.to("cuda")(td.to("cuda"))
    for key in cpu.out_keys:
        torch.testing.assert_close(out_gpu[key].cpu(), out_cpu[key], rtol=1e-9, atol=1e-12)


def test_with_the_anchor_flow_model():
    """The real network (tiny config, dropout 0.2 in eval mode): log 2 at initialisation, then 15 DPO steps on one
    pair lower the DPO loss and leave the reference untouched."""
    from agents.models import AnchorFlowModel

    model = AnchorFlowModel(objective_config(N, dropout=0.2), generator=torch.Generator().manual_seed(0)).eval()
    td = pair_batch(batch=2)
    td["points"] = labelled_points(2)
    loss = DPOLoss(model, beta=1.0)
    out = loss(td)
    assert out["loss_dpo"].item() == pytest.approx(math.log(2), abs=1e-7) and out["reward_margin"].item() == 0.0
    reference = [p.clone() for p in loss.reference.parameters()]
    opt = torch.optim.Adam(loss.policy.parameters(), lr=1e-3)
    for _ in range(15):
        opt.zero_grad()
        out = loss(td)
        (out["loss_dpo"] + out["loss_fm"]).backward()
        opt.step()
    assert out["loss_dpo"].item() < math.log(2) - 0.05 and out["implicit_accuracy"].item() == 1.0
    assert all(torch.equal(a, b) for a, b in zip(reference, loss.reference.parameters()))
